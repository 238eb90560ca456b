"""MT10 SFT table: chunked BC (h = 4) from 10 and 100 scripted demos per task, over seeds.

    .venv/bin/python benchmarks/sft_table.py --preset mt10 --seeds 0 1 2 --demos 10
    .venv/bin/python benchmarks/sft_table.py --preset defaults --expert-as-shipped --seeds 0 1 2

Each policy is `chunkrl train --preset <preset>` on the first N demos per task of one
100-demos-per-task file (goal seeds 0.., collected once into runs/bench/sft/), evaluated on 50
held-out goals per task (seeds 1 000 000+). `--preset defaults` is `BCConfig()` (no input
features); `mt10` adds the relative-position features. `--expert-as-shipped` learns from demos
of MetaWorld's reach script as shipped instead of chunkrl's corrected one (experts/metaworld.py).
Writes benchmarks/results/<stem>.{json,md}; runs live in runs/bench/sft/.
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import time
from dataclasses import replace
from datetime import date
from pathlib import Path

import numpy as np

from chunkrl.algos import BC_PRESETS, BCConfig, train_bc
from chunkrl.data.collect import collect_if_missing

ROOT = Path("runs/bench/sft")
PAPER = {10: (0.70, 69.5, 66.62), 100: (0.89, 67.8, 65.65)}
PRESETS = {"defaults": BCConfig(), "mt10": BC_PRESETS["mt10"]}
# (preset, demos of the shipped scripts) -> results file stem (the stored raw results)
STEMS = {
    ("defaults", True): "sft_mt10",
    ("mt10", True): "sft_mt10_rel",
    ("mt10", False): "sft_mt10_relfx",
    ("defaults", False): "sft_mt10_fx",
}
DESCRIBE = {"defaults": "", "mt10": ", relative features"}


def demos_file(shipped: bool) -> Path:
    """The 100-demos-per-task MT10 file (collected if missing)."""
    path = ROOT / ("demos_mt10_100.h5" if shipped else "demos_mt10_100_fixed.h5")
    return collect_if_missing(path, episodes_per_task=100, expert_fixes=not shipped)


def bc_config(
    preset: str, dataset: Path, demos: int, seed: int, steps: int, episodes: int, run_dir: Path
) -> BCConfig:
    """The preset with this row's data, seed, budget and evaluation."""
    cfg = copy.deepcopy(PRESETS[preset])
    cfg = replace(cfg, dataset=dataset, max_demos_per_task=demos)
    cfg.run = replace(cfg.run, run_dir=run_dir, seed=seed, overwrite=True, progress=False)
    cfg.optim = replace(cfg.optim, steps=steps)
    cfg.eval = replace(cfg.eval, episodes=episodes)
    return cfg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="mt10")
    ap.add_argument(
        "--expert-as-shipped",
        action="store_true",
        help="learn from demos of MetaWorld's scripts as shipped (reach aims the hand, not the TCP)",
    )
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--demos", type=int, nargs="+", default=[10, 100], help="demos per task")
    ap.add_argument("--episodes", type=int, default=50, help="evaluation episodes per task")
    ap.add_argument("--steps", type=int, default=20_000, help="BC updates")
    ap.add_argument("--dataset", type=Path, help="use this demo file instead of collecting one")
    ap.add_argument(
        "--out", type=Path, help="results JSON (default benchmarks/results/<stem>.json)"
    )
    ap.add_argument("--runs", type=Path, default=ROOT, help="folder for the run folders")
    args = ap.parse_args()
    shipped = args.expert_as_shipped
    dataset = args.dataset or demos_file(shipped)
    tag = args.preset + ("_shipped" if shipped else "")
    rows = {}
    for n in args.demos:
        runs = []
        for seed in args.seeds:
            t0 = time.time()
            run_dir = args.runs / f"sft{n}_{tag}_seed{seed}"
            cfg = bc_config(args.preset, dataset, n, seed, args.steps, args.episodes, run_dir)
            m = train_bc(cfg)["report"]["summary"]
            runs.append(
                {
                    "seed": seed,
                    "run_dir": str(run_dir),
                    "seconds": time.time() - t0,
                    "mean": m["mean"],
                    "tasks": {t: v["success"] for t, v in m["tasks"].items()},
                }
            )
            print(
                f"SFT{n} seed {seed}: success {m['mean']['success']:.3f} "
                f"{m['mean']['success_ci95']} ({time.time() - t0:.0f} s)",
                flush=True,
            )
        rows[n] = runs
    out_path = args.out or Path(f"benchmarks/results/{STEMS[(args.preset, shipped)]}.json")
    out = {
        "date": str(date.today()),
        "machine": f"{platform.node()} {platform.processor()}, 2 cores",
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "dataset": str(dataset),
        "rows": {str(k): v for k, v in rows.items()},
    }
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(out, indent=2))
    md = table(rows, args)
    out_path.with_suffix(".md").write_text(md + "\n")
    print(md)


def _ms(vals):
    v = np.asarray(vals, float)
    return f"{v.mean():.3f} ± {v.std():.3f}"


def table(rows, args) -> str:
    source = (
        "MetaWorld's scripts as shipped" if args.expert_as_shipped else "corrected reach script"
    )
    lines = [
        f"MT10, chunked MLP BC h=4{DESCRIBE[args.preset]}, demos of the {source}, "
        f"{len(args.seeds)} training seeds × {args.episodes} eval episodes per task "
        "(mean ± std over seeds)",
        "",
        "| method | success | len p10 | shortest-10 % | mean len (succ.) | paper success "
        "| paper p10 | paper shortest-10 % |",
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
