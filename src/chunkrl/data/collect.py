"""Collect scripted-expert demonstrations into an HDF5 dataset."""

from __future__ import annotations

import logging
import multiprocessing as mp
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from chunkrl.core.errors import ConfigError, DatasetError
from chunkrl.core.seeding import EVAL_SEED_BASE
from chunkrl.core.validation import check_output_file, require_at_least
from chunkrl.data.episodes import Episode
from chunkrl.data.hdf5 import write_episodes
from chunkrl.envs import get_suite, make_env
from chunkrl.experts import make_expert

log = logging.getLogger(__name__)


@dataclass
class CollectConfig:
    """`chunkrl collect`: scripted demos, successful episodes only."""

    env: str = "metaworld/mt10"
    """Env name (`chunkrl envs` lists them)."""
    out: Path = Path("runs/demos/mt10_10.h5")
    """HDF5 file to write (robomimic layout)."""
    episodes_per_task: int = 10
    """Successful episodes to keep per task."""
    max_steps: int = 0
    """An attempt that has not succeeded within this many steps is discarded (0: the
    suite's `demo_max_steps`: 200 for MetaWorld, the 400-step episode for ALOHA)."""
    seed: int = 0
    """First goal seed; attempt j of a task uses goal seed `seed + j`."""
    max_attempts_factor: int = 4
    """Give up on a task after `factor * episodes_per_task` attempts."""
    num_workers: int = 2
    """Processes collecting tasks in parallel (0 = in-process)."""
    expert_fixes: bool = True
    """Correct known flaws of the shipped scripts (MetaWorld reach: aim the TCP, not the
    hand, at the goal; experts/metaworld.py). --no-expert-fixes: the scripts as shipped."""
    action_noise: float = 0.0
    """Std of Gaussian noise added to the action the env executes (then clipped to [-1, 1]);
    the stored label stays the expert's clean action (DART, Laskey et al. 2017): the demos
    then show how to recover from small deviations, which a policy trained on noise-free
    demos never sees. 0: noise-free. The executed actions are stored as `executed_actions`."""
    overwrite: bool = False
    """Replace `out` if it exists."""

    def validate(self) -> None:
        if self.episodes_per_task < 1:
            raise ConfigError(f"episodes_per_task must be >= 1, got {self.episodes_per_task}")
        if self.max_steps < 0:
            raise ConfigError(
                f"max_steps must be >= 0 (0: the suite's limit), got {self.max_steps}"
            )
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        require_at_least(self, ("max_attempts_factor",))
        require_at_least(self, ("num_workers",), minimum=0)
        if not 0.0 <= self.action_noise <= 1.0:
            raise ConfigError(f"action_noise must be in [0, 1], got {self.action_noise}")
        last = self.seed + self.max_attempts_factor * self.episodes_per_task
        if last >= EVAL_SEED_BASE:
            raise ConfigError(
                f"seed range up to {last} overlaps evaluation seeds (>= {EVAL_SEED_BASE})"
            )
        check_output_file(self.out, self.overwrite)


def _collect_task(args) -> tuple[list[Episode], int]:
    env_name, task, n, max_steps, seed, max_attempts, fixes, noise, shard, shards = args
    env = make_env(env_name, task=task, max_episode_steps=max_steps)
    expert = make_expert(env_name, task, fixes)
    # one noise stream per (seed, task), independent of worker scheduling
    rng = np.random.default_rng([seed, env.task_index])
    kept, attempts = [], 0
    while len(kept) < n and attempts < max_attempts:
        goal_seed = seed + shard + shards * attempts  # shards interleave one task's seeds
        attempts += 1
        obs, _ = env.reset(seed=goal_seed)
        if hasattr(expert, "reset"):  # experts that plan per episode (ALOHA, Push-T)
            expert.reset(goal_seed)
        obs_l, act_l, exe_l, rew_l, done_l = [], [], [], [], []
        success = False
        for _ in range(max_steps):
            action = expert.act(obs)
            executed = action
            if noise > 0:
                executed = action + rng.normal(0.0, noise, action.shape).astype(np.float32)
                executed = np.clip(executed, env.action_space.low, env.action_space.high)
            obs_l.append(obs)
            act_l.append(action)
            exe_l.append(executed)
            obs, r, term, trunc, info = env.step(executed)
            rew_l.append(r)
            done_l.append(term)
            if info["success"]:
                success = True
            if term or trunc:
                break
        if success:
            kept.append(
                Episode(
                    obs=np.stack(obs_l),
                    actions=np.stack(act_l),
                    rewards=np.asarray(rew_l, np.float32),
                    dones=np.asarray(done_l),
                    task=task,
                    task_index=env.task_index,
                    seed=goal_seed,
                    success=True,
                    executed_actions=np.stack(exe_l) if noise > 0 else None,
                )
            )
    env.close()
    return kept, attempts


def _ignore_interrupts() -> None:
    """In a collecting worker: Ctrl-C is the parent's to handle (one line, not a traceback
    per worker)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def collect_demos(cfg: CollectConfig) -> dict:
    """Run the scripted expert on every task of `cfg.env`; write successes to `cfg.out`.

    Returns a summary with the expert's per-task success rate (successes / attempts).
    """
    cfg.validate()
    suite = get_suite(cfg.env)
    max_steps = cfg.max_steps or suite.demo_max_steps or suite.max_episode_steps
    # one job per task; a single-task suite splits its task into one shard per worker
    shards = max(1, cfg.num_workers) if len(suite.tasks) == 1 else 1
    n, f = cfg.episodes_per_task, cfg.max_attempts_factor
    quota = [n // shards + (w < n % shards) for w in range(shards)]
    jobs = [
        (cfg.env, t, q, max_steps, cfg.seed, f * q, cfg.expert_fixes, cfg.action_noise, w, shards)
        for t in suite.tasks
        for w, q in enumerate(quota)
        if q > 0
    ]
    t0 = time.perf_counter()
    results = []
    bar = tqdm(total=len(jobs), desc=f"collect {cfg.env}", unit="task")
    if cfg.num_workers > 0 and len(jobs) > 1:
        with mp.get_context("fork").Pool(
            min(cfg.num_workers, len(jobs)), initializer=_ignore_interrupts
        ) as pool:
            for r in pool.imap(_collect_task, jobs):
                results.append(r)
                bar.update()
    else:
        for job in jobs:
            results.append(_collect_task(job))
            bar.update()
    bar.close()
    seconds = time.perf_counter() - t0
    episodes, per_task = [], {}
    for task in suite.tasks:
        parts = [r for job, r in zip(jobs, results) if job[1] == task]
        kept = sorted((e for k, _ in parts for e in k), key=lambda e: e.seed)
        attempts = sum(a for _, a in parts)
        episodes.extend(kept)
        per_task[task] = {
            "kept": len(kept),
            "attempts": attempts,
            "expert_success": len(kept) / attempts,
            "mean_length": float(np.mean([e.length for e in kept])) if kept else None,
        }
        if len(kept) < cfg.episodes_per_task:
            log.warning("%s: only %d/%d successful demos", task, len(kept), cfg.episodes_per_task)
    empty = [t for t, v in per_task.items() if v["kept"] == 0]
    if empty:  # a dataset without a task would train a policy that never saw it
        raise DatasetError(
            f"the expert succeeded in none of its attempts on {', '.join(empty)} "
            f"(max_steps {max_steps}); nothing written to {cfg.out}"
        )
    env_args = {
        "env": cfg.env,
        "tasks": list(suite.tasks),
        "max_steps": max_steps,
        "seed": cfg.seed,
        "episodes_per_task": cfg.episodes_per_task,
        "expert_fixes": cfg.expert_fixes,
        "action_noise": cfg.action_noise,
        "expert": per_task,
        "collect_seconds": seconds,
    }
    write_episodes(cfg.out, episodes, env_args)
    total_kept = sum(v["kept"] for v in per_task.values())
    total_att = sum(v["attempts"] for v in per_task.values())
    return {
        "out": str(cfg.out),
        "episodes": len(episodes),
        "per_task": per_task,
        "expert_success": total_kept / max(total_att, 1),
        "seconds": seconds,
    }
