"""How many of a policy's strict ALOHA successes also hold with both fingers of each gripper.

    .venv/bin/python benchmarks/aloha_finger_check.py --task insertion \
        --policies runs/bench/aloha/<run>_seed0/policy.safetensors ...

Strict success (envs/aloha.py) looks at one finger per gripper, as gym-aloha's reward does:
`10_left_gripper_finger` of the left arm and `10_right_gripper_finger` of the right arm. This
script runs each policy on the evaluation's goal seeds (`EVAL_SEED_BASE + k`, k executed
actions a chunk, one env: the batch differs from the evaluation's, so the episodes differ in
their last bits and can end otherwise) and, at each episode's strict-success step, reads the
contacts of all four fingers:
  insertion:     both right fingers on the peg and both left fingers on the socket
  transfer_cube: both left fingers on the cube, and neither right finger on it
and, on insertion, as a check on contacts that flicker, whether each finger touched its object
in at least one of the `--window` steps before. An RL policy can learn to satisfy the one-finger check
without a two-finger grasp; this counts how often a policy does. Prints and writes one JSON
record per policy.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import deque
from pathlib import Path

from bench_setup import write_record

from chunkrl.core.seeding import EVAL_SEED_BASE
from chunkrl.envs import make_env
from chunkrl.policies import load_policy

FINGERS = {
    arm: (f"vx300s_{arm}/10_left_gripper_finger", f"vx300s_{arm}/10_right_gripper_finger")
    for arm in ("left", "right")
}
SOCKET = ("socket-1", "socket-2", "socket-3", "socket-4")


def touching(pairs: set, objects: tuple[str, ...], finger: str) -> bool:
    return any((o, finger) in pairs or (finger, o) in pairs for o in objects)


def finger_contacts(task: str, pairs: set) -> dict[str, bool]:
    """Which of the four fingers touch the object of their arm's part of the task."""
    if task == "insertion":
        objects = {"left": SOCKET, "right": ("red_peg",)}
    else:
        objects = {"left": ("red_box",), "right": ("red_box",)}
    return {f: touching(pairs, objects[arm], f) for arm in FINGERS for f in FINGERS[arm]}


def both_fingers(task: str, contacts: dict[str, bool]) -> bool:
    """The stricter reading of a strict success (module docstring)."""
    left = all(contacts[f] for f in FINGERS["left"])
    right = [contacts[f] for f in FINGERS["right"]]
    return left and (all(right) if task == "insertion" else not any(right))


def check(policy_path: Path, task: str, episodes: int, k: int, window: int) -> dict:
    policy = load_policy(policy_path)
    env = make_env(f"aloha/{task}", obs_frames=policy.config.obs_frames)
    success = strict_both = recent_both = 0
    missing: dict[str, int] = {}
    for e in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED_BASE + e)
        recent: deque = deque(maxlen=window)  # each step's finger contacts
        done = False
        while not done:
            for action in policy.predict(obs[None])[0][:k]:
                obs, _, term, trunc, info = env.step(action)
                recent.append(finger_contacts(task, env.unwrapped.sim.contacts()))
                done = term or trunc
                if info["success"]:
                    success += 1
                    strict_both += both_fingers(task, recent[-1])
                    recent_both += all(any(step[f] for step in recent) for f in recent[-1])
                    for finger, on in recent[-1].items():
                        missing[finger] = missing.get(finger, 0) + (not on)
                if done:
                    break
    env.close()
    return {
        "policy": str(policy_path),
        "task": task,
        "episodes": episodes,
        "k": k,
        "strict_success": success / episodes,
        "both_fingers_success": strict_both / episodes,
        "strict_successes_with_both_fingers": strict_both / success if success else None,
        # insertion only: on Transfer Cube the right fingers must be off the cube
        f"strict_successes_with_each_finger_on_within_{window}_steps": (
            recent_both / success if success and task == "insertion" else None
        ),
        "successes_without_each_finger_on_its_object": missing,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policies", type=Path, nargs="+", required=True)
    ap.add_argument("--task", choices=("insertion", "transfer_cube"), default="insertion")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--k", type=int, default=20, help="actions executed a chunk")
    ap.add_argument("--window", type=int, default=10, help="steps before a success looked at")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/aloha_finger_check.json"))
    args = ap.parse_args()
    rows = []
    for path in args.policies:
        row = check(path, args.task, args.episodes, args.k, args.window)
        print(json.dumps(row), flush=True)
        rows.append(row)
    write_record({"rows": rows, "command": " ".join(sys.argv)}, args.out)


if __name__ == "__main__":
    main()
