"""Success of a BC policy under ACT-RL's exploration noise: the Gaussian around its chunk.

    .venv/bin/python benchmarks/act_noise.py --checkpoint runs/bench/aloha/act_insertion_seed0/policy.safetensors \
        --env aloha/insertion --log-std -5 -4 -3

Samples every action from `ActorCritic(policy, init_log_std=s)` (k = 8 of each chunk, open
loop, 20 held-out episodes, 4 envs): the training success PPO would see at that log-std.
Rows are appended to benchmarks/results/act_noise.json.
"""

from __future__ import annotations

import argparse
import json
import platform
from datetime import date
from pathlib import Path

from chunkrl.eval import evaluate, summarize_results
from chunkrl.policies import ActorCritic, load_policy

RESULTS = Path("benchmarks/results/act_noise.json")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--env", default="aloha/insertion")
    ap.add_argument("--log-std", type=float, nargs="+", default=[-5.0, -4.0, -3.0])
    ap.add_argument("--episodes", type=int, default=20)
    args = ap.parse_args()
    policy = load_policy(args.checkpoint)
    data = json.loads(RESULTS.read_text()) if RESULTS.exists() else {"runs": []}
    for log_std in args.log_std:
        ac = ActorCritic(policy, init_log_std=log_std, value_hidden=(8,)).eval()
        results = evaluate(
            ac,
            args.env,
            args.episodes,
            executor_kwargs={"n_exec": 8},
            deterministic=False,
            envs_per_task=4,
            progress=False,
        )
        m = summarize_results(results)["mean"]
        row = {
            "checkpoint": str(args.checkpoint),
            "tokens": policy.config.to_dict().get("token_slices"),
            "env": args.env,
            "log_std": log_std,
            "episodes": args.episodes,
            "success": m["success"],
            "max_stage": m.get("max_stage", 0.0),
            "date": str(date.today()),
            "machine": platform.node(),
        }
        print(json.dumps(row), flush=True)
        data["runs"].append(row)
    RESULTS.write_text(json.dumps(data, indent=1))


if __name__ == "__main__":
    main()
