"""The Ray backend against the process pool, its scaling with the number of actors, and the
arithmetic of a cluster, in one script.

    .venv/bin/python benchmarks/ray_scaling.py --steps 100000 \
        --out benchmarks/results/ray_scaling.json

1. The same `chunkrl finetune` run (the `mt10-500k` preset on reach-v3, 16 envs, 2
   workers, no evaluation) with `--run.backend process` and with `--run.backend ray`:
   whole-run and rollout env steps/s.
2. Rollout throughput with 1, 2, 4 and 8 workers on 16 MT10 envs (the 10 tasks, cycled),
   each backend: the BC policy queried once per chunk for all envs (its mean chunk).
3. What N machines would give: per iteration a rollout of S env steps at N x the measured
   2-worker rate R (one machine like this one each), then the learner's update U (measured
   in part 1): S / (S / (N R) + U). The update becomes the bottleneck from N* = S / (R U).
Run it with nothing else on the machine.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from dataclasses import replace
from datetime import date
from pathlib import Path

import numpy as np
import torch
from bench_setup import preset_on_one_task

from chunkrl.algos import finetune
from chunkrl.envs import ChunkVecEnv, ResetSpec, get_suite, task_env_fns
from chunkrl.policies import load_policy


def finetune_run(init: str, steps: int, backend: str, run_dir: Path) -> dict:
    cfg = preset_on_one_task(Path(init), run_dir)
    cfg.run = replace(cfg.run, backend=backend, num_workers=2)
    cfg.ppo = replace(cfg.ppo, steps=steps)
    cfg.eval = replace(cfg.eval, every=0, final_episodes=0)
    t0 = time.perf_counter()
    r = finetune(cfg)
    wall = time.perf_counter() - t0
    split = r["timing"]
    return {
        "env_steps_per_s": r["env_steps"] / wall,
        "rollout_steps_per_s": r["env_steps"] / split["rollout"],
        "wall_s": wall,
        "iterations": r["iterations"],
        "steps_per_iteration": r["env_steps"] / r["iterations"],
        "update_s_per_iteration": split["update"] / r["iterations"],
        "split_s": split,
    }


def rollout_rate(policy, backend: str, workers: int, decisions: int) -> float:
    """Env steps/s of `decisions` policy-in-the-loop chunk steps on 16 MT10 envs."""
    tasks = list(get_suite("metaworld/mt10").tasks)
    fns = task_env_fns("metaworld/mt10", [tasks[i % 10] for i in range(16)])
    with ChunkVecEnv(fns, num_workers=workers, backend=backend) as venv:
        obs = venv.reset_envs(list(range(16)), [ResetSpec(s) for s in range(16)])
        steps, t0 = 0, time.perf_counter()
        for _ in range(decisions):
            out = venv.step(policy.predict(obs))
            obs, steps = out.obs, steps + int(out.steps.sum())
        return steps / (time.perf_counter() - t0)


def cluster_estimate(fine: dict, rate_2: float) -> dict:
    s, u = fine["steps_per_iteration"], fine["update_s_per_iteration"]
    rows = {n: s / (s / (n * rate_2) + u) for n in (1, 2, 4, 8, 16, 32, 64)}
    return {"machines_env_steps_per_s": rows, "update_bound_from_machines": s / (rate_2 * u)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--init", default="runs/bench/sft_mt10_seed0/policy.safetensors")
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--decisions", type=int, default=300)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--run-dir", type=Path, default=Path("runs/bench/ray_scaling"))
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    record: dict = {
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}
    }
    fine = {b: finetune_run(args.init, args.steps, b, args.run_dir / b) for b in ("process", "ray")}
    fine["ray_over_process"] = fine["ray"]["env_steps_per_s"] / fine["process"]["env_steps_per_s"]
    record["finetune"] = fine
    print(json.dumps(fine, indent=2), flush=True)
    policy = load_policy(args.init).eval()
    scaling = {}
    for backend in ("process", "ray"):
        scaling[backend] = {
            n: rollout_rate(policy, backend, n, args.decisions) for n in args.workers
        }
        print(backend, {n: round(v) for n, v in scaling[backend].items()}, flush=True)
    record["scaling_env_steps_per_s"] = scaling
    rate_2 = scaling["ray"].get(2, float(np.max(list(scaling["ray"].values()))))
    record["cluster"] = cluster_estimate(fine["ray"], rate_2)
    print(json.dumps(record["cluster"], indent=2))
    record.update(date=str(date.today()), machine=f"{platform.node()}, 2 cores")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=2) + "\n")
    sys.exit(0)


if __name__ == "__main__":
    main()
