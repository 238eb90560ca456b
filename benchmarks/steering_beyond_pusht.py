"""Steering beyond Push-T: the executors on the other families' chunk policies, and SG+AC
against DP on a MetaWorld task, all under the push perturbation of `envs/wrappers.py`.

    .venv/bin/python benchmarks/steering_beyond_pusht.py --parts mlp act dp

Parts (a row per part, task, executor and P into benchmarks/results/steering_beyond_pusht.json):
  mlp: MT10's chunked PPO + self-BC MLP (h = 4, the `mt10-500k` run of seed 0 in
       runs/bench/) on push-v3 and pick-place-v3, 20 held-out goals each, P = 0 and 2 mm a
       step (the object moved by (P, P) mm).
  act: the Transfer Cube ACT (`aloha-act`, seed 0, h = 20, runs/bench/aloha/) on Transfer
       Cube, 50 held-out episodes, P = 0, 0.1 and 0.5 mm a step (the cube moved); strict success.
  dp:  a diffusion policy with the `pusht-dp` settings trained 20 000 updates on 100 scripted
       push-v3 demos (runs/bench/steering/); DP, SG (w 0.3, as in the Push-T table), AC
       (tau 0.99), SG+AC, every step closed loop with DDPM-30, 50 held-out goals, P = 0, 0.5
       and 2 mm.
Executors: open loop (each chunk whole), closed loop (the first action of a new chunk every
step), adaptive chunking, chunk EMA (lambda 0.5) and, for ACT, its temporal ensembling.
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

import torch

from chunkrl.algos import BC_PRESETS, train_bc
from chunkrl.data.collect import collect_if_missing
from chunkrl.eval import evaluate
from chunkrl.eval.report import summarize_results
from chunkrl.policies import load_policy

OUT = Path("benchmarks/results/steering_beyond_pusht.json")
ROOT = Path("runs/bench/steering")
MLP = Path("runs/bench/mt10-500k_seed0/policy.safetensors")
ACT = Path("runs/bench/aloha/act_transfer_cube_seed0/policy.safetensors")
DP_UPDATES = 20_000
EXECUTORS = {  # name -> (executor, kwargs, self-guidance weight)
    "open loop": ("open_loop", {}, 0.0),
    "closed loop": ("closed_loop", {}, 0.0),
    "adaptive chunking": ("adaptive", {"tau": 0.97}, 0.0),
    "chunk EMA": ("ema", {"lam": 0.5}, 0.0),
}
PARTS = {  # part -> (env, tasks, episodes per task, envs per task, P values, executors)
    "mlp": ("metaworld/mt10", ["push-v3", "pick-place-v3"], 20, 10, (0.0, 2.0), EXECUTORS),
    "act": (
        "aloha/transfer_cube",
        None,
        50,
        10,
        (0.0, 0.1, 0.5),
        {**EXECUTORS, "temporal ensembling": ("temporal_ensemble", {}, 0.0)},
    ),
    "dp": (
        "metaworld/push-v3",
        None,
        50,
        10,
        (0.0, 0.5, 2.0),
        {
            "DP": ("closed_loop", {}, 0.0),
            "SG": ("closed_loop", {}, 0.3),
            "AC": ("adaptive", {"tau": 0.99}, 0.0),
            "SG+AC": ("adaptive", {"tau": 0.99}, 0.3),
        },
    ),
}


def diffusion_on_push() -> Path:
    """`chunkrl collect --env metaworld/push-v3 --episodes-per-task 100`, then `chunkrl train
    --preset pusht-dp --optim.steps 20000` on those demos (both reused if they exist)."""
    demos, run_dir = ROOT / "push_100.h5", ROOT / "dp_push_seed0"
    collect_if_missing(demos, env="metaworld/push-v3", episodes_per_task=100)
    if not (run_dir / "policy.safetensors").exists():
        cfg = copy.deepcopy(BC_PRESETS["pusht-dp"])
        cfg.dataset = demos
        cfg.optim = replace(cfg.optim, steps=DP_UPDATES)
        cfg.run = replace(cfg.run, run_dir=run_dir, seed=0, overwrite=True, progress=False)
        cfg.eval = replace(cfg.eval, episodes=0)
        t0 = time.perf_counter()
        train_bc(cfg)
        (run_dir / "train_seconds.txt").write_text(f"{time.perf_counter() - t0:.1f}\n")
    return run_dir / "policy.safetensors"


def run_part(part: str, mlp: Path = MLP) -> list[dict]:
    env, tasks, episodes, envs, perturbs, executors = PARTS[part]
    path = {"mlp": mlp, "act": ACT}.get(part) or diffusion_on_push()
    policy = load_policy(path).eval()
    rows = []
    for perturb in perturbs:
        for name, (executor, kwargs, w) in executors.items():
            if part == "dp":  # DDPM-30 is the checkpoint's own sampler (the preset's)
                policy.set_sampling(sg_weight=w)
            t0 = time.perf_counter()
            res = evaluate(
                policy,
                env,
                episodes,
                tasks=tasks,
                executor=executor,
                executor_kwargs=dict(kwargs),
                envs_per_task=envs,
                perturb=perturb,
                progress=False,
            )
            s = summarize_results(res)
            row = {
                "part": part,
                "policy": str(path),
                "method": name,
                "perturb": perturb,
                "success": s["mean"]["success"],
                "per_task": {t: m["success"] for t, m in s["tasks"].items()},
                "length_success": s["mean"]["length_success"],
                "evaluations_per_step": s["mean"].get("evaluations_per_step"),
                "seconds": time.perf_counter() - t0,
                "date": str(date.today()),
                "machine": f"{platform.machine()}, 2 CPU cores",
            }
            rows.append(row)
            print(json.dumps({k: row[k] for k in ("part", "method", "perturb", "per_task")}))
    return rows


def main() -> None:
    torch.set_num_threads(1)  # the env workers use the cores
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", nargs="+", choices=list(PARTS), default=list(PARTS))
    ap.add_argument(
        "--mlp",
        type=Path,
        default=MLP,
        help="the mlp part's policy: an `mt10-500k` run of seed 0 from the SFT10 policy of seed 0",
    )
    args = ap.parse_args()
    for part in args.parts:
        rows = run_part(part, args.mlp)
        old = json.loads(OUT.read_text()) if OUT.exists() else []
        OUT.write_text(json.dumps([r for r in old if r["part"] != part] + rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
