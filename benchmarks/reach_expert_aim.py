"""Where do the reach experts park the TCP? MetaWorld's reach script as shipped vs chunkrl's
corrected one (experts/metaworld.py), run past success on the benchmark goals.

    .venv/bin/python benchmarks/reach_expert_aim.py [--episodes 50] [--steps 150]

Per variant: success, mean step of the first success, and the TCP's distance from the goal at
the end (mean, max); reach success is a TCP within 5 cm of the goal.
"""

from __future__ import annotations

import argparse

import numpy as np

from chunkrl.core.seeding import EVAL_SEED_BASE
from chunkrl.envs import make_env
from chunkrl.experts import make_expert


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--steps", type=int, default=150)
    args = ap.parse_args()
    env = make_env(
        "metaworld/mt10", task="reach-v3", terminate_on_success=False, max_episode_steps=args.steps
    )
    inner = env.unwrapped._env
    for fixes in (False, True):
        expert = make_expert("metaworld/mt10", "reach-v3", fixes=fixes)
        first, parked = [], []
        for k in range(args.episodes):
            obs, _ = env.reset(seed=EVAL_SEED_BASE + k)
            hit = None
            for t in range(args.steps):
                obs, _, _, _, info = env.step(expert.act(obs))
                if info["success"] and hit is None:
                    hit = t + 1
            first.append(hit)
            parked.append(float(np.linalg.norm(inner.tcp_center - inner._target_pos)))
        hits = [h for h in first if h is not None]
        print(
            f"{'corrected' if fixes else 'as shipped'}: success {len(hits) / len(first):.2f}, "
            f"first success at {np.mean(hits):.1f} steps, TCP parked {np.mean(parked) * 100:.1f} cm "
            f"from the goal (max {np.max(parked) * 100:.1f} cm)"
        )
    env.close()


if __name__ == "__main__":
    main()
