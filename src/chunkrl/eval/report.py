"""Turn episode results into metrics, JSON, a Markdown table, a bar chart and MP4s."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

from chunkrl.core.io import atomic_write_json
from chunkrl.eval.metrics import stratified_success_ci, summarize
from chunkrl.eval.rollout import EpisodeResult

log = logging.getLogger(__name__)


def summarize_results(results: list[EpisodeResult]) -> dict:
    """`{"tasks": {task: metrics}, "mean": metrics}`. The mean row averages per-task success
    (tasks weigh equally; its CI resamples each task's episodes within the task) and pools
    the other columns across tasks (lengths: every task's successful episodes)."""
    tasks: dict[str, list[EpisodeResult]] = {}
    for r in results:
        tasks.setdefault(r.task, []).append(r)
    per_task = {t: _summ(rs) for t, rs in tasks.items()}
    pooled = _summ(results)
    pooled["success"] = float(np.mean([m["success"] for m in per_task.values()]))
    pooled["success_ci95"] = list(
        stratified_success_ci(
            [sum(r.success for r in rs) for rs in tasks.values()],
            [len(rs) for rs in tasks.values()],
        )
    )
    if all("stage4" in m for m in per_task.values()):  # staged suites: tasks weigh equally
        pooled["stage4"] = float(np.mean([m["stage4"] for m in per_task.values()]))
    pooled["physics_errors"] = sum(r.physics_error for r in results)
    if pooled["physics_errors"]:
        log.warning(
            "%d evaluation episodes were cut off by a physics error", pooled["physics_errors"]
        )
    return {"tasks": per_task, "mean": pooled}


def _summ(rs: list[EpisodeResult]) -> dict:
    return summarize(
        [r.success for r in rs],
        [r.ret for r in rs],
        [r.length for r in rs],
        [r.queries for r in rs],
        [r.seconds for r in rs],
        [r.max_stage for r in rs],
        scores=[r.score for r in rs],
        evaluations=[r.evaluations for r in rs],
        policy_seconds=[r.policy_seconds for r in rs],
        staged=any(r.staged for r in rs) or None,
    )


def markdown_table(summary: dict, title: str | None = None, graded: bool = False) -> str:
    """Per-task rows and the mean; a score column where the suite grades episodes (Push-T);
    the compute per control step: network evaluations and the policy's wall-clock."""
    rows = list(summary["tasks"].items()) + [("**mean**", summary["mean"])]
    # policy ms: a batched call's time shared by the envs that asked (not one call's latency:
    # that is batch 1, `benchmarks/pusht_sg_ac.py --rows compute`)
    # per task: score and success average the same episodes, so they are equal to the bit
    # where scores are 0 / 1 (the mean row averages tasks, not episodes, for success)
    graded = graded or any(
        m.get("score", m["success"]) != m["success"] for m in summary["tasks"].values()
    )
    score_head, score_rule = (" score |", "---|") if graded else ("", "")
    lines = [f"### {title}", ""] if title else []
    lines += [
        f"| task | episodes | success | 95 % CI |{score_head} return | len (succ.) | len p10 "
        "| shortest-10 % | evaluations / step | policy ms / env step (batched) |",
        f"|---|---|---|---|{score_rule}---|---|---|---|---|---|",
    ]
    for name, m in rows:
        lo, hi = m["success_ci95"]
        score = f" {_f(m.get('score'))} |" if graded else ""
        lines.append(
            f"| {name} | {m['episodes']} | {m['success']:.3f} | {_f(lo)}–{_f(hi)} |{score} "
            f"{m['return']:.1f} | {_f(m['length_success'], 1)} | {_f(m['length_p10'], 1)} | "
            f"{_f(m['length_shortest10_mean'], 1)} | {_f(m.get('evaluations_per_step'), 2)} | "
            f"{_f(m.get('policy_ms_per_step'), 2)} |"
        )
    if len(summary["tasks"]) > 1:  # what the mean row's columns average
        lines += [
            "",
            "The mean row's success averages the tasks (each weighs the same), and its 95 % CI "
            "resamples each task's episodes within the task; its other columns pool the "
            "episodes of every task (the lengths: the successful ones, so a task weighs by "
            "its successes).",
        ]
    return "\n".join(lines)


def _f(x: float, nd: int = 3) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def write_report(
    results: list[EpisodeResult], out_dir: str | Path, meta: dict, fps: int | None = None
) -> dict:
    """Write `results.json`, `results.md`, `success.png` and `videos/*.mp4` into `out_dir`;
    videos at `fps` (default: the control rate of `meta["env"]`'s suite, real time)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize_results(results)
    episodes = [
        {
            "task": r.task,
            "seed": r.seed,
            "success": r.success,
            "return": r.ret,
            "length": r.length,
            "queries": r.queries,
            "max_stage": r.max_stage,
            "score": r.score,
            "evaluations": r.evaluations,
            "policy_seconds": r.policy_seconds,
            "physics_error": r.physics_error,
        }
        for r in results
    ]
    atomic_write_json(
        out / "results.json", {"meta": meta, "summary": summary, "episodes": episodes}
    )
    table = markdown_table(summary, meta.get("title"), graded=suite_grades(meta.get("env")))
    (out / "results.md").write_text(table + "\n")
    plot_success(summary, out / "success.png", meta.get("title", ""))
    videos, fps = [], fps or _control_fps(meta.get("env"))
    for r in results:
        if r.frames:
            path = out / "videos" / f"{r.task}_seed{r.seed}.mp4"
            write_video(path, r.frames, fps)
            videos.append(str(path))
    return {
        "summary": summary,
        "table": table,
        "videos": videos,
        "plot": str(out / "success.png"),
        "dir": str(out),
    }


def plot_success(summary: dict, path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(summary["tasks"])
    vals = [summary["tasks"][t]["success"] for t in names]
    err = np.array(
        [
            [v - summary["tasks"][t]["success_ci95"][0], summary["tasks"][t]["success_ci95"][1] - v]
            for t, v in zip(names, vals)
        ]
    ).T
    fig, ax = plt.subplots(figsize=(max(4, 0.6 * len(names) + 2), 3.5))
    ax.bar(range(len(names)), vals, yerr=err, capsize=3, color="#4C72B0")
    ax.axhline(
        summary["mean"]["success"],
        color="k",
        ls="--",
        lw=1,
        label=f"mean {summary['mean']['success']:.3f}",
    )
    ax.set_xticks(
        range(len(names)),
        [n.removesuffix("-v3") for n in names],
        rotation=45,
        ha="right",
        fontsize=8,
    )
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95 % CI)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _suite(env: str | None):
    """The registered suite named `env` (None: unnamed or unknown here)."""
    from chunkrl.core import EnvError
    from chunkrl.envs import get_suite

    try:
        return get_suite(env) if env else None
    except EnvError:
        return None


def suite_grades(env: str | None) -> bool:
    """Whether suite `env` grades episodes beyond success (`Suite.graded`)."""
    suite = _suite(env)
    return suite is not None and suite.graded


def _control_fps(env: str | None) -> int:
    suite = _suite(env)
    return suite.control_fps if suite is not None else 40


def write_video(path: Path, frames: list[np.ndarray], fps: int = 40) -> None:
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.mp4")
    with imageio.get_writer(
        tmp, fps=fps, codec="libx264", macro_block_size=1, ffmpeg_log_level="error"
    ) as w:
        for f in frames:
            w.append_data(np.asarray(f, dtype=np.uint8))
    tmp.replace(path)


def eval_point(results: list[EpisodeResult], env_steps: int) -> dict:
    """One point of a learning curve: mean success, mean successful length, per-task success."""
    s = summarize_results(results)
    return {
        "env_steps": env_steps,
        "success": s["mean"]["success"],
        "length_success": s["mean"]["length_success"],
        "tasks": {t: m["success"] for t, m in s["tasks"].items()},
        **{k: s["mean"][k] for k in ("max_stage", "stage4") if k in s["mean"]},
    }


def curve_axis(curve: dict) -> str:
    """What a learning curve's points are at: "env steps" (RL), or "update" (BC)."""
    return curve.get("x", "env steps")


def plot_learning_curve(curve: dict, path: Path, title: str) -> None:
    """Training success per iteration (sampled policy) and evaluation points (deterministic).

    `curve = {"train": [[env_steps, success], ...], "eval": [eval_point, ...]}`."""
    if not curve.get("train") and not curve.get("eval"):
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    if curve.get("train"):
        x, y = zip(*curve["train"])
        # a handful of episodes end per iteration: a running mean over 10 iterations
        smooth = [np.mean(y[max(0, i - 9) : i + 1]) for i in range(len(y))]
        ax.plot(x, smooth, lw=1.2, alpha=0.8, label="training episodes (sampled)")
    if curve.get("eval"):
        ax.plot(
            [p["env_steps"] for p in curve["eval"]],
            [p["success"] for p in curve["eval"]],
            marker="o",
            label="evaluation (deterministic, held-out goals)",
        )
    ax.set_xlabel(curve_axis(curve))
    ax.set_ylabel("success")
    ax.set_ylim(0, 1.02)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_loss_curve(points: list, path: Path, title: str) -> None:
    """Training loss `[[update, loss], ...]` (log scale) as a PNG."""
    if not points:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    x, y = zip(*points)
    ax.plot(x, y, lw=1.2)
    ax.set_yscale("log")
    ax.set_xlabel("update")
    ax.set_ylabel("training loss")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
