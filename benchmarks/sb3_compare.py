"""chunkrl chunked PPO + self-BC vs Stable-Baselines3 PPO on one MetaWorld task, same env-step
budget, same machine, one script.

    .venv/bin/python benchmarks/sb3_compare.py --init runs/bench/sft_mt10_seed0/policy.safetensors \
        --task reach-v3 --steps 100000 --seeds 0 1 --out benchmarks/results/sb3_compare_mt10-500k.json

SB3 is used as users use it: MlpPolicy, default hyper-parameters, one env, MetaWorld's dense
reward, from scratch (SB3 has no chunked-BC start). chunkrl runs `chunkrl finetune --preset
mt10-500k` on the one task (8 envs) from the given BC checkpoint. Both are evaluated
deterministically on the same held-out goals.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from dataclasses import replace
from datetime import date
from importlib.metadata import version
from pathlib import Path

import numpy as np
from bench_setup import machine

from chunkrl.algos import PPO_PRESETS, finetune
from chunkrl.core import EVAL_SEED_BASE
from chunkrl.envs import make_env
from chunkrl.eval import evaluate
from chunkrl.policies import load_policy

PRESET = "mt10-500k"
CHUNKRL_ENVS = 8  # envs of the one task, as many as the preset gives each MT10 task at most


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
    cfg = copy.deepcopy(PPO_PRESETS[PRESET])
    cfg = replace(cfg, init=Path(init))
    cfg.run = replace(cfg.run, run_dir=run_dir, seed=seed, overwrite=True, progress=False)
    cfg.env = replace(
        cfg.env, tasks=(task,), envs_per_task=CHUNKRL_ENVS, max_envs_per_task=CHUNKRL_ENVS
    )
    cfg.ppo = replace(cfg.ppo, steps=steps)
    cfg.eval = replace(cfg.eval, every=0, final_episodes=0)  # evaluated below, like SB3
    t0 = time.perf_counter()
    r = finetune(cfg)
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
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--run-dir", type=Path, default=Path("runs/bench/sb3_compare/chunkrl"))
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args()
    runs = []
    for seed in args.seeds:  # one after the other: the throughputs are measured alone
        run_dir = args.run_dir.with_name(f"{args.run_dir.name}_seed{seed}")
        chunkrl = chunkrl_run(args.init, args.task, args.steps, args.episodes, seed, run_dir)
        sb3 = sb3_run(args.task, args.steps, args.episodes, seed)
        runs.append({"seed": seed, "chunkrl": chunkrl, "sb3": sb3})
        print(f"seed {seed}: chunkrl {chunkrl}\n        SB3 {sb3}", flush=True)
    record = {
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "chunkrl_preset": PRESET,
        "runs": runs,
        "date": str(date.today()),
        "machine": machine(),
        "versions": {
            "stable_baselines3": version("stable_baselines3"),
            "chunkrl": version("chunkrl"),
        },
        "chunkrl_envs": CHUNKRL_ENVS,
        "chunkrl_workers": PPO_PRESETS[PRESET].run.num_workers,
    }
    text = json.dumps(record, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
