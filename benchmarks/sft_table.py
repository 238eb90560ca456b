"""MT10 SFT table (issue 2): chunked BC (h=4) from 10 and 100 scripted demos per task.

    .venv/bin/python benchmarks/sft_table.py [--seeds 0 1 2] [--episodes 50]

Collects 100 demos per task once (goal seeds 0..), trains on the first 10 / all 100 of each
task for every seed, evaluates each policy on 50 held-out goals per task (seeds 1 000 000+),
and writes benchmarks/results/sft_mt10.{json,md}. Runs live in runs/bench/sft/.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np

from chunkrl.algos import BCConfig, train_bc
from chunkrl.data.collect import CollectConfig, collect_demos

ROOT = Path("runs/bench/sft")
PAPER = {10: (0.70, 69.5, 66.62), 100: (0.89, 67.8, 65.65)}
# --features: run-name infix -> the policies' BCConfig settings and which demos they learn
# from (mt10_table.py uses the same runs). expert_fixes: demos of the corrected reach script
# (experts/metaworld.py); the rows before it was corrected used the scripts as shipped.
FEATURES: dict[str, dict] = {
    "": {},
    "rel": {"obs_features": "metaworld_relative"},
    "relmh": {"obs_features": "metaworld_relative", "task_heads": True},
    "relfx": {"obs_features": "metaworld_relative", "expert_fixes": True},
    "relfxw": {"obs_features": "metaworld_relative", "expert_fixes": True, "hidden": (512,) * 3},
}
DEMOS = {False: ROOT / "demos_mt10_100.h5", True: ROOT / "demos_mt10_100_fixed.h5"}


def demos_file(variant: dict) -> Path:
    """The 100-demos-per-task MT10 file a variant learns from (collected if missing; rows
    with fewer demos take the first N per task)."""
    fixes = variant.get("expert_fixes", False)
    path = DEMOS[fixes]
    if not path.exists():
        collect_demos(CollectConfig(out=path, episodes_per_task=100, expert_fixes=fixes))
    return path


def bc_settings(variant: dict) -> dict:
    return {k: v for k, v in variant.items() if k != "expert_fixes"}


DESCRIBE = {
    "": "",
    "rel": ", relative features",
    "relmh": ", relative features, task heads",
    "relfx": ", relative features, demos of the corrected reach script",
    "relfxw": ", relative features, corrected reach demos, 3 x 512 hidden units",
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--demos", type=int, nargs="+", default=[10, 100])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument(
        "--features",
        choices=sorted(FEATURES),
        default="",
        help="rel: policies also see hand/object/goal differences (obs_features=metaworld_relative); "
        "relmh: and have one output layer per task (task_heads); relfx: rel, learning from demos "
        "of the corrected reach script (demos_mt10_100_fixed.h5); relfxw: relfx with 3 x 512 "
        "hidden units; "
        "runs are sft<N>rel_seed<S>, results sft_mt10_rel.{json,md}",
    )
    args = ap.parse_args()
    features = bc_settings(FEATURES[args.features])
    demos = demos_file(FEATURES[args.features])
    rows = {}
    for n in args.demos:
        runs = []
        for seed in args.seeds:
            t0 = time.time()
            r = train_bc(
                BCConfig(
                    dataset=demos,
                    run_dir=ROOT / f"sft{n}{args.features}_seed{seed}",
                    **features,
                    max_demos_per_task=n,
                    steps=args.steps,
                    seed=seed,
                    eval_episodes=args.episodes,
                    overwrite=True,
                    progress=False,
                )
            )
            m = r["report"]["summary"]
            runs.append(
                {
                    "seed": seed,
                    "seconds": time.time() - t0,
                    "mean": m["mean"],
                    "tasks": {t: v["success"] for t, v in m["tasks"].items()},
                }
            )
            print(
                f"SFT{n} seed {seed}: success {m['mean']['success']:.3f} "
                f"({time.time() - t0:.0f} s)",
                flush=True,
            )
        rows[n] = runs
    out = {
        "date": str(date.today()),
        "machine": f"{platform.node()} {platform.processor()}, 2 cores",
        "args": vars(args),
        "rows": {str(k): v for k, v in rows.items()},
    }
    Path("benchmarks/results").mkdir(parents=True, exist_ok=True)
    stem = "sft_mt10" + (f"_{args.features}" if args.features else "")
    Path(f"benchmarks/results/{stem}.json").write_text(json.dumps(out, indent=2))
    md = table(rows, args)
    Path(f"benchmarks/results/{stem}.md").write_text(md + "\n")
    print(md)


def _ms(vals):
    v = np.asarray(vals, float)
    return f"{v.mean():.3f} ± {v.std():.3f}"


def table(rows, args) -> str:
    lines = [
        f"MT10, chunked MLP BC h=4{DESCRIBE[args.features]}, {len(args.seeds)} training seeds × {args.episodes} eval "
        "episodes per task (mean ± std over seeds)",
        "",
        "| method | success | len p10 | shortest-10 % | mean len (succ.) | paper success | paper p10 | paper shortest-10 % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for n, runs in rows.items():
        p = PAPER.get(n, ("—", "—", "—"))
        lines.append(
            f"| SFT{n} | {_ms([r['mean']['success'] for r in runs])} | "
            f"{_ms([r['mean']['length_p10'] for r in runs])} | "
            f"{_ms([r['mean']['length_shortest10_mean'] for r in runs])} | "
            f"{_ms([r['mean']['length_success'] for r in runs])} | {p[0]} | {p[1]} | {p[2]} |"
        )
    tasks = list(next(iter(rows.values()))[0]["tasks"])
    lines += [
        "",
        "Per task success (mean over seeds):",
        "",
        "| task | " + " | ".join(f"SFT{n}" for n in rows) + " |",
        "|---|" + "---|" * len(rows),
    ]
    for t in tasks:
        lines.append(
            f"| {t} | "
            + " | ".join(f"{np.mean([r['tasks'][t] for r in runs]):.3f}" for runs in rows.values())
            + " |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
