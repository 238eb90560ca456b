"""ACT settings screen on ALOHA: BC from 50 demos, strict success over 50 held-out episodes.

    .venv/bin/python benchmarks/act_screen.py --task insertion --seeds 0 1 --patch 4

The tokens are the suite's `obs_groups` (ALOHA: joint positions, scene), as the preset has them. Each run is `chunkrl train --preset aloha-act` with those settings
changed; evaluation runs k = 20 (the whole chunk) and k = 8 open loop. Rows are appended to
benchmarks/results/act_screen.json.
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

from chunkrl.algos import BC_PRESETS, train_bc
from chunkrl.envs import get_suite
from chunkrl.eval import evaluate, summarize_results
from chunkrl.policies import load_policy

RESULTS = Path("benchmarks/results/act_screen.json")


def run(task: str, seed: int, patch: int, steps: int) -> dict:
    cfg = copy.deepcopy(BC_PRESETS["aloha-act"])
    groups = "-".join(get_suite(f"aloha/{task}").obs_groups)
    name = f"{task}_p{patch}_{groups}_{steps}_seed{seed}"
    cfg = replace(cfg, dataset=Path(f"runs/bench/aloha/demos_{task}_50.h5"))
    cfg.policy.act = replace(cfg.policy.act, action_patch=patch)
    cfg.optim = replace(cfg.optim, steps=steps)
    cfg.eval = replace(cfg.eval, episodes=0)
    cfg.run = replace(
        cfg.run, run_dir=Path(f"runs/screen/{name}"), seed=seed, overwrite=True, progress=False
    )
    t0 = time.time()
    out = train_bc(cfg)
    secs = time.time() - t0
    policy = load_policy(out["policy"])
    row = {"name": name, "task": task, "seed": seed, "patch": patch, "tokens": groups}
    row.update(steps=steps, train_seconds=secs)
    for k in (20, 8):
        res = evaluate(policy, f"aloha/{task}", 50, executor_kwargs={"n_exec": k}, progress=False)
        row[f"success_k{k}"] = summarize_results(res)["mean"]["success"]
    print(json.dumps(row), flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="insertion")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--patch", type=int, default=4)
    ap.add_argument("--steps", type=int, default=6000)
    args = ap.parse_args()
    for seed in args.seeds:
        row = run(args.task, seed, args.patch, args.steps)
        data = json.loads(RESULTS.read_text()) if RESULTS.exists() else {"runs": []}
        row.update(date=str(date.today()), machine=platform.node())
        data["runs"] = [r for r in data["runs"] if r["name"] != row["name"]] + [row]
        RESULTS.write_text(json.dumps(data, indent=1))


if __name__ == "__main__":
    main()
