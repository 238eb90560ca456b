"""Where does a policy fail? Roll it out on one MetaWorld task and print, for every failed
episode, where the hand, the object and the goal ended up (MT10/MT50 one-hot observations).

    .venv/bin/python benchmarks/failure_modes.py --checkpoint runs/bench/mt10-500k_seed0/policy.safetensors \
        --task peg-insert-side-v3 [--episodes 50]

Same goals as the benchmark tables (seeds 1 000 000 + k), deterministic chunk mean, open loop.
"object lift" is the object's highest rise above its start; "closest TCP→goal" is the nearest
the tool centre point (between the finger pads, 4.5 cm below the reported hand position; reach
success is judged on it, within 5 cm) came to the goal; "gripper" is the finger opening at the
end (1 open, about 0.3 closed on nothing); "last action" is the first action of the policy's
last chunk beside the scripted expert's action in the same state. A failed episode that ran to the 500-step limit with
the hand parked near something is a stall.
"""

from __future__ import annotations

import argparse

import numpy as np

from chunkrl.core.seeding import EVAL_SEED_BASE
from chunkrl.envs import get_suite, make_env
from chunkrl.experts import make_expert
from chunkrl.policies import load_policy


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--episodes", type=int, default=50)
    args = ap.parse_args()
    policy = load_policy(args.checkpoint).eval()
    env_name = policy.config.env or "metaworld/mt10"
    env = make_env(env_name, task=args.task, reward_mode="sparse")
    expert = make_expert("metaworld/mt10", args.task)
    slices = get_suite(env_name).obs_slices
    hand, obj, goal = (slice(*slices[n]) for n in ("hand", "object", "goal"))
    np.set_printoptions(precision=3, suppress=True)
    failures = 0
    for k in range(args.episodes):
        obs, _ = env.reset(seed=EVAL_SEED_BASE + k)
        start, lift, steps, done, info = obs.copy(), 0.0, 0, False, {}
        closest = np.inf
        while not done:
            chunk = policy.predict(obs[None])[0]
            last_obs = obs
            for action in chunk:
                obs, _, term, trunc, info = env.step(action)
                steps += 1
                lift = max(lift, float(obs[obj][2] - start[obj][2]))
                tcp = env.unwrapped._env.tcp_center
                closest = min(closest, float(np.linalg.norm(tcp - obs[goal])))
                if term or trunc:
                    done = True
                    break
        final = float(np.linalg.norm(env.unwrapped._env.tcp_center - obs[goal]))
        if not info.get("success"):
            failures += 1
            print(
                f"goal seed {EVAL_SEED_BASE + k}: failed after {steps} steps | hand {obs[hand]} "
                f"object {obs[obj]} (start {start[obj]}, lift {lift:.3f}) goal {obs[goal]} | "
                f"hand→goal {np.linalg.norm(obs[goal] - obs[hand]):.3f} "
                f"object→goal {np.linalg.norm(obs[goal] - obs[obj]):.3f} | closest TCP→goal "
                f"{closest:.3f} (at the end {final:.3f}) | gripper {obs[3]:.2f} | last action "
                f"{chunk[0]} (expert {expert.act(last_obs)})"
            )
    print(f"{args.task}: {failures} of {args.episodes} episodes failed")


if __name__ == "__main__":
    main()
