"""One self-contained HTML page for a run folder: what ran, the final evaluation table, the
learning curves, the success bars, key TensorBoard scalars, evaluation videos and the config.

    write_html_report("runs/ppo")            # -> runs/ppo/report.html

Every image is a PNG and every video an MP4 embedded as a base64 `data:` URI, and the CSS is
inline, so the page opens offline and survives being mailed or copied alone. Parts a folder
lacks (no TensorBoard events, no videos, no learning curve) are left out of the page.
"""

from __future__ import annotations

import base64
import datetime
import fnmatch
import html
import io
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from chunkrl.core import CheckpointError, ConfigError, atomic_write_bytes, read_json
from chunkrl.core.io import reading
from chunkrl.core.validation import check_output_file
from chunkrl.eval.report import (
    curve_axis,
    plot_learning_curve,
    plot_loss_curve,
    plot_success,
    suite_grades,
)

log = logging.getLogger(__name__)

# TensorBoard tags worth a plot, most informative first; per-task counters and the success
# curves (already drawn from learning_curve.json) are left out.
TB_TAG_PREFERENCE = (
    "train/episode_return",
    "loss/*",
    "bc/loss",
    "ppo/approx_kl",
    "ppo/clipfrac",
    "ppo/explained_variance",
    "policy/log_std",
    "perf/*",
    "time/*",
    "train/episode_length",
    "schedule/actor_lr",
    "bc/lr",
)
TB_TAG_EXCLUDE = ("eval/success", "train/success", "task_envs/*", "train_task/*")
MAX_TB_TAGS = 12
MEAN_ROW = "**mean**"  # the key of the pooled row: a name no task has
MAX_VIDEOS = 12
MAX_VIDEO_BYTES = 24 * 2**20  # all embedded videos together: keeps the page openable

CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,Helvetica,Arial,sans-serif;
  margin:0;background:#eef0f3;color:#1d232b;line-height:1.4}
main{max-width:1060px;margin:0 auto;padding:20px 32px 40px;background:#fff;min-height:100vh}
h1{font-size:1.45em;margin:.2em 0 .5em}
h2{font-size:1.12em;margin:1.6em 0 .6em;padding-bottom:4px;border-bottom:2px solid #e3e6ea}
table{border-collapse:collapse;font-size:.88em;margin:.2em 0}
th,td{border:1px solid #cfd4da;padding:3px 9px;text-align:left}
th{background:#f0f2f5;font-weight:600}
td.num{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
tr.mean td{font-weight:600;background:#f7f8fa}
table.facts td:first-child{background:#f7f8fa;color:#4a5562;white-space:nowrap}
table.facts td{border-color:#e1e4e8}
.plots{display:flex;flex-wrap:wrap;gap:14px;align-items:flex-start}
.plots figure{flex:1 1 440px;max-width:620px}
figure{margin:0}
figcaption{font-size:.8em;color:#5a6572;margin-top:2px}
img{max-width:100%;height:auto;display:block}
.videos{display:grid;grid-template-columns:repeat(auto-fill,minmax(230px,1fr));gap:12px}
video{width:100%;background:#000;display:block}
details{margin:.5em 0}
summary{cursor:pointer;font-weight:600}
pre{background:#f5f6f8;border:1px solid #e1e4e8;padding:10px;overflow:auto;font-size:.8em;
  max-height:36em}
.note{color:#5a6572;font-size:.85em}
footer{margin-top:2.5em;color:#8a939c;font-size:.78em}
"""


@dataclass
class RunParts:
    """What a run (or evaluation) folder holds; `None` where it lacks a part."""

    root: Path
    config: dict | None
    policy: dict | None
    curve: dict | None
    results: dict | None
    eval_dir: Path | None
    tb_dir: Path | None


def _read_json_file(path: Path) -> dict | None:
    if not path.exists():
        return None
    data = read_json(path)
    if not isinstance(data, dict):
        raise CheckpointError(f"{path} is not a JSON object")
    return data


def find_run_parts(run_dir: str | Path) -> RunParts:
    """The parts of a run folder (`train`/`finetune` output) or of an evaluation folder
    (`eval` output: results.json at its top)."""
    root = Path(run_dir)
    if not root.is_dir():
        why = "is a file, not a folder" if root.exists() else "does not exist"
        raise ConfigError(f"run folder {root} {why}")
    eval_dir = next((d for d in (root / "eval", root) if (d / "results.json").exists()), None)
    tb_dir = root / "tb" if any((root / "tb").glob("events.out.tfevents.*")) else None
    parts = RunParts(
        root=root,
        config=_read_json_file(root / "config.json"),
        policy=_read_json_file(root / "policy.json"),
        curve=_read_json_file(root / "learning_curve.json"),
        results=_read_json_file(eval_dir / "results.json") if eval_dir else None,
        eval_dir=eval_dir,
        tb_dir=tb_dir,
    )
    if parts.config is None and parts.results is None and parts.curve is None and tb_dir is None:
        raise ConfigError(
            f"{root} is not a run folder (no config.json, learning_curve.json, results.json, "
            "eval/results.json or tb/ events) — give a folder written by chunkrl train, "
            "finetune or eval"
        )
    return parts


# ---------------------------------------------------------------- embedding


def _data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _plot_png(plot) -> bytes:
    """Bytes of the PNG `plot(path)` saves (empty if it drew nothing): matplotlib writes to
    a file object as well as to a path."""
    buf = io.BytesIO()
    plot(buf)
    return buf.getvalue()


def _img(png: bytes, alt: str, caption: str = "") -> str:
    if not png:
        return ""
    cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
    return (
        f'<figure><img alt="{html.escape(alt)}" src="{_data_uri(png, "image/png")}">{cap}</figure>'
    )


def _esc(x) -> str:
    return html.escape(str(x))


# ---------------------------------------------------------------- header


def describe_algorithm(config: dict | None, policy: dict | None, meta: dict) -> str:
    """A short name for what made the run, e.g. "chunked PPO + self-BC (mlp, h = 4, k = h)"."""
    bc_policy = (config or {}).get("policy") or {}  # BC configs name the family and h
    family = (policy or {}).get("family") or bc_policy.get("family")
    h = ((policy or {}).get("config") or {}).get("chunk_size") or bc_policy.get("chunk_size")
    model = ", ".join(s for s in (family, f"h = {h}" if h else None) if s)
    if config and "ppo" in config:
        k = config["ppo"].get("chunk")
        bc = " + self-BC" if (config.get("bc") or {}).get("enabled") else ""
        return f"chunked PPO{bc} ({model}, k = {k or 'h'})" if model else f"chunked PPO{bc}"
    if config and "optim" in config:
        return f"behaviour cloning ({model})" if model else "behaviour cloning"
    method = meta.get("steer") or meta.get("executor")
    return f"evaluation ({method})" if method else "evaluation"


def _run_date(parts: RunParts) -> str:
    # config.json is written when the run starts; an eval folder only has its results
    for path in (parts.root / "config.json", (parts.eval_dir or parts.root) / "results.json"):
        if path.exists():
            t = datetime.datetime.fromtimestamp(path.stat().st_mtime)
            return t.strftime("%Y-%m-%d %H:%M")
    return ""


def header_section(parts: RunParts) -> str:
    meta = (parts.results or {}).get("meta", {})
    config = parts.config or {}
    title = meta.get("title") or parts.root.name
    env = (
        meta.get("env")
        or ((parts.policy or {}).get("config") or {}).get("env")
        or (config.get("env") or {}).get("name")
    )
    checkpoint = meta.get("checkpoint")
    if not checkpoint and (parts.root / "policy.safetensors").exists():
        checkpoint = str(parts.root / "policy.safetensors")
    facts = [
        ("algorithm", describe_algorithm(parts.config, parts.policy, meta)),
        ("env", env),
        ("seed", (config.get("run") or {}).get("seed")),
        ("date", _run_date(parts)),
        ("checkpoint", checkpoint),
        ("run folder", str(parts.root)),
        ("env steps", meta.get("env_steps")),
        ("dataset", config.get("dataset")),
        ("initial policy", config.get("init")),
        ("executor", meta.get("executor")),
        ("steering", meta.get("steer")),
        ("perturbation", meta.get("perturb") or None),
        ("episodes per task", meta.get("episodes_per_task")),
    ]
    rows = "".join(
        f"<tr><td>{_esc(k)}</td><td>{_esc(v)}</td></tr>" for k, v in facts if v not in (None, "")
    )
    return f'<h1>{_esc(title)}</h1>\n<table class="facts">{rows}</table>'


# ---------------------------------------------------------------- results table


def _num(x, nd: int = 3) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def _ci(pair) -> str:
    return f"[{_num(pair[0])}, {_num(pair[1])}]" if pair else "—"


def _mean_lengths(episodes: list[dict]) -> dict[str, float]:
    """Mean episode length per task (all episodes) and pooled under `MEAN_ROW`."""
    by_task: dict[str, list[int]] = {}
    for e in episodes:
        by_task.setdefault(e["task"], []).append(e["length"])
    out = {t: float(np.mean(v)) for t, v in by_task.items()}
    if episodes:
        out[MEAN_ROW] = float(np.mean([e["length"] for e in episodes]))
    return out


def results_table(results: dict) -> str:
    """Per task and the mean: episodes, success [95 % CI], score [95 % CI] where it says more
    than success (Push-T's coverage), mean length (all episodes and successful ones)."""
    summary = results["summary"]
    rows = list(summary["tasks"].items()) + [(MEAN_ROW, summary["mean"])]
    # MetaWorld and ALOHA record score = success; a column that repeats success says nothing
    show_score = suite_grades((results.get("meta") or {}).get("env")) or any(
        "score" in m and not math.isclose(m["score"], m["success"]) for _, m in rows
    )
    show_stage = any("stage4" in m for _, m in rows)
    lengths = _mean_lengths(results.get("episodes") or [])
    head = ["task", "episodes", "success", "95 % CI"]
    head += ["score", "score 95 % CI"] if show_score else []
    head += ["stage 4"] if show_stage else []
    head += ["mean length", "mean length (succ.)"]
    lines = ["<tr>" + "".join(f"<th>{h}</th>" for h in head) + "</tr>"]
    for name, m in rows:
        cells = [str(m["episodes"]), _num(m["success"]), _ci(m.get("success_ci95"))]
        if show_score:
            cells += [_num(m.get("score")), _ci(m.get("score_ci95"))]
        if show_stage:
            cells += [_num(m.get("stage4"))]
        cells += [_num(lengths.get(name), 1), _num(m.get("length_success"), 1)]
        mean = name == MEAN_ROW
        label = "mean" if mean else _esc(name)
        tds = "".join(f'<td class="num">{c}</td>' for c in cells)
        lines.append(f"<tr{' class=mean' if mean else ''}><td>{label}</td>{tds}</tr>")
    return "<table>" + "".join(lines) + "</table>"


def _evaluation_section(parts: RunParts) -> str:
    summary = parts.results["summary"]
    bars = ""
    if len(summary["tasks"]) > 1:  # one task: the table says it all
        png = _plot_png(lambda f: plot_success(summary, f))
        bars = _img(png, "success per task", "success per task (95 % CI)")
    pooled = (  # what the mean row's columns average, as results.md says
        " The mean row's success (and stage 4) averages the tasks; its other columns pool their "
        "episodes."
        if len(summary["tasks"]) > 1
        else ""
    )
    note = f'<p class="note">from {_esc(parts.eval_dir / "results.json")}.{pooled}</p>'
    return f"<h2>Final evaluation</h2>{results_table(parts.results)}{note}{bars}"


def evaluation_section(parts: RunParts) -> str:
    if not parts.results or "summary" not in parts.results:
        return ""
    with reading(str(parts.eval_dir / "results.json")):
        return _evaluation_section(parts)


def other_evaluations_section(parts: RunParts) -> str:
    """One row per other evaluation folder of the run (`chunkrl eval` writes eval_<method>/)."""
    rows = []
    for path in sorted(parts.root.glob("eval_*/results.json")):
        with reading(str(path)):
            res = _read_json_file(path) or {}
            m = (res.get("summary") or {}).get("mean")
            if not m:
                continue
            score = f"{_num(m['score'])} {_ci(m.get('score_ci95'))}" if "score" in m else "—"
            rows.append(
                f"<tr><td>{_esc(path.parent.name)}</td>"
                f"<td>{_esc((res.get('meta') or {}).get('title', ''))}</td>"
                f'<td class="num">{m["episodes"]}</td>'
                f'<td class="num">{_num(m["success"])} {_ci(m.get("success_ci95"))}</td>'
                f'<td class="num">{score}</td></tr>'
            )
    if not rows:
        return ""
    head = "<tr><th>folder</th><th>title</th><th>episodes</th><th>success [95 % CI]</th>"
    head += "<th>score [95 % CI]</th></tr>"
    return f"<h2>Other evaluations</h2><table>{head}{''.join(rows)}</table>"


# ---------------------------------------------------------------- learning curves


def _plot_task_curves(points: list[dict], path, x_label: str, title: str = "") -> None:
    """Evaluation success of each task against env steps (multi-task runs)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({t for p in points for t in p.get("tasks", {})})
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    cmap = plt.get_cmap("tab10" if len(tasks) <= 10 else "tab20")
    for i, task in enumerate(tasks):
        xs = [p["env_steps"] for p in points if task in p.get("tasks", {})]
        ys = [p["tasks"][task] for p in points if task in p.get("tasks", {})]
        ax.plot(xs, ys, marker=".", lw=1, color=cmap(i % cmap.N), label=task.removesuffix("-v3"))
    ax.set_xlabel(x_label)
    ax.set_ylabel("evaluation success")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def learning_curves_section(curve: dict | None) -> str:
    """Training and evaluation success against env steps, per-task evaluation success, and
    the BC loss against updates — whichever the run recorded."""
    if not curve:
        return ""
    figures = [
        _img(
            _plot_png(lambda f: plot_learning_curve(curve, f, "")),
            f"success against {curve_axis(curve)}",
            f"success against {curve_axis(curve)}"
            + (" (training: running mean over 10 iterations)" if curve.get("train") else ""),
        )
    ]
    points = curve.get("eval") or []
    if len(points) >= 2 and len({t for p in points for t in p.get("tasks", {})}) > 1:
        figures.append(
            _img(
                _plot_png(lambda f: _plot_task_curves(points, f, curve_axis(curve))),
                "per-task evaluation success",
                "evaluation success per task",
            )
        )
    figures.append(
        _img(
            _plot_png(lambda f: plot_loss_curve(curve.get("loss") or [], f, "")),
            "BC loss",
            "BC loss",
        )
    )
    figures = [f for f in figures if f]
    if not figures:
        return ""
    return f'<h2>Learning curves</h2><div class="plots">{"".join(figures)}</div>'


# ---------------------------------------------------------------- TensorBoard


def read_tb_scalars(tb_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every scalar tag of a run's TensorBoard events: tag -> (steps, values)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tb_dir), size_guidance={"scalars": 0})  # 0: keep every point
    # a resumed run re-logs the steps after its last checkpoint: TensorBoard drops the
    # first copies, as it should, with a warning that reads like damage
    tb_log = logging.getLogger("tensorboard")
    level = tb_log.level
    tb_log.setLevel(logging.ERROR)
    try:
        acc.Reload()
    finally:
        tb_log.setLevel(level)
    out = {}
    for tag in acc.Tags().get("scalars", []):
        events = acc.Scalars(tag)
        out[tag] = (np.array([e.step for e in events]), np.array([e.value for e in events]))
    return out


def pick_tb_tags(tags: list[str], cap: int = MAX_TB_TAGS) -> list[str]:
    """The informative tags in `TB_TAG_PREFERENCE` order (at most `cap`); any other
    non-excluded tags when none of the preferred ones were logged."""
    picked: list[str] = []
    for pattern in TB_TAG_PREFERENCE:
        picked += [t for t in tags if fnmatch.fnmatchcase(t, pattern) and t not in picked]
    if not picked:
        picked = [t for t in tags if not any(fnmatch.fnmatchcase(t, p) for p in TB_TAG_EXCLUDE)]
    return picked[:cap]


def _running_mean(y: np.ndarray, w: int) -> np.ndarray:
    """Mean of the last `w` points at each point (fewer at the start), so no point is lost."""
    c = np.concatenate([[0.0], np.cumsum(y, dtype=np.float64)])
    i = np.arange(1, len(y) + 1)
    return (c[i] - c[np.maximum(0, i - w)]) / np.minimum(i, w)


def _plot_tb_grid(scalars: dict, tags: list[str], path, xlabel: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, len(tags))
    rows = math.ceil(len(tags) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.5 * cols, 2.3 * rows), squeeze=False)
    for ax, tag in zip(axes.flat, tags):
        x, y = scalars[tag]
        if len(y) > 40:  # noisy per-iteration scalars: raw faintly, a running mean on top
            ax.plot(x, y, lw=0.8, alpha=0.3, color="C0")
            ax.plot(x, _running_mean(y, max(2, len(y) // 20)), lw=1.3, color="C0")
        else:
            ax.plot(x, y, lw=1.3, marker="." if len(y) < 15 else None, color="C0")
        if "loss" in tag and np.all(y > 0) and y.max() > 20 * y.min():
            ax.set_yscale("log")
        ax.set_title(tag, fontsize=9)
        ax.tick_params(labelsize=7)
        ax.xaxis.get_offset_text().set_fontsize(7)
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(tags) :]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel(xlabel, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def tensorboard_section(parts: RunParts) -> str:
    if parts.tb_dir is None:
        return ""
    try:
        scalars = read_tb_scalars(parts.tb_dir)
    except Exception as e:  # a damaged event file loses this section, not the whole page
        log.warning("could not read TensorBoard events in %s: %s", parts.tb_dir, e)
        return ""
    # the BC loss is drawn from learning_curve.json already
    drawn = {"bc/loss"} if (parts.curve or {}).get("loss") else set()
    tags = pick_tb_tags([t for t in scalars if t not in drawn and len(scalars[t][1])])
    if not tags:
        return ""
    xlabel = "env steps" if "ppo" in (parts.config or {}) else "update"
    png = _plot_png(lambda f: _plot_tb_grid(scalars, tags, f, xlabel))
    note = (
        f'<p class="note">{len(tags)} of the {len(scalars)} logged scalars '
        f"(all of them: <code>tensorboard --logdir {_esc(parts.tb_dir)}</code>)</p>"
    )
    return f"<h2>TensorBoard scalars</h2>{_img(png, ', '.join(tags))}{note}"


# ---------------------------------------------------------------- videos and config


def pick_videos(paths: list[Path], cap: int = MAX_VIDEOS) -> list[Path]:
    """At most `cap` videos, one task after another (`<task>_seed<N>.mp4`), so that every
    task shows before any shows twice."""
    by_task: dict[str, list[Path]] = {}
    for p in sorted(paths):
        by_task.setdefault(p.stem.rsplit("_seed", 1)[0], []).append(p)
    picked: list[Path] = []
    for i in range(max((len(v) for v in by_task.values()), default=0)):
        picked += [v[i] for v in by_task.values() if i < len(v)]
    return picked[:cap]


def videos_section(parts: RunParts) -> str:
    if parts.eval_dir is None:
        return ""
    found = list((parts.eval_dir / "videos").glob("*.mp4"))
    figures, total = [], 0
    for path in pick_videos(found):
        data = path.read_bytes()
        if total + len(data) > MAX_VIDEO_BYTES:
            break
        total += len(data)
        src = _data_uri(data, "video/mp4")
        figures.append(
            f'<figure><video controls muted loop preload="metadata">'
            f'<source type="video/mp4" src="{src}"></video>'
            f"<figcaption>{_esc(path.stem)}</figcaption></figure>"
        )
    if not figures:
        return ""
    note = (
        f'<p class="note">{len(figures)} of {len(found)} videos in '
        f"{_esc(parts.eval_dir / 'videos')}</p>"
        if len(figures) < len(found)
        else ""
    )
    return f'<h2>Evaluation videos</h2><div class="videos">{"".join(figures)}</div>{note}'


def config_section(parts: RunParts) -> str:
    blocks = [
        (name, obj)
        for name, obj in (
            ("config.json", parts.config),
            ("policy.json", parts.policy),
            ("evaluation settings (results.json meta)", (parts.results or {}).get("meta")),
        )
        if obj
    ]
    if not blocks:
        return ""
    body = "".join(
        f"<details{' open' if i == 0 else ''}><summary>{_esc(name)}</summary>"
        f"<pre>{_esc(json.dumps(obj, indent=2, sort_keys=True))}</pre></details>"
        for i, (name, obj) in enumerate(blocks)
    )
    return f"<h2>Configuration</h2>{body}"


# ---------------------------------------------------------------- the page


def build_html_report(run_dir: str | Path) -> str:
    """The report page of a run or evaluation folder, as one self-contained HTML string."""
    parts = find_run_parts(run_dir)
    sections = [
        header_section(parts),
        evaluation_section(parts),
        learning_curves_section(parts.curve),
        tensorboard_section(parts),
        other_evaluations_section(parts),
        videos_section(parts),
        config_section(parts),
    ]
    title = ((parts.results or {}).get("meta") or {}).get("title") or parts.root.name
    made = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    body = "\n".join(s for s in sections if s)
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{_esc(title)} — chunkrl report</title><style>{CSS}</style></head>\n"
        f"<body><main>\n{body}\n"
        f"<footer>chunkrl report {_esc(parts.root)} · {made}</footer>\n</main></body></html>\n"
    )


def write_html_report(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """Write the report page of `run_dir` to `out` (default `run_dir/report.html`)."""
    if out is not None:  # before the work: a page is rebuilt in place, a folder refused
        check_output_file(Path(out), overwrite=True)
    page = build_html_report(run_dir)  # a RUN_DIR that is no run folder: its own error
    path = Path(out) if out is not None else Path(run_dir) / "report.html"
    atomic_write_bytes(path, page.encode("utf-8"))
    return path
