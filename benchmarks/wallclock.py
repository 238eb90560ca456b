"""Where a whole `chunkrl finetune` run's wall-clock goes, its env steps/s against the raw
simulator on the same envs, and Stable-Baselines3's PPO on the same task, in one script.

    .venv/bin/python benchmarks/wallclock.py --tasks reach-v3 --envs-per-task 16 \
        --steps 200000 --sb3-steps 50000 --out benchmarks/results/wallclock_reach.json
    .venv/bin/python benchmarks/wallclock.py --tasks all --steps 500000 --sb3-steps 0 \
        --out benchmarks/results/wallclock_mt10.json
    .venv/bin/python benchmarks/wallclock.py --preset aloha-residual --env aloha/insertion \
        --init runs/bench/aloha/act_insertion_seed0/policy.safetensors --steps 300000 \
        --sb3-steps 0 --out benchmarks/results/wallclock_aloha.json

chunkrl runs the `mt10-500k` preset (its evaluation schedule included) from the SFT10
checkpoint on the given tasks, or `--preset` on the suite `--env` names (its own envs and
tasks) from `--init`. Two raw-simulator baselines, both from the same run:
  probe    : the start-of-run probe, the run's envs replaying chunks the policy sent, from
             fresh goals (no resets inside it)
  sim-time : the workers' own simulator time over every training rollout (steps and
             auto-resets), i.e. the same trajectories with nothing but the simulator running;
             also in CPU time (`sim-cpu`: without the time a worker waited for a core), the
             stricter of the two on a machine whose hypervisor steals time (its share over
             the run is recorded from /proc/stat)
SB3 2.9.2 PPO: `MlpPolicy`, its default hyper-parameters, `--sb3-envs` envs in one process
(DummyVecEnv, as `make_vec_env` gives), one torch thread; env steps/s over `learn`.
Run it with nothing else on the machine.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from dataclasses import replace
from pathlib import Path

import torch
from bench_setup import steal_share, steal_ticks, write_record

from chunkrl.algos import PPO_PRESETS, finetune
from chunkrl.envs import get_suite, make_env, metaworld


def eval_env_steps(run_dir: Path, max_steps: int, episodes_per_eval: int) -> int:
    """Env steps the run's evaluations simulated, from its own records: the final one's
    per-episode lengths, and for each periodic one its success s and mean length over
    successes L (an evaluation episode ends at its first success or at `max_steps`):
    episodes x (s L + (1 - s) max_steps)."""
    final = json.loads((run_dir / "eval" / "results.json").read_text())["episodes"]
    curve = json.loads((run_dir / "learning_curve.json").read_text())["eval"][:-1]
    periodic = sum(
        episodes_per_eval
        * (p["success"] * (p["length_success"] or 0) + (1 - p["success"]) * max_steps)
        for p in curve
    )
    return int(round(sum(e["length"] for e in final) + periodic))


def chunkrl_run(args) -> dict:
    cfg = copy.deepcopy(PPO_PRESETS[args.preset])
    cfg = replace(cfg, init=Path(args.init))
    if args.env:
        cfg.env = replace(cfg.env, name=args.env)
    cfg.run = replace(
        cfg.run,
        run_dir=args.run_dir,
        seed=0,
        overwrite=True,
        progress=False,
        backend=args.backend,
        num_threads=args.num_threads,
    )
    if not args.env and args.tasks != ["all"]:
        cfg.env = replace(
            cfg.env,
            tasks=tuple(args.tasks),
            envs_per_task=args.envs_per_task,
            max_envs_per_task=args.envs_per_task,
            task_sampling="uniform",
        )
    cfg.ppo = replace(cfg.ppo, steps=args.steps)
    before, t0 = steal_ticks(), time.perf_counter()
    r = finetune(cfg)
    wall, after = time.perf_counter() - t0, steal_ticks()
    steal = steal_share(before, after)
    sps = r["env_steps"] / wall
    sim_sps = r["env_steps"] / r["rollout_sim_seconds"]
    sim_cpu_sps = r["env_steps"] / r["rollout_sim_cpu_seconds"]
    split = r["timing"]
    episodes = cfg.eval.episodes * len(r["report"]["summary"]["tasks"])
    # the evaluation limit: the suite's own unless set (the MetaWorld policies this script runs)
    limit = (
        cfg.eval.max_episode_steps or get_suite(cfg.env.name or "metaworld/mt10").max_episode_steps
    )
    evals = eval_env_steps(args.run_dir, limit, episodes)
    return {
        "eval_env_steps": evals,
        # training and evaluation steps over the wall-clock: the run's simulator work rate
        "all_steps_over_sim_time": (r["env_steps"] + evals) / wall / sim_sps,
        "env_steps": r["env_steps"],
        "wall_s": wall,
        "env_steps_per_s": sps,
        "raw_probe_steps_per_s": r["raw_sps"],
        "raw_sim_time_steps_per_s": sim_sps,
        "whole_over_probe": sps / r["raw_sps"],
        "whole_over_sim_time": sps / sim_sps,
        "raw_sim_cpu_steps_per_s": sim_cpu_sps,
        "whole_over_sim_cpu_time": sps / sim_cpu_sps,
        "steal_share": steal,
        "rollout_over_sim_time_median": r["rollout_over_sim_time"],
        "iterations": r["iterations"],
        "update_s_per_iteration": split["update"] / max(r["iterations"], 1),
        "split_s": split,
        "split_share": {k: v / split["total"] for k, v in split.items() if k != "total"},
        "final_success": r["report"]["summary"]["mean"]["success"] if r["report"] else None,
    }


def sb3_run(task: str, steps: int, n_envs: int) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env(lambda: make_env("metaworld/mt10", task=task), n_envs=n_envs, seed=0)
    model = PPO("MlpPolicy", venv, seed=0, verbose=0, device="cpu")
    before, t0 = steal_ticks(), time.perf_counter()
    model.learn(total_timesteps=steps)
    wall, after = time.perf_counter() - t0, steal_ticks()
    steal = steal_share(before, after)
    return {
        "env_steps": steps,
        "wall_s": wall,
        "env_steps_per_s": steps / wall,
        "n_envs": n_envs,
        "steal_share": steal,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--init", default="runs/bench/sft_mt10_seed0/policy.safetensors")
    ap.add_argument("--preset", default="mt10-500k", choices=sorted(PPO_PRESETS))
    ap.add_argument("--env", help="a suite for --preset (its own envs); --tasks: MetaWorld only")
    ap.add_argument("--tasks", nargs="+", default=["reach-v3"], help="MT10 tasks, or all")
    ap.add_argument("--envs-per-task", type=int, default=16)
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--backend", default="process", choices=["process", "ray"])
    ap.add_argument("--num-threads", type=int, default=0, help="run.num_threads (0: every core)")
    ap.add_argument("--sb3-steps", type=int, default=50_000, help="0: no SB3 run")
    ap.add_argument("--sb3-envs", type=int, default=4)
    ap.add_argument("--run-dir", type=Path, default=Path("runs/bench/wallclock"))
    ap.add_argument(
        "--metaworld-as-shipped",
        action="store_true",
        help="MetaWorld's own step code, without chunkrl's fast paths (the same bits, slower)",
    )
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    if args.sb3_steps and args.env:
        ap.error("--sb3-steps: SB3 runs on MetaWorld tasks only (give --sb3-steps 0 with --env)")
    if args.metaworld_as_shipped:  # before the env workers fork: they inherit it
        metaworld.speed_up = lambda env: False
    torch.set_num_threads(1)
    record = {"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}}
    record["chunkrl"] = chunkrl_run(args)
    print(json.dumps(record["chunkrl"], indent=2), flush=True)
    if args.sb3_steps:
        task = args.tasks[0] if args.tasks != ["all"] else get_suite("metaworld/mt10").tasks[0]
        record["sb3"] = sb3_run(task, args.sb3_steps, args.sb3_envs)
        record["chunkrl_over_sb3"] = (
            record["chunkrl"]["env_steps_per_s"] / record["sb3"]["env_steps_per_s"]
        )
        print(json.dumps(record["sb3"], indent=2), f"ratio {record['chunkrl_over_sb3']:.2f}")
    write_record(record, args.out)


if __name__ == "__main__":
    main()
