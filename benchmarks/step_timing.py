"""Where the time of a policy-in-the-loop chunk step goes (companion to throughput.py).

    .venv/bin/python benchmarks/step_timing.py --checkpoint runs/bench/sft_mt10_seed0/policy.safetensors

Times, per vector-env call (10 MT10 envs, 2 workers, h = 4): the policy call, the env step that
follows it, and the same env step when the recorded chunks are replayed without the policy.
"""

from __future__ import annotations

import argparse
import time

import torch

from chunkrl.envs import ChunkVecEnv, get_suite, task_env_fns
from chunkrl.policies import load_policy


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--calls", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    policy = load_policy(args.checkpoint)
    tasks = list(get_suite("metaworld/mt10").tasks)
    fns = task_env_fns("metaworld/mt10", tasks, terminate_on_success=False)
    with ChunkVecEnv(fns, num_workers=2) as venv:
        seeds = list(range(venv.num_envs))
        for _ in range(args.repeats):
            obs = venv.reset(seeds)
            t_policy = t_step = 0.0
            sent = []
            for _ in range(args.calls):
                t = time.perf_counter()
                chunks = policy.predict(obs)
                t_policy += time.perf_counter() - t
                t = time.perf_counter()
                obs = venv.step(chunks).obs
                t_step += time.perf_counter() - t
                sent.append(chunks)
            venv.reset(seeds)
            t = time.perf_counter()
            for chunks in sent:
                venv.step(chunks)
            t_replay = time.perf_counter() - t
            ms = 1000.0 / args.calls
            print(
                f"policy {t_policy * ms:.2f} ms/call | step after policy {t_step * ms:.2f} "
                f"ms/call | same step in replay {t_replay * ms:.2f} ms/call",
                flush=True,
            )


if __name__ == "__main__":
    main()
