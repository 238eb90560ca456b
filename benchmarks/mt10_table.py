"""MT10 RL table (issue 3): chunked PPO + self-BC and its ablations, from the SFT policies
of benchmarks/sft_table.py.

    .venv/bin/python benchmarks/mt10_table.py --row ppo_selfbc --seeds 0 1 2
    .venv/bin/python benchmarks/mt10_table.py --row ppo_only   --seeds 0 1 2
    .venv/bin/python benchmarks/mt10_table.py --row lowdata2   --seeds 0
    .venv/bin/python benchmarks/mt10_table.py --row chunk_ablation --seeds 0
    .venv/bin/python benchmarks/mt10_table.py --row mt50       --seeds 0
    # a variant: any PPOConfig field overridden, stored as its own row "<row>:<tag>"
    .venv/bin/python benchmarks/mt10_table.py --row ppo_selfbc --seeds 0 1 2 --tag v3 --set \
        train_episode_steps=200 bc_extra_steps=20 buffer_windows=steps buffer_capacity=600000

    # from SFT policies that also see relative positions (sft_table.py --features rel), and
    # with adaptive task sampling: the best configuration so far ("v3rel_ad")
    .venv/bin/python benchmarks/mt10_table.py --row ppo_selfbc --seeds 0 1 2 --tag v3rel_ad \
        --sft-features rel --set train_episode_steps=200 bc_extra_steps=20 \
        buffer_windows=steps buffer_capacity=600000 task_sampling=adaptive

Each row appends to benchmarks/results/ppo_mt10.json; `--table` prints the Markdown table.
Runs live in runs/bench/ppo/. Hyper-parameters are the PPOConfig defaults plus TUNED below.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np
from sft_table import FEATURES, bc_settings, demos_file  # benchmarks/ is on sys.path

from chunkrl.algos import BCConfig, PPOConfig, finetune, train_bc
from chunkrl.data.collect import CollectConfig, collect_demos

SFT = Path("runs/bench/sft")
ROOT = Path("runs/bench/ppo")
RESULTS = Path("benchmarks/results/ppo_mt10.json")
# the base settings of every row (recorded in BENCHMARKS.md): the first tuned configuration,
# pinned so stored rows stay reproducible when PPOConfig's defaults move. Later variants are
# rows with a tag and --set overrides, e.g. the current best ("v3", = PPOConfig's defaults
# plus train_episode_steps=200):
#   --tag v3 --set train_episode_steps=200 bc_extra_steps=20 buffer_windows=steps \
#                  buffer_capacity=600000
TUNED = dict(
    envs_per_task=4,
    rollout_chunks=16,
    minibatch_size=128,
    eval_every=100_000,
    bc_extra_steps=0,
    buffer_windows="chunks",
    buffer_capacity=200_000,
)
# MT10 rows drawn by --plot (the others have their own task sets or suites)
PLOT_ROWS = (  # at most 10: one colour of the default cycle each
    "ppo_selfbc:v3",
    "ppo_only:v3",
    "ppo_selfbc:v3rel_ad",
    "ppo_selfbc:v5dense_1m",
    "ppo_selfbc:v5dense_alr_1m",
    "ppo_selfbc:v5dense_alr_vcn",
    "ppo_selfbc:v7_fixed",
    "ppo_selfbc:v7_gr03",
    "ppo_only:v7_gr03",
)
ABLATION_TASKS = ("reach-v3", "pick-place-v3", "peg-insert-side-v3")


# --sft-features: run-name infix -> the SFT policies' BCConfig settings (sft_table.py's runs)
SFT_FEATURES = FEATURES
SFT_INFIX = [""]  # set by --sft-features for this invocation


def sft(
    n_demos: int, seed: int, demos: Path | None = None, name: str | None = None, episodes: int = 50
) -> Path:
    """The SFT start of a row (trained here if missing, with sft_table.py's settings)."""
    infix = SFT_INFIX[0]
    demos = demos or demos_file(SFT_FEATURES[infix])
    name = name or f"sft{n_demos}_seed{seed}"
    run = SFT / name.replace("_seed", f"{infix}_seed")
    if not (run / "policy.safetensors").exists():
        train_bc(
            BCConfig(
                dataset=demos,
                run_dir=run,
                **bc_settings(SFT_FEATURES[infix]),
                max_demos_per_task=n_demos,
                seed=seed,
                eval_episodes=episodes,
                overwrite=True,
                progress=False,
            )
        )
    return run / "policy.safetensors"


OVERRIDES: dict = {}  # --set key=value, applied to every run of this invocation


def parse_overrides(items: list[str]) -> dict:
    """`key=value` pairs typed by PPOConfig's defaults ('none' = None)."""
    defaults = PPOConfig()
    out = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not hasattr(defaults, key):
            raise SystemExit(f"error: --set {item!r}: expected <PPOConfig field>=<value>")
        default = getattr(defaults, key)
        if raw.lower() == "none":
            out[key] = None
        elif isinstance(default, bool):
            out[key] = raw.lower() in ("1", "true", "yes")
        elif isinstance(default, int):
            out[key] = int(raw)
        elif isinstance(default, float):
            out[key] = float(raw)
        elif default is None:  # optional number: int if it reads as one
            out[key] = _number(raw)
        else:
            out[key] = raw
    return out


def _number(raw: str):
    for cast in (int, float):
        try:
            return cast(raw)
        except ValueError:
            pass
    return raw


def ppo(name: str, init: Path, seed: int, steps: int, episodes: int, **kw) -> dict:
    if OVERRIDES.get("tag"):
        name = name.replace("_seed", f"_{OVERRIDES['tag']}_seed")
    cfg = PPOConfig(
        init=init,
        demos=kw.pop("demos", None) or demos_file(SFT_FEATURES[SFT_INFIX[0]]),
        run_dir=ROOT / name,
        seed=seed,
        steps=steps,
        final_eval_episodes=episodes,
        overwrite=True,
        progress=False,
        **{**TUNED, **kw, **{k: v for k, v in OVERRIDES.items() if k != "tag"}},
    )
    t0 = time.time()
    r = finetune(cfg)
    m = r["report"]["summary"]
    print(
        f"{name}: success {m['mean']['success']:.3f}, length {m['mean']['length_success']:.1f}, "
        f"shortest-10 % {m['mean']['length_shortest10_mean']:.1f} ({time.time() - t0:.0f} s)",
        flush=True,
    )
    return {
        "name": name,
        "seed": seed,
        "seconds": time.time() - t0,
        "env_steps": r["env_steps"],
        "raw_sim_steps_per_s": r["raw_sps"],
        "rollout_over_sim_time_median": r["rollout_over_sim_time"],
        "mean": m["mean"],
        "tasks": {t: v["success"] for t, v in m["tasks"].items()},
        "history": r["history"],
        "config": {k: str(v) for k, v in vars(cfg).items()},
    }


def store_runs(args, out: list[dict]) -> dict:
    """Add this invocation's runs to its row of RESULTS; returns the whole store."""
    # re-read under a lock: rows (and seeds) run in parallel processes share the file
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    with open(RESULTS.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        store = json.loads(RESULTS.read_text()) if RESULTS.exists() else {"rows": {}}
        # seeds of one row may run as separate processes: keep the other seeds' runs
        key = f"{args.row}:{args.tag}" if args.tag else args.row
        mine = {r["name"] for r in out}
        kept = [r for r in store["rows"].get(key, {}).get("runs", []) if r["name"] not in mine]
        store["rows"][key] = {
            "date": str(date.today()),
            "machine": platform.node(),
            "args": vars(args),
            "runs": sorted(kept + out, key=lambda r: r["name"]),
        }
        RESULTS.write_text(json.dumps(store, indent=2))
    return store


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--row", choices=["ppo_selfbc", "ppo_only", "lowdata2", "chunk_ablation", "mt50"]
    )
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=500_000)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--tag", default="", help="name of a variant (stored as row:tag)")
    ap.add_argument("--set", nargs="*", default=[], help="PPOConfig overrides key=value")
    ap.add_argument(
        "--sft-features",
        choices=sorted(SFT_FEATURES),
        default="",
        help="start from SFT policies with these settings (rel: obs_features=metaworld_relative; "
        "relmh: + task_heads; relfx: rel, demos of the corrected reach script; relfxw: relfx "
        "with 3 x 512 hidden units)",
    )
    ap.add_argument("--table", action="store_true")
    ap.add_argument("--plot", action="store_true", help="learning curves -> benchmarks/results/")
    args = ap.parse_args()
    if args.set and not args.tag:
        raise SystemExit("error: --set needs --tag (a variant is stored as its own row)")
    if args.sft_features and not args.tag:
        raise SystemExit("error: --sft-features needs --tag (a variant is stored as its own row)")
    SFT_INFIX[0] = args.sft_features
    OVERRIDES.update(parse_overrides(args.set), tag=args.tag)
    store = json.loads(RESULTS.read_text()) if RESULTS.exists() else {"rows": {}}
    if args.row:
        out = []
        for s in args.seeds:
            if args.row == "ppo_selfbc":
                out.append(
                    ppo(
                        f"ppo_selfbc_seed{s}",
                        sft(10, s),
                        s,
                        args.steps,
                        args.episodes,
                        max_demos_per_task=10,
                    )
                )
            elif args.row == "ppo_only":
                out.append(
                    ppo(
                        f"ppo_only_seed{s}", sft(10, s), s, args.steps, args.episodes, self_bc=False
                    )
                )
            elif args.row == "lowdata2":
                out.append(
                    ppo(
                        f"lowdata2_seed{s}",
                        sft(2, s),
                        s,
                        args.steps,
                        args.episodes,
                        max_demos_per_task=2,
                    )
                )
            elif args.row == "chunk_ablation":
                for k in (4, 1):
                    # same env steps per iteration (and between episode boundaries) for both k
                    out.append(
                        ppo(
                            f"ablation_k{k}_seed{s}",
                            sft(10, s),
                            s,
                            args.steps,
                            args.episodes,
                            chunk=k,
                            tasks=ABLATION_TASKS,
                            max_demos_per_task=10,
                            rollout_chunks=TUNED["rollout_chunks"] * 4 // k,
                        )
                    )
            elif args.row == "mt50":
                demos50 = SFT / "demos_mt50_10.h5"
                if not demos50.exists():
                    collect_demos(
                        # the scripts as shipped, as for the stored MT50 rows
                        CollectConfig(
                            env="metaworld/mt50",
                            out=demos50,
                            episodes_per_task=10,
                            expert_fixes=False,
                        )
                    )
                init = sft(10, s, demos50, name=f"mt50_sft10_seed{s}", episodes=args.episodes)
                out.append(
                    ppo(
                        f"mt50_ppo_selfbc_seed{s}",
                        init,
                        s,
                        args.steps,
                        args.episodes,
                        demos=demos50,
                        envs_per_task=1,
                        rollout_chunks=32,
                    )
                )
            store = store_runs(args, out)  # after every seed: a killed job keeps its runs
    if args.table:
        print(table(store))
    if args.plot:
        plot(store, RESULTS.with_name("ppo_mt10_learning_curves.png"))


def plot(store, path: Path) -> None:
    """Eval success (10 goals per task during training, 50 at the end) vs env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    colors = {}
    for key, data in store["rows"].items():
        if key not in PLOT_ROWS:
            continue
        for r in data["runs"]:
            name = r["name"].rsplit("_seed", 1)[0] + ("" if ":" in key else "_v1")
            color = colors.setdefault(name, f"C{len(colors)}")
            xs = [h["env_steps"] for h in r["history"]]
            ys = [h["success"] for h in r["history"]]
            ax.plot(xs, ys, color=color, alpha=0.8, label=name if r["seed"] == 0 else None)
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval success (deterministic)")
    ax.set_ylim(0.5, 1.0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _ms(vals) -> str:
    v = np.asarray(vals, float)
    return f"{v.mean():.3f} ± {v.std():.3f}" if len(v) > 1 else f"{v.mean():.3f}"


def pooled_ci(runs: list[dict], draws: int = 4000, seed: int = 0) -> tuple[float, float]:
    """95 % bootstrap interval of the success rate over all runs' evaluation episodes pooled,
    resampling episodes within each (seed, task) cell: the evaluation noise of the pooled
    mean, not the seed-to-seed spread (that is the ± column)."""
    rng = np.random.default_rng(seed)
    cells = []
    for r in runs:
        n = r["mean"]["episodes"] // len(r["tasks"])
        cells += [(n, rate) for rate in r["tasks"].values()]
    n, p = np.array([c[0] for c in cells]), np.array([c[1] for c in cells])
    means = (rng.binomial(n, p, size=(draws, len(cells))) / n).mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def table(store) -> str:
    lines = [
        "| row | runs | success | pooled 95 % CI | mean len (succ.) | len p10 | shortest-10 % "
        "| wall-clock / run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for data in store["rows"].values():
        groups: dict[str, list] = {}
        for r in data["runs"]:
            groups.setdefault(r["name"].rsplit("_seed", 1)[0], []).append(r)
        for name, runs in groups.items():
            lo, hi = pooled_ci(runs)
            lines.append(
                f"| {name} | {len(runs)} | {_ms([r['mean']['success'] for r in runs])} | "
                f"[{lo:.3f}, {hi:.3f}] | {_ms([r['mean']['length_success'] for r in runs])} | "
                f"{_ms([r['mean']['length_p10'] for r in runs])} | "
                f"{_ms([r['mean']['length_shortest10_mean'] for r in runs])} | "
                f"{np.mean([r['seconds'] for r in runs]) / 60:.1f} min |"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
