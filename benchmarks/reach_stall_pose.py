"""Is the arm stuck where failed reach episodes end? Drive the hand to such a pose (far edge of
the workspace, low: where the failed reach episodes of MT10 fine-tunes end, BENCHMARKS.md) and
apply 10 steps of each unit action; print how far the hand moved.

    .venv/bin/python benchmarks/reach_stall_pose.py [--pose 0.15 0.9 0.107]
"""

from __future__ import annotations

import argparse

import numpy as np

from chunkrl.core.seeding import EVAL_SEED_BASE
from chunkrl.envs import make_env


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pose", type=float, nargs=3, default=[0.15, 0.9, 0.107])
    args = ap.parse_args()
    env = make_env(
        "metaworld/mt10", task="reach-v3", terminate_on_success=False, max_episode_steps=1000
    )
    np.set_printoptions(precision=3, suppress=True)
    obs, _ = env.reset(seed=EVAL_SEED_BASE)
    target = np.array(args.pose)
    for _ in range(150):  # proportional control of the reported hand position
        action = np.zeros(4, np.float32)
        action[:3] = np.clip(10 * (target - obs[:3]), -1, 1)
        obs, *_ = env.step(action)
    print(f"hand at {obs[:3]} (asked for {target})")
    for direction in ([0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1]):
        start = obs[:3].copy()
        for _ in range(10):
            action = np.zeros(4, np.float32)
            action[:3] = direction
            obs, *_ = env.step(action)
        moved = obs[:3] - start
        print(f"action {direction} x 10 steps: hand moved {moved} ({np.linalg.norm(moved):.3f} m)")
    env.close()


if __name__ == "__main__":
    main()
