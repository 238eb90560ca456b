"""Rollout throughput against the raw simulator, measured in one run.

    .venv/bin/python benchmarks/throughput.py --checkpoint runs/bench/sft_mt10_seed0/policy.safetensors \
        --steps 20000 --repeats 5 --chunk 4 --out benchmarks/results/throughput.json

Three loops over the same 10 MT10 envs (one per task), interleaved and repeated:
  raw-loop : one process, `env.step` with random actions (what the simulator alone gives)
  raw-vec  : chunkrl's ChunkVecEnv, 2 workers, random h-step chunks, no policy
  chunkrl  : ChunkVecEnv, 2 workers, the BC policy queried once per chunk for all envs
  raw-replay: ChunkVecEnv replaying exactly the chunks chunkrl sent (same goals, same physics:
             a policy that grasps objects makes contact-heavy, slower physics than random
             flailing, so this is the fair baseline for what the policy in the loop costs)
Prints env steps/s (median of repeats) and the ratios chunkrl / raw-*.
Episodes run to the 500-step limit in all three loops (no early termination on success), so
resets — a MetaWorld reset costs ~50 physics steps — are equally frequent and the ratio
measures only what chunkrl adds around the simulator.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch

from chunkrl.envs import ChunkVecEnv, get_suite, make_env, task_env_fns
from chunkrl.policies import MLPChunkPolicy, MLPPolicyConfig, load_policy


def raw_loop(envs, steps: int, rng) -> float:
    t0 = time.perf_counter()
    per_env = steps // len(envs)
    for env in envs:
        for _ in range(per_env):
            _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 4))
            if term or trunc:
                env.reset()
    return per_env * len(envs) / (time.perf_counter() - t0)


def vec_loop(venv, h: int, steps: int, rng, policy=None, replay=None):
    """Returns (env steps/s, the chunks sent). `replay` re-sends recorded chunks instead."""
    obs = venv.reset(list(range(venv.num_envs)))
    done_steps, sent = 0, []
    t0 = time.perf_counter()
    while done_steps < steps:
        if replay is not None:
            if len(sent) == len(replay):
                break
            chunks = replay[len(sent)]
        elif policy is None:
            chunks = rng.uniform(-1, 1, (venv.num_envs, h, 4)).astype(np.float32)
        else:
            chunks = policy.predict(obs)
        out = venv.step(chunks)
        sent.append(chunks)
        obs = out.obs
        done_steps += int(out.steps.sum())
    return done_steps / (time.perf_counter() - t0), sent


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--chunk", type=int, nargs="+", default=[4, 1])
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, help="also write the results JSON here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    tasks = list(get_suite("metaworld/mt10").tasks)
    rng = np.random.default_rng(0)
    envs = [make_env("metaworld/mt10", task=t, terminate_on_success=False) for t in tasks]
    for i, e in enumerate(envs):
        e.reset(seed=i)
    results = {}
    for h in args.chunk:
        if args.checkpoint:
            policy = load_policy(args.checkpoint)
            if policy.chunk_size != h:
                print(f"checkpoint has h={policy.chunk_size}; using a fresh h={h} MLP instead")
                policy = None
        else:
            policy = None
        if policy is None:  # same architecture as the default BC policy; cost is what matters
            policy = MLPChunkPolicy(MLPPolicyConfig(obs_dim=49, action_dim=4, chunk_size=h))
        policy.eval()
        venv = ChunkVecEnv(
            task_env_fns("metaworld/mt10", tasks, terminate_on_success=False),
            num_workers=args.workers,
        )
        rows = {"raw-loop": [], "raw-vec": [], "raw-replay": [], "chunkrl": []}
        for _ in range(args.repeats):
            rows["raw-loop"].append(raw_loop(envs, args.steps, rng))
            rows["raw-vec"].append(vec_loop(venv, h, args.steps, rng)[0])
            sps, sent = vec_loop(venv, h, args.steps, rng, policy)
            rows["chunkrl"].append(sps)
            rows["raw-replay"].append(vec_loop(venv, h, args.steps, rng, replay=sent)[0])
        venv.close()
        med = {k: float(np.median(v)) for k, v in rows.items()}
        r = {**med, **{f"chunkrl/{k}": med["chunkrl"] / med[k] for k in rows if k != "chunkrl"}}
        results[f"h={h}"] = r
        print(
            f"h={h}: "
            + " | ".join(f"{k} {v:.0f}" for k, v in med.items())
            + " env steps/s -> "
            + ", ".join(f"{k} {v:.2f}" for k, v in r.items() if "/" in k),
            flush=True,
        )
    print(json.dumps(results, indent=2))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        record = {
            "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
            "results": results,
            "date": str(date.today()),
            "machine": f"{platform.node()} {platform.processor()}, 2 cores",
        }
        args.out.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
