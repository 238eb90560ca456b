"""Self-guidance and adaptive chunking on Push-T: So et al.'s Table 1 on our Push-T.

    .venv/bin/python benchmarks/pusht_sg_ac.py --rows train --seeds 0 1 2
    .venv/bin/python benchmarks/pusht_sg_ac.py --rows table --seeds 0 1 2
    .venv/bin/python benchmarks/pusht_sg_ac.py --rows static compute --seeds 0
    .venv/bin/python benchmarks/pusht_sg_ac.py --table

Demos: 500 scripted episodes (`chunkrl collect --env pusht/pusht`). Policy: `chunkrl train
--preset pusht-dp` per seed, keeping the update-2000 checkpoint as BID's weak policy.
Rows (Push-T score = max over the episode of min(coverage / 0.95, 1), and success, over
`--episodes` held-out starts per cell; the perturbation moves the block (P, P) px a step):
  table:    closed loop (a new chunk every step), P = 0..3, methods vanilla DP, EMA
            (lambda 0.5), BID (N = 15 and 15 weak samples, 3 modes, decay 0.5: the reference's
            Push-T settings), SG (w 0.3), AC (tau 0.99),
            SG+AC — So et al.'s stochastic setting; every method samples with DDPM-30
  static:   open loop, 8 of the 16 actions per chunk, P = 0: DP vs SG+AC (w 0.3, tau 0.99)
  compute:  network evaluations and policy latency per control step at batch 1
Each cell appends to benchmarks/results/pusht_sg_ac.json; `--table` prints mean ± std over
seeds.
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
import torch
from rows_file import upsert_row

from chunkrl.algos import BC_PRESETS, train_bc
from chunkrl.data.collect import collect_if_missing
from chunkrl.eval import evaluate
from chunkrl.eval.report import summarize_results, write_report
from chunkrl.policies import load_policy
from chunkrl.steering import BIDSource

ROOT = Path("runs/bench/pusht")
DEMOS = ROOT / "pusht_500.h5"
RESULTS = Path("benchmarks/results/pusht_sg_ac.json")
CURVES = Path("benchmarks/results/pusht_sg_ac_loss.png")
WEAK_STEP = 2000
SAMPLING = {"sampler": "ddpm", "sample_steps": 30}
"""Every method samples with DDPM-30 (the `pusht-dp` preset's sampler; the checkpoints trained
before it carry DDIM-10, the sampler of benchmarks/results/pusht_sg_ac_ddim10.json)."""
SG_WEIGHT = 0.3
AC_TAU = 0.99
"""w 0.3: SG+AC at w 0.1 / 0.3 / 0.5 / 1 / 2.23 under DDPM-30 on seeds 0 and 2, P = 0-2, checked
at 0.1 / 0.3 on seed 1 (benchmarks/pusht_sampler_screen.py --screen sg-weight): 0.3 gains at
P = 1 and 2 and loses a little at P = 0; 0.5 loses at P = 0, and from 1 up the policy fails.
tau 0.99: under DDPM-30 on seeds 0 and 1 at P = 0 (--screen steering) AC tau 0.97, the DDIM-10
table's choice, costs 0.03-0.05 where 0.99 does not. (DDIM-10: w 0.25 from 0.1, 0.25, 0.5, 1,
2.23 and tau 0.97 from 0.95, 0.97, 0.99: benchmarks/results/pusht_sg_tuning.json.)"""
METHODS = {  # name -> (executor, executor kwargs, self-guidance weight, BID)
    "DP": ("closed_loop", {}, 0.0, False),
    "EMA": ("ema", {"lam": 0.5}, 0.0, False),
    "BID": ("replan", {}, 0.0, True),
    "SG": ("closed_loop", {}, SG_WEIGHT, False),
    "AC": ("adaptive", {"tau": AC_TAU}, 0.0, False),
    "SG+AC": ("adaptive", {"tau": AC_TAU}, SG_WEIGHT, False),
}
STATIC = {
    "DP": ("open_loop", {"n_exec": 8}, 0.0, False),
    "SG+AC": ("adaptive", {"tau": 0.99}, SG_WEIGHT, False),
}


def demos() -> Path:
    return collect_if_missing(DEMOS, env="pusht/pusht", episodes_per_task=500)


def train(seed: int, name: str = "dp", updates: int | None = None, threads: int = 0) -> Path:
    """`chunkrl train --preset pusht-dp` for `seed` (`updates`: --optim.steps; `threads`:
    --run.num-threads, 0 = every core), into runs/bench/pusht/<name>_seed<seed>; reused if it
    exists, resumed from its last checkpoint if it was stopped (train_seconds.txt then holds
    only the last part's seconds, and says so)."""
    run_dir = ROOT / f"{name}_seed{seed}"
    if not (run_dir / "policy.safetensors").exists():
        resume = (run_dir / "checkpoints" / "last_state.safetensors").exists()
        cfg = copy.deepcopy(BC_PRESETS["pusht-dp"])
        cfg.dataset = demos()
        if updates is not None:
            cfg.optim = replace(cfg.optim, steps=updates)
        cfg.run = replace(
            cfg.run,
            run_dir=run_dir,
            seed=seed,
            keep_checkpoints=True,
            checkpoint_every=WEAK_STEP,
            overwrite=not resume,
            resume=resume,
            num_threads=threads,
        )
        cfg.eval = replace(cfg.eval, episodes=0)
        t0 = time.perf_counter()
        train_bc(cfg)
        note = " (resumed: the seconds after the resumption)" if resume else ""
        (run_dir / "train_seconds.txt").write_text(f"{time.perf_counter() - t0:.1f}{note}\n")
    return run_dir


def run_cell(seed, method, spec, perturb, episodes, envs, video=0, setting="closed") -> dict:
    run_dir = train(seed)
    policy = load_policy(run_dir / "policy.safetensors").eval()
    executor, kwargs, w, bid = spec
    policy.set_sampling(sg_weight=w, **SAMPLING)
    source = None
    if bid:
        weak = load_policy(run_dir / "checkpoints" / f"policy_{WEAK_STEP:07d}.safetensors").eval()
        weak.set_sampling(**SAMPLING)
        source = BIDSource(policy, weak, samples=15)
    t0 = time.perf_counter()
    results = evaluate(
        policy,
        "pusht/pusht",
        episodes,
        executor=executor,
        executor_kwargs=dict(kwargs),
        envs_per_task=envs,
        perturb=perturb,
        chunk_source=source,
        video_episodes=video,
        progress=False,
    )
    seconds = time.perf_counter() - t0
    name = f"{setting}_{method.replace('+', '_')}_P{perturb:g}_seed{seed}"
    meta = {"title": f"{method} P={perturb:g} seed {seed} ({setting})", "perturb": perturb}
    report = write_report(results, ROOT / "eval" / name, meta, fps=10) if video else None
    m = summarize_results(results)["mean"]
    return {
        "setting": setting,
        "method": method,
        "perturb": perturb,
        "seed": seed,
        "episodes": episodes,
        "score": m["score"],
        "success": m["success"],
        "evaluations_per_step": m.get("evaluations_per_step"),
        "policy_ms_per_step": m.get("policy_ms_per_step"),
        "eval_seconds": seconds,
        "batch_envs": envs,
        "videos": report["videos"] if report else [],
        "machine": f"{platform.machine()}, 2 CPU cores",
        "date": str(date.today()),
    }


def store(row: dict) -> None:
    """Append (or replace) one cell; seeds may run as parallel processes."""
    upsert_row(RESULTS, row, key=("setting", "method", "perturb", "seed", "batch_envs"))
    print(
        json.dumps(
            {k: row[k] for k in ("setting", "method", "perturb", "seed", "score", "success")}
        )
    )


def table() -> str:
    rows = json.loads(RESULTS.read_text())
    lines = []
    for setting, methods, ps in (("closed", METHODS, (0, 1, 2, 3)), ("static", STATIC, (0,))):
        cells = [r for r in rows if r["setting"] == setting and r["batch_envs"] > 1]
        if not cells:
            continue
        lines += [f"\n{setting} loop: score (success), mean ± std over seeds", ""]
        lines += [
            "| method | " + " | ".join(f"P = {p}" for p in ps) + " |",
            "|---" * (len(ps) + 1) + "|",
        ]
        for m in methods:
            out = []
            for p in ps:
                rs = [r for r in cells if r["method"] == m and r["perturb"] == p]
                if not rs:
                    out.append("—")
                    continue
                sc, su = np.array([r["score"] for r in rs]), np.array([r["success"] for r in rs])
                n = f"{len(rs)} seed{'s' if len(rs) > 1 else ''}"
                out.append(f"{sc.mean():.3f} ± {sc.std():.3f} ({su.mean():.2f}; {n})")
            lines.append(f"| {m} | " + " | ".join(out) + " |")
    lines += ["\nSG+AC minus DP / minus BID, closed loop, per seed (score)", ""]
    closed = [r for r in rows if r["setting"] == "closed" and r["batch_envs"] > 1]
    for p in (0, 1, 2, 3):
        cell = {(r["method"], r["seed"]): r["score"] for r in closed if r["perturb"] == p}
        seeds = sorted({sd for (m, sd) in cell if m == "SG+AC"})
        diffs = [
            f"seed {sd}: {cell[('SG+AC', sd)] - cell[('DP', sd)]:+.3f} / "
            f"{cell[('SG+AC', sd)] - cell.get(('BID', sd), float('nan')):+.3f}"
            for sd in seeds
            if ("DP", sd) in cell
        ]
        lines.append(f"- P = {p}: " + "; ".join(diffs))
    comp = [r for r in rows if r["batch_envs"] == 1]
    if comp:
        lines += ["\ncompute at batch 1 (network evaluations, policy ms per control step)", ""]
        lines += ["| method | evaluations / step | policy ms / step | × DP | seeds |"]
        lines += ["|---|---|---|---|---|"]
        ms = {m: [r["policy_ms_per_step"] for r in comp if r["method"] == m] for m in METHODS}
        for m, v in ms.items():
            if v:
                ev = next(r["evaluations_per_step"] for r in comp if r["method"] == m)
                ratio = np.mean(v) / np.mean(ms["DP"])
                lines.append(f"| {m} | {ev:.0f} | {np.mean(v):.2f} | {ratio:.2f} | {len(v)} |")
    return "\n".join(lines)


def plot_curves() -> None:
    """Training loss of every seed's run, one PNG beside the results."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [r for r in sorted(ROOT.glob("dp_seed*")) if (r / "learning_curve.json").exists()]
    if len(runs) < 3:  # a fresh clone, or some seeds only: keep the stored PNG of all three
        print(f"{len(runs)} finished training runs under {ROOT}: {CURVES} left as it is")
        return
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for run in runs:
        curve = json.loads((run / "learning_curve.json").read_text()).get("loss", [])
        if curve:
            x, y = zip(*curve)
            ax.plot(x, y, lw=1, label=run.name)
    ax.set_yscale("log")
    ax.set_xlabel("update")
    ax.set_ylabel("noise-prediction loss")
    ax.set_title("pusht-dp training (runs/bench/pusht)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(CURVES, dpi=110)
    plt.close(fig)


def main() -> None:
    torch.set_num_threads(1)  # the env workers use the other core; more threads oversubscribe
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--rows", nargs="*", default=[], choices=["train", "table", "static", "compute"]
    )
    ap.add_argument("--seeds", nargs="*", type=int, default=[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument(
        "--bid-episodes", type=int, default=100, help="BID costs 30x: fewer episodes, if need be"
    )
    ap.add_argument("--perturb", nargs="*", type=float, default=[0, 1, 2, 3])
    ap.add_argument("--methods", nargs="*", default=list(METHODS))
    ap.add_argument(
        "--train-threads", type=int, default=0, help="--run.num-threads of `train` (0: every core)"
    )
    ap.add_argument("--table", action="store_true")
    ap.add_argument("--redo", action="store_true", help="rerun cells already stored")
    args = ap.parse_args()
    stored = (
        set()
        if args.redo or not RESULTS.exists()
        else {
            (r["setting"], r["method"], r["perturb"], r["seed"], r["batch_envs"])
            for r in json.loads(RESULTS.read_text())
        }
    )
    for seed in args.seeds:
        if "train" in args.rows:
            train(seed, threads=args.train_threads)
        if "table" in args.rows:
            for p in args.perturb:
                for m in args.methods:
                    if ("closed", m, p, seed, 50) in stored:
                        continue
                    n = args.bid_episodes if m == "BID" else args.episodes
                    video = 1 if seed == 0 else 0
                    store(run_cell(seed, m, METHODS[m], p, n, 50, video=video))
        if "static" in args.rows:
            for m, spec in STATIC.items():
                store(run_cell(seed, m, spec, 0.0, args.episodes, 50, setting="static"))
        if "compute" in args.rows:
            for m in ("DP", "SG+AC", "BID"):
                store(run_cell(seed, m, METHODS[m], 0.0, 2, 1, setting="closed"))
    if args.table:
        print(table())
        plot_curves()


if __name__ == "__main__":
    main()
