"""chunkrl chunked PPO + self-BC vs Stable-Baselines3 PPO on one MetaWorld task, same env-step
budget, same machine, one script (issue 3).

    .venv/bin/python benchmarks/sb3_compare.py --init runs/bench/sft/sft10_seed0/policy.safetensors \
        --task reach-v3 --steps 100000

SB3 is used as users use it: MlpPolicy, default hyper-parameters, one env per step, MetaWorld's
dense reward, from scratch (SB3 has no chunked-BC start). chunkrl starts from the given BC
checkpoint. Both are evaluated deterministically on the same 50 held-out goals.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from chunkrl.algos import PPOConfig, finetune
from chunkrl.core import EVAL_SEED_BASE
from chunkrl.envs import make_env
from chunkrl.eval import evaluate
from chunkrl.policies import load_policy


def sb3_run(task: str, steps: int, episodes: int, seed: int) -> dict:
    from stable_baselines3 import PPO

    env = make_env("metaworld/mt10", task=task)
    model = PPO("MlpPolicy", env, seed=seed, verbose=0, device="cpu")
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    sps = steps / (time.perf_counter() - t0)
    succ = []
    for k in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED_BASE + k)
        done, success = False, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, term, trunc, info = env.step(action)
            success |= info["success"]
            done = term or trunc
        succ.append(success)
    return {"success": float(np.mean(succ)), "env_steps_per_s": sps}


def chunkrl_run(init: str, task: str, steps: int, episodes: int, seed: int, run_dir: Path) -> dict:
    before = evaluate(load_policy(init), "metaworld/mt10", episodes, tasks=[task], progress=False)
    t0 = time.perf_counter()
    r = finetune(
        PPOConfig(
            init=Path(init),
            tasks=(task,),
            run_dir=run_dir,
            overwrite=True,
            steps=steps,
            envs_per_task=8,
            rollout_chunks=32,
            minibatch_size=64,
            actor_lr=3e-4,
            bc_coef=0.1,
            # the settings the stored result was measured with (PPOConfig's defaults then)
            bc_extra_steps=0,
            buffer_windows="chunks",
            buffer_capacity=200_000,
            eval_every=0,
            final_eval_episodes=0,
            seed=seed,
            progress=False,
        )
    )
    wall = time.perf_counter() - t0
    after = evaluate(
        load_policy(r["policy"]), "metaworld/mt10", episodes, tasks=[task], progress=False
    )
    return {
        "success_start": float(np.mean([x.success for x in before])),
        "success": float(np.mean([x.success for x in after])),
        "env_steps_per_s": r["env_steps"] / wall,
        "raw_sim_steps_per_s": r["raw_sps"],
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--init", required=True)
    ap.add_argument("--task", default="reach-v3")
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    out = {
        "chunkrl": chunkrl_run(
            args.init,
            args.task,
            args.steps,
            args.episodes,
            args.seed,
            Path("runs/bench/sb3_compare/chunkrl"),
        ),
        "sb3": sb3_run(args.task, args.steps, args.episodes, args.seed),
    }
    print(json.dumps({"args": vars(args), **out}, indent=2))


if __name__ == "__main__":
    main()
