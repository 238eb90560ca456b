"""Cross-task ACT-RL with a reach-shaped reward: does a distance term get the Transfer Cube
ACT off stage 0 on Insertion, where the staged reward pays PPO nothing?

    .venv/bin/python benchmarks/aloha_cross_shaping.py --weight 1 --seeds 0 1
    .venv/bin/python benchmarks/aloha_cross_shaping.py --weight 1 --ppo '{"init_log_std": -2}' --seeds 0 1
    .venv/bin/python benchmarks/aloha_cross_shaping.py --weight 1 --touch --ppo '{"init_log_std": -2}' --seeds 0 1
    .venv/bin/python benchmarks/aloha_cross_shaping.py --closest --seeds 0 1

Each run is `chunkrl finetune --preset aloha-residual --env.name aloha/insertion --ppo.steps
<steps>` from benchmarks/aloha_act_rl.py's Transfer Cube ACT of the seed, with every training
step paying `weight x reach` on top of the staged reward (then the preset's scaling):
`reach` is the mean over the two arms of `1 - tanh(5 d)`, d the distance from the centre of an
arm's two finger geoms to the centre of the object it must hold (right: peg, left: socket), plus,
from stage 2 (both objects held and lifted) on, `1 - tanh(5 d)` of the peg-socket distance;
`--touch` adds 0.5 (times the weight) for each arm whose fingers touch its object (gym-aloha's
stage 1 needs both).
The shaping lives in this script (patched onto the ALOHA env before the worker processes
fork), not in the library: it did not help (BENCHMARKS.md). Evaluation: the ACT-RL table's 50
held-out Insertion episodes, strict success and the histogram of each episode's highest
stage. Rows: benchmarks/results/aloha_cross_shaping.json. `--closest`: for the Transfer Cube
ACT and every stored run of the seeds, how near each arm's fingers come to its object, and the
highest stage, in the first CLOSEST_EPISODES held-out Insertion episodes (whole chunks, the
policy's mean), and for reference the ACT's right fingers to the cube it grasps on Transfer
Cube; into the same file's `closest` rows.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import replace
from datetime import date
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import aloha_act_rl as act_rl  # noqa: E402
from aloha_lever_screen import lever_config  # noqa: E402
from rows_file import upsert_row  # noqa: E402

from chunkrl.algos import finetune  # noqa: E402
from chunkrl.core.seeding import EVAL_SEED_BASE  # noqa: E402
from chunkrl.envs import aloha  # noqa: E402
from chunkrl.eval import evaluate  # noqa: E402
from chunkrl.policies import load_policy  # noqa: E402

RESULTS = Path("benchmarks/results/aloha_cross_shaping.json")
RUNS = act_rl.ROOT / "cross_shaping"
CLOSEST_EPISODES = 10
REACH = {"transfer_cube": (("right", "box"),), "insertion": (("right", "peg"), ("left", "socket"))}


def finger_centre(sim, arm: str) -> np.ndarray:
    """The midpoint of an arm's two finger geoms' centres (world frame; a held cube's centre
    sits about 5.6 cm from it, the `--closest` reference row)."""
    d, m = sim.physics.data, sim.physics.model
    ids = [
        m.name2id(f"vx300s_{arm}/10_{side}_gripper_finger", "geom") for side in ("left", "right")
    ]
    return 0.5 * (d.geom_xpos[ids[0]] + d.geom_xpos[ids[1]])


def body_pos(sim, body: str) -> np.ndarray:
    return sim.physics.data.xpos[sim.physics.model.name2id(body, "body")]


def touching(env) -> float:
    """0.5 for each arm whose fingers touch the object it must hold (Insertion)."""
    pairs = env.sim.contacts()
    right = ("red_peg", aloha._RIGHT_FINGER) in pairs
    left = any((s, aloha._LEFT_FINGER) in pairs for s in aloha._SOCKET)
    return 0.5 * (right + left)


def reach_reward(env, stage: int, touch: bool = False) -> float:
    """In [0, 2] (3 with `touch`): the module docstring's reach term for the env's state."""
    near = [
        1.0 - np.tanh(5.0 * np.linalg.norm(finger_centre(env.sim, arm) - body_pos(env.sim, body)))
        for arm, body in REACH[env.task]
    ]
    reward = float(np.mean(near))
    if env.task == "insertion" and stage >= 2:
        gap = np.linalg.norm(body_pos(env.sim, "peg") - body_pos(env.sim, "socket"))
        reward += 1.0 - float(np.tanh(5.0 * gap))
    return reward + (touching(env) if touch else 0.0)


def patch_reach_shaping(weight: float, touch: bool = False) -> None:
    """Every AlohaEnv of this process, and of the worker processes forked after this, pays
    `weight x reach_reward` more a step (the class is patched; a step whose physics diverged
    pays 0 as before)."""
    step = aloha.AlohaEnv.step

    def shaped_step(self, action):
        obs, reward, terminated, truncated, info = step(self, action)
        if not info.get("physics_error", False):
            reward += weight * reach_reward(self, info["stage"], touch)
        return obs, reward, terminated, truncated, info

    aloha.AlohaEnv.step = shaped_step


def run_seed(seed: int, weight: float, steps: int, ppo: dict, name: str) -> dict:
    init = act_rl.act("transfer_cube", seed)
    cfg = lever_config(init, seed, steps, name, {"ppo": ppo})  # aloha-residual on insertion
    run_dir = RUNS / f"{name}_seed{seed}"
    cfg.run = replace(cfg.run, run_dir=run_dir)
    t0 = time.time()
    r = finetune(cfg)
    seconds = time.time() - t0
    results = evaluate(
        load_policy(run_dir / "policy.safetensors"),
        "aloha/insertion",
        act_rl.EPISODES,
        executor_kwargs={"n_exec": cfg.ppo.chunk},
        progress=False,
    )
    return {
        "name": name,
        "seed": seed,
        "weight": weight,
        "ppo": ppo,
        "env_steps": r["env_steps"],
        "seconds": round(seconds, 1),
        "strict_success": float(np.mean([x.success for x in results])),
        "max_stage_histogram": np.bincount([x.max_stage for x in results], minlength=5).tolist(),
        "curve": r["history"],
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "date": date.today().isoformat(),
    }


def closest_approach(policy_path: Path, task: str = "insertion") -> dict:
    """Per arm, the mean over the first CLOSEST_EPISODES held-out episodes of `task` of the
    nearest its fingers came to its object (m), and the highest stage of each episode;
    whole chunks of the policy's mean."""
    policy = load_policy(policy_path)
    k = policy.config.chunk_size
    env = aloha.AlohaEnv(task)
    nearest = {arm: [] for arm, _ in REACH[task]}
    stages = []
    for j in range(CLOSEST_EPISODES):
        obs, _ = env.reset(seed=EVAL_SEED_BASE + j)
        best, stage, done = {arm: np.inf for arm in nearest}, 0, False
        while not done:
            for action in policy.predict(obs)[0][:k]:
                obs, _, terminated, truncated, info = env.step(action)
                stage = max(stage, info["stage"])
                for arm, body in REACH[task]:
                    d = np.linalg.norm(finger_centre(env.sim, arm) - body_pos(env.sim, body))
                    best[arm] = min(best[arm], float(d))
                done = terminated or truncated
                if done:
                    break
        for arm in nearest:
            nearest[arm].append(best[arm])
        stages.append(stage)
    out = {f"{arm}_m": round(float(np.mean(v)), 4) for arm, v in nearest.items()}
    return {**out, "max_stages": stages}


def closest_rows(seeds: list[int]) -> None:
    runs = sorted(RUNS.glob("*_seed*")) if RUNS.exists() else []
    for seed in seeds:
        act = act_rl.act("transfer_cube", seed)
        reference = {"closest": "ACT (cube) on transfer_cube", "seed": seed}
        upsert_row(
            RESULTS,
            {**reference, **closest_approach(act, "transfer_cube")},
            key=("closest", "seed"),
        )
        policies = {"ACT (cube)": act}
        for run in runs:
            if run.name.endswith(f"_seed{seed}") and (run / "policy.safetensors").exists():
                policies[run.name.removesuffix(f"_seed{seed}")] = run / "policy.safetensors"
        for name, path in policies.items():
            row = {"closest": name, "seed": seed, **closest_approach(path)}
            upsert_row(RESULTS, row, key=("closest", "seed"))
            print(json.dumps(row))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weight", type=float, help="the reach term's weight")
    ap.add_argument("--touch", action="store_true", help="pay each arm's touch (0.5 each)")
    ap.add_argument("--closest", action="store_true", help="the closest-approach rows")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--ppo", type=json.loads, default={}, help="JSON fields of the PPO group")
    args = ap.parse_args()
    if args.closest:
        return closest_rows(args.seeds)
    if args.weight is None:
        ap.error("--weight is required for a run")
    name = (
        f"reach{args.weight:g}"
        + ("_touch" if args.touch else "")
        + "".join(f"_{k}{v}" for k, v in sorted(args.ppo.items()))
    )
    patch_reach_shaping(args.weight, args.touch)
    for seed in args.seeds:
        row = run_seed(seed, args.weight, args.steps, args.ppo, name)
        row["touch"] = args.touch
        upsert_row(RESULTS, row, key=("name", "seed"))
        print(json.dumps({k: v for k, v in row.items() if k != "curve"}))


if __name__ == "__main__":
    main()
