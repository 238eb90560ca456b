"""Adaptive chunking and chunk EMA on MetaWorld's MLP chunk policies, under the push
perturbation (the object moved by (P, P) mm a step).

    .venv/bin/python benchmarks/metaworld_steering.py

Policy: the chunked PPO + self-BC MLP (h = 4, `mt10-500k`, seed 0, from the MT10 benchmark
runs in runs/bench/). Tasks with a free object the wrapper can move: push-v3, pick-place-v3.
Executors: open loop (the policy's own), closed loop, adaptive chunking (tau 0.97), chunk
EMA (lambda 0.5); P = 0 and 2 mm a step; 20 held-out goals per task. Rows go to
benchmarks/results/metaworld_steering.json.
"""

from __future__ import annotations

import json
import platform
import time
from datetime import date
from pathlib import Path

import torch

from chunkrl.eval import evaluate
from chunkrl.eval.report import summarize_results
from chunkrl.policies import load_policy

POLICIES = {"mt10-500k": Path("runs/bench/mt10-500k_seed0/policy.safetensors")}
TASKS = ["push-v3", "pick-place-v3"]
EXECUTORS = {
    "open_loop": {},
    "closed_loop": {},
    "adaptive": {"tau": 0.97},
    "ema": {"lam": 0.5},
}
OUT = Path("benchmarks/results/metaworld_steering.json")


def main() -> None:
    torch.set_num_threads(1)
    rows = []
    for name, path in POLICIES.items():
        policy = load_policy(path).eval()
        for perturb in (0.0, 2.0):
            for ex, kwargs in EXECUTORS.items():
                t0 = time.perf_counter()
                res = evaluate(
                    policy,
                    "metaworld/mt10",
                    20,
                    tasks=TASKS,
                    executor=ex,
                    executor_kwargs=dict(kwargs),
                    envs_per_task=10,
                    perturb=perturb,
                    progress=False,
                )
                s = summarize_results(res)
                row = {
                    "policy": name,
                    "executor": ex,
                    "perturb_mm": perturb,
                    "success": s["mean"]["success"],
                    "per_task": {t: m["success"] for t, m in s["tasks"].items()},
                    "length_success": s["mean"]["length_success"],
                    "seconds": time.perf_counter() - t0,
                    "date": str(date.today()),
                    "machine": f"{platform.machine()}, 2 CPU cores",
                }
                rows.append(row)
                print(
                    json.dumps(
                        {k: row[k] for k in ("policy", "executor", "perturb_mm", "per_task")}
                    )
                )
    OUT.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
