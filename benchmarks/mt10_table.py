"""MT10 results table: chunked PPO + self-BC from presets, over seeds, with CIs.

    .venv/bin/python benchmarks/mt10_table.py --preset mt10-500k --seeds 0 1 2
    .venv/bin/python benchmarks/mt10_table.py --preset mt10-1m --seeds 0
    .venv/bin/python benchmarks/mt10_table.py --preset low-data --seeds 0 1
    .venv/bin/python benchmarks/mt10_table.py --preset mt10-500k --ablation ppo-only --seeds 0 1 2
    .venv/bin/python benchmarks/mt10_table.py --table

Each run is exactly `chunkrl train --preset <sft>` on 10 scripted demos per task (collected
once into runs/bench/demos_mt10_10.h5), then `chunkrl finetune --preset <preset>` from that
policy with the run's seed for both; the final evaluation is 50 held-out goals per task. Runs
live in runs/bench/<row>_seed<s>/; each run's numbers are appended to
benchmarks/results/mt10_presets.json, which `--table` reads (per-seed values, mean ± std over
seeds, and a bootstrap 95 % interval over all runs' evaluation episodes pooled).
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
from rows_file import upsert_row

from chunkrl.algos import BC_PRESETS, PPO_PRESETS, finetune, train_bc
from chunkrl.data.collect import collect_if_missing
from chunkrl.eval.metrics import pooled_success_ci

ROOT = Path("runs/bench")
DEMOS = ROOT / "demos_mt10_10.h5"
RESULTS = Path("benchmarks/results/mt10_presets.json")
# which BC preset each PPO preset starts from
SFT_OF = {"mt10-500k": "mt10", "mt10-1m": "mt10", "low-data": "low-data"}
# the paper's ablations: fields changed on top of a preset, group by group (data, like the
# presets); action level keeps the env steps per iteration (4 x the decisions of k = 4)
ABLATIONS = {
    "ppo-only": {"bc": {"enabled": False}},
    "fixed-demos": {"bc": {"grow": False}},
    "action-level": {"ppo": {"chunk": 1, "rollout_chunks": 64}},
}


def sft(name: str, seed: int) -> Path:
    """`chunkrl train --preset name` for this seed (reused if it exists)."""
    run_dir = ROOT / f"sft_{name}_seed{seed}"
    if not (run_dir / "policy.safetensors").exists():
        cfg = copy.deepcopy(BC_PRESETS[name])
        cfg = replace(cfg, dataset=DEMOS)
        cfg.run = replace(cfg.run, run_dir=run_dir, seed=seed, overwrite=True, progress=False)
        cfg.eval = replace(cfg.eval, episodes=50)
        train_bc(cfg)
    return run_dir / "policy.safetensors"


def run(preset: str, ablation: str | None, seed: int) -> dict:
    row = preset + (f":{ablation}" if ablation else "")
    init = sft(SFT_OF[preset], seed)
    cfg = copy.deepcopy(PPO_PRESETS[preset])
    for group, fields in ABLATIONS.get(ablation, {}).items():
        cfg = replace(cfg, **{group: replace(getattr(cfg, group), **fields)})
    run_dir = ROOT / f"{row.replace(':', '_')}_seed{seed}"
    cfg = replace(cfg, init=init)
    cfg.run = replace(cfg.run, run_dir=run_dir, seed=seed, overwrite=True, progress=False)
    t0 = time.time()
    r = finetune(cfg)
    m = r["report"]["summary"]
    sft_summary = json.loads((init.parent / "eval/results.json").read_text())["summary"]
    out = {
        "row": row,
        "seed": seed,
        "run_dir": str(run_dir),
        "seconds": time.time() - t0,
        "env_steps": r["env_steps"],
        "rollout_over_sim_time_median": r["rollout_over_sim_time"],
        "sft_success": sft_summary["mean"]["success"],
        "sft_mean": sft_summary["mean"],
        "mean": m["mean"],
        "tasks": {t: v["success"] for t, v in m["tasks"].items()},
        "history": r["history"],
    }
    print(
        f"{row} seed {seed}: SFT {out['sft_success']:.3f} -> {m['mean']['success']:.3f}, "
        f"length {m['mean']['length_success']:.1f}, shortest-10 % "
        f"{m['mean']['length_shortest10_mean']:.1f} ({out['seconds']:.0f} s)",
        flush=True,
    )
    return out


def store(result: dict) -> None:
    """Append one run (replacing an older run of the same row and seed), under a lock."""
    row = {**result, "date": str(date.today()), "machine": platform.node()}
    upsert_row(RESULTS, row, key=("row", "seed"), nest="runs")


def _pooled_ci(runs: list[dict]) -> tuple[float, float]:
    """Bootstrap 95 % interval of the success rate over every evaluation episode of the runs
    pooled, from each run's stored rate and episode count."""
    return pooled_success_ci(
        [r["mean"]["success"] for r in runs], [r["mean"]["episodes"] for r in runs]
    )


def table() -> str:
    runs = json.loads(RESULTS.read_text())["runs"]
    lines = [
        "| row | seeds | SFT | MT10 success | per seed | pooled 95 % CI | mean length (succ.) "
        "| shortest-10 % | minutes / run | rollout / simulator |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in dict.fromkeys(r["row"] for r in runs):
        rs = sorted((r for r in runs if r["row"] == row), key=lambda r: r["seed"])
        s = np.array([r["mean"]["success"] for r in rs])
        lengths = [r["mean"]["length_success"] for r in rs]
        short = [r["mean"]["length_shortest10_mean"] for r in rs]
        lo, hi = _pooled_ci(rs)
        ci = f"[{lo:.3f}, {hi:.3f}]"
        lines.append(
            f"| {row} | {', '.join(str(r['seed']) for r in rs)} "
            f"| {np.mean([r['sft_success'] for r in rs]):.3f} | {s.mean():.3f} ± {s.std():.3f} "
            f"| {' / '.join(f'{x:.3f}' for x in s)} | {ci} | {np.mean(lengths):.1f} "
            f"| {np.mean(short):.1f} | {np.mean([r['seconds'] for r in rs]) / 60:.1f} "
            f"| {np.mean([r['rollout_over_sim_time_median'] for r in rs]):.2f} |"
        )
    return "\n".join(lines)


def sft_table() -> str:
    """The SFT starts of the stored preset runs (their final evaluations, 50 goals per task),
    from each row's `sft_mean` (older rows: the SFT run's results.json where it is on disk,
    else its success alone)."""
    runs = json.loads(RESULTS.read_text())["runs"]
    lines = [
        "| SFT preset | seeds | MT10 success | per seed | mean length (succ.) | shortest-10 % |",
        "|---|---|---|---|---|---|",
    ]
    for name in dict.fromkeys(SFT_OF.values()):
        # the plain preset rows (an ablation row may start from another SFT checkpoint)
        by_seed = {r["seed"]: r for r in runs if SFT_OF.get(r["row"]) == name}
        if not by_seed:
            continue
        summ = [_sft_mean(name, s, r) for s, r in sorted(by_seed.items())]
        succ = np.array([m["success"] for m in summ])
        lines.append(
            f"| {name} | {', '.join(map(str, sorted(by_seed)))} "
            f"| {succ.mean():.3f} ± {succ.std():.3f} | {' / '.join(f'{x:.3f}' for x in succ)} "
            f"| {_mean_of(summ, 'length_success')} | {_mean_of(summ, 'length_shortest10_mean')} |"
        )
    return "\n".join(lines)


def _sft_mean(name: str, seed: int, row: dict) -> dict:
    if "sft_mean" in row:
        return row["sft_mean"]
    path = ROOT / f"sft_{name}_seed{seed}" / "eval/results.json"
    if path.exists():
        return json.loads(path.read_text())["summary"]["mean"]
    return {"success": row["sft_success"]}


def _mean_of(summaries: list[dict], key: str) -> str:
    """The mean over seeds, or — where a stored row lacks the metric."""
    if any(key not in m for m in summaries):
        return "—"
    return f"{np.mean(np.asarray([m[key] for m in summaries], float)):.1f}"  # null: nan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=sorted(SFT_OF))
    ap.add_argument("--ablation", choices=sorted(ABLATIONS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--table", action="store_true", help="print the table of stored runs")
    args = ap.parse_args()
    if args.table:
        print(table() + "\n\n" + sft_table())
        return
    if args.preset is None:
        ap.error("give --preset (or --table)")
    collect_if_missing(DEMOS, episodes_per_task=10)
    for seed in args.seeds:
        store(run(args.preset, args.ablation, seed))


if __name__ == "__main__":
    main()
