"""Collect scripted-expert demonstrations into an HDF5 dataset."""

from __future__ import annotations

import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from chunkrl.core.errors import ConfigError, DatasetError
from chunkrl.core.io import LOCK, atomic_write_json, lock_folder, read_json
from chunkrl.core.jobs import run_jobs
from chunkrl.core.progress import ProgressBar
from chunkrl.core.seeding import EVAL_SEED_BASE
from chunkrl.core.validation import as_paths, check_output_file, require_at_least
from chunkrl.data.episodes import Episode
from chunkrl.data.hdf5 import read_episodes, write_episodes
from chunkrl.envs import get_suite, make_env
from chunkrl.envs.chunked import step_success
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
    """Give up on a task after `factor * episodes_per_task` attempts (a single-task suite's
    shards: each after `factor` times its own share, unused attempts not passed on)."""
    num_workers: int = 2
    """Processes collecting tasks in parallel (0 = in-process); the demos do not depend on it."""
    shards: int = 2
    """A single-task suite (Push-T, ALOHA, one MetaWorld task): its attempts are split into
    this many shards of goal seeds, each with its own noise stream, run in parallel on up to
    `num_workers` processes. The demos depend on it (recorded in the dataset), not on
    `num_workers`; set it to the cores of the biggest machine that will collect."""
    expert_fixes: bool = True
    """Correct known flaws of the shipped scripts (MetaWorld reach: aim the TCP, not the
    hand, at the goal; experts/metaworld.py). --no-expert-fixes: the scripts as shipped."""
    action_noise: float = 0.0
    """Std of Gaussian noise added to the action the env executes (then clipped to [-1, 1]);
    the stored label stays the expert's clean action (DART, Laskey et al. 2017): the demos
    then show how to recover from small deviations, which a policy trained on noise-free
    demos never sees. 0: noise-free. The executed actions are stored as `executed_actions`."""
    overwrite: bool = False
    """Replace `out` if it exists (and forget an interrupted collect into it)."""
    resume: bool = False
    """Continue an interrupted collect into `out` (the same flags; the demos it had are kept
    in `.<out name>.partial/` beside it)."""

    def _last_goal_seed(self) -> int:
        """The highest goal seed any attempt can draw: shard w of s (a single-task suite) tries
        seeds `seed + w + s j`, up to `factor * quota_w` of them; a task of a multi-task suite
        is one shard."""
        n, f = self.episodes_per_task, self.max_attempts_factor
        s = self.shards if len(get_suite(self.env).tasks) == 1 else 1
        quotas = [n // s + (w < n % s) for w in range(s)]
        return max(self.seed + w + s * (f * q - 1) for w, q in enumerate(quotas) if q)

    def validate(self) -> None:
        as_paths(self, ("out",))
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
        require_at_least(self, ("shards",))
        if not 0.0 <= self.action_noise <= 1.0:
            raise ConfigError(f"action_noise must be in [0, 1], got {self.action_noise}")
        if (last := self._last_goal_seed()) >= EVAL_SEED_BASE:
            raise ConfigError(
                f"seed range up to {last} overlaps evaluation seeds (>= {EVAL_SEED_BASE})"
            )
        check_output_file(self.out, self.overwrite)
        partial = partial_dir(self.out)
        if self.resume and not (partial / "settings.json").exists():
            raise ConfigError(f"--resume: no interrupted collect into {self.out} ({partial})")
        if partial.exists() and not (self.resume or self.overwrite):
            raise ConfigError(
                f"a collect into {self.out} was interrupted ({partial} keeps its demos): pass "
                "--resume to continue it or --overwrite to start again"
            )


SAVE_EVERY_S = 10.0
"""How often a collecting job saves its demos so far to the partial folder (seconds)."""


@dataclass(frozen=True)
class _Job:
    """One task (or one shard of a single-task suite's seeds) for one worker."""

    env: str
    task: str
    n: int
    max_steps: int
    seed: int
    max_attempts: int
    fixes: bool
    noise: float
    shard: int
    shards: int
    partial: Path
    parent: int
    """The collecting process: a worker whose parent is gone stops (an orphan would go on
    writing into the partial folder)."""

    @property
    def name(self) -> str:
        return f"{self.task}_{self.shard}"


def _task_index(env, job: _Job) -> int:
    """The env's own `task_index` (docs/adding.md, step 3), else the task's place in its suite."""
    index = getattr(env, "task_index", None)
    return get_suite(job.env).tasks.index(job.task) if index is None else index


def _collect_task(job: _Job) -> tuple[list[Episode], int]:
    """Attempts until `job.n` successes or `job.max_attempts`, from where a killed collect
    left the job (its saved demos, attempt count and noise stream), saving as it goes."""
    env = make_env(job.env, task=job.task, max_episode_steps=job.max_steps)
    expert = make_expert(job.env, job.task, job.fixes)
    # one noise stream per (seed, task), independent of worker scheduling; a task split
    # into shards gets one per shard (one stream for all would repeat its noise per shard)
    shard = [job.shard] if job.shards > 1 else []
    rng = np.random.default_rng([job.seed, _task_index(env, job), *shard])
    kept, attempts, done = _load_job(job, rng)
    saved = time.perf_counter()
    while not done and len(kept) < job.n and attempts < job.max_attempts:
        if job.parent not in (os.getpid(), os.getppid()):
            raise SystemExit(f"collect worker: the collect ({job.parent}) is gone")
        goal_seed = job.seed + job.shard + job.shards * attempts  # shards interleave seeds
        attempts += 1
        episode = _attempt(env, expert, job, goal_seed, rng)
        if episode is not None:
            kept.append(episode)
        if time.perf_counter() - saved >= SAVE_EVERY_S:
            _save_job(job, kept, attempts, rng, done=False)
            saved = time.perf_counter()
    if not done:
        _save_job(job, kept, attempts, rng, done=True)
    env.close()
    return kept, attempts


def _attempt(env, expert, job: _Job, goal_seed: int, rng) -> Episode | None:
    """One expert episode; the episode if it succeeded within `job.max_steps`."""
    obs, _ = env.reset(seed=goal_seed)
    if hasattr(expert, "reset"):  # experts that plan per episode (ALOHA, Push-T)
        expert.reset(goal_seed)
    obs_l, act_l, exe_l, rew_l, done_l = [], [], [], [], []
    success = False
    for _ in range(job.max_steps):
        action = expert.act(obs)
        executed = action
        if job.noise > 0:
            executed = action + rng.normal(0.0, job.noise, action.shape).astype(np.float32)
            executed = np.clip(executed, env.action_space.low, env.action_space.high)
        obs_l.append(obs)
        act_l.append(action)
        exe_l.append(executed)
        obs, r, term, trunc, info = env.step(executed)
        rew_l.append(r)
        done_l.append(term)
        if step_success(env, info):
            success = True
        if term or trunc:
            break
    if not success:
        return None
    return Episode(
        obs=np.stack(obs_l),
        actions=np.stack(act_l),
        rewards=np.asarray(rew_l, np.float32),
        dones=np.asarray(done_l),
        task=job.task,
        task_index=_task_index(env, job),
        seed=goal_seed,
        success=True,
        executed_actions=np.stack(exe_l) if job.noise > 0 else None,
        final_obs=np.asarray(obs, np.float32),  # after the last action: robomimic's next_obs
    )


def _save_job(job: _Job, kept: list[Episode], attempts: int, rng, done: bool) -> None:
    """The demos first, then the state that says how many of them count (a kill between
    the two leaves an older state, which names fewer demos)."""
    if kept:
        layout = {"env": job.env, "tasks": list(get_suite(job.env).tasks)}
        write_episodes(job.partial / f"{job.name}.h5", kept, layout)
    state = {"kept": len(kept), "attempts": attempts, "rng": rng.bit_generator.state}
    atomic_write_json(job.partial / f"{job.name}.json", {**state, "done": done})


def _load_job(job: _Job, rng) -> tuple[list[Episode], int, bool]:
    path = job.partial / f"{job.name}.json"
    if not path.exists():
        return [], 0, False
    state = read_json(path)
    try:
        n, attempts, done = state["kept"], state["attempts"], state["done"]
        if not (_is_count(n) and _is_count(attempts) and isinstance(done, bool)):
            raise ValueError("kept and attempts must be counts, done true or false")
        rng.bit_generator.state = state["rng"]
    except (KeyError, TypeError, ValueError) as e:
        raise DatasetError(
            f"collect --resume: {path} is damaged ({type(e).__name__}: {e}); delete "
            f"{job.partial} to collect from the start"
        ) from None
    kept = read_episodes(job.partial / f"{job.name}.h5")[0][:n] if n else []
    if len(kept) != n or attempts < n:  # the file holds fewer; more kept than tried
        raise DatasetError(
            f"collect --resume: {path} names {n} demos in {attempts} attempts, its .h5 holds "
            f"{len(kept)}; delete {job.partial} to collect from the start"
        )
    return kept, attempts, done


def _is_count(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def partial_dir(out: Path) -> Path:
    """Where a collect into `out` keeps its demos until `out` is written."""
    return out.with_name(f".{out.name}.partial")


def _open_partial(cfg: CollectConfig, max_steps: int, shards: int):
    """A fresh partial folder, or with `resume` the interrupted one (its shard count: the
    seeds a shard draws depend on it), locked for this collect; its settings must be this
    collect's. Returns (folder, shards, lock): the lock holds while its file stays open."""
    partial = partial_dir(cfg.out)
    settings = {
        "env": cfg.env,
        "episodes_per_task": cfg.episodes_per_task,
        "max_steps": max_steps,
        "seed": cfg.seed,
        "max_attempts_factor": cfg.max_attempts_factor,
        "expert_fixes": cfg.expert_fixes,
        "action_noise": cfg.action_noise,
        "shards": shards,
    }
    shutil.rmtree(_done_dir(partial), ignore_errors=True)
    lock = _lock(partial)
    if cfg.resume:
        saved = read_json(partial / "settings.json")
        if not isinstance(saved, dict) or not isinstance(saved.get("shards"), int):
            lock.close()
            raise DatasetError(
                f"collect --resume: {partial / 'settings.json'} is damaged (no settings object "
                f"with a shard count); delete {partial} to collect from the start"
            )
        changed = sorted(k for k in settings if saved.get(k) != settings[k])
        if changed:
            lock.close()
            was = ", ".join(f"{k} (it had {saved.get(k)!r})" for k in changed)
            raise ConfigError(
                f"--resume with other settings than the interrupted collect into {cfg.out}: {was}"
            )
        log.info("resuming the collect into %s from %s", cfg.out, partial)
        return partial, int(saved["shards"]), lock
    for old in partial.iterdir():  # what an earlier collect left, all but the lock
        if old.is_dir():
            shutil.rmtree(old)
        elif old.name != LOCK:
            old.unlink()
    atomic_write_json(partial / "settings.json", settings)
    return partial, shards, lock


def _lock(partial: Path):
    """The partial folder's lock, so two collects never write into one folder."""
    return lock_folder(partial, f"another collect is writing into {partial}; wait for it")


def _done_dir(partial: Path) -> Path:
    return partial.with_name(partial.name + ".done")


def _remove_partial(partial: Path) -> None:
    """Renamed first: a kill while deleting leaves nothing that reads as an interrupted
    collect."""
    os.replace(partial, _done_dir(partial))
    shutil.rmtree(_done_dir(partial))


def _jobs(cfg: CollectConfig, tasks, max_steps: int, shards: int, partial: Path) -> list[_Job]:
    n, f = cfg.episodes_per_task, cfg.max_attempts_factor
    quota = [n // shards + (w < n % shards) for w in range(shards)]
    return [
        _Job(
            env=cfg.env,
            task=t,
            n=q,
            max_steps=max_steps,
            seed=cfg.seed,
            max_attempts=f * q,
            fixes=cfg.expert_fixes,
            noise=cfg.action_noise,
            shard=w,
            shards=shards,
            partial=partial,
            parent=os.getpid(),
        )
        for t in tasks
        for w, q in enumerate(quota)
        if q > 0
    ]


def collect_demos(cfg: CollectConfig) -> dict:
    """Run the scripted expert on every task of `cfg.env`; write successes to `cfg.out`.

    Returns a summary with the expert's per-task success rate (successes / attempts). Demos
    so far are kept in a partial folder beside `out` until it is written, so a killed
    collect continues with `resume` and ends with the same file as one that ran through.
    """
    cfg.validate()
    suite = get_suite(cfg.env)
    max_steps = cfg.max_steps or suite.demo_max_steps or suite.max_episode_steps
    # one job per task; a single-task suite splits its task into `shards` jobs
    shards = cfg.shards if len(suite.tasks) == 1 else 1
    if len(suite.tasks) == 1 and cfg.num_workers > shards:
        log.warning(
            "collect %s: --shards %d keeps %d of the --num-workers %d busy; --shards %d "
            "uses them all (and collects other demos: the shards fix the seeds)",
            cfg.env,
            shards,
            shards,
            cfg.num_workers,
            cfg.num_workers,
        )
    partial, shards, lock = _open_partial(cfg, max_steps, shards)
    with lock:
        return _collect(cfg, suite, max_steps, _jobs(cfg, suite.tasks, max_steps, shards, partial))


def _collect(cfg: CollectConfig, suite, max_steps: int, jobs: list[_Job]) -> dict:
    """The jobs in the worker pool (or here), then the dataset from their demos."""
    partial = jobs[0].partial
    t0 = time.perf_counter()
    unit = "shard" if len(jobs) > len(suite.tasks) else "task"  # one task split per worker
    workers = cfg.num_workers if len(jobs) > 1 else 0  # 0: here
    with ProgressBar(total=len(jobs), desc=f"collect {cfg.env}", unit=unit) as bar:
        results = run_jobs(_collect_task, jobs, workers, on_done=bar.update)
    seconds = time.perf_counter() - t0
    episodes, per_task = [], {}
    for task in suite.tasks:
        parts = [r for job, r in zip(jobs, results) if job.task == task]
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
        _remove_partial(partial)  # every job ran to its end: nothing to resume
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
        "shards": jobs[0].shards,
        "expert": per_task,
        "collect_seconds": seconds,
    }
    write_episodes(cfg.out, episodes, env_args)
    _remove_partial(partial)
    total_kept = sum(v["kept"] for v in per_task.values())
    total_att = sum(v["attempts"] for v in per_task.values())
    return {
        "out": str(cfg.out),
        "episodes": len(episodes),
        "per_task": per_task,
        "expert_success": total_kept / max(total_att, 1),
        "seconds": seconds,
    }


def collect_if_missing(out: Path, **fields) -> Path:
    """The demos at `out`: collected (`CollectConfig` with `fields`) unless the file exists,
    resuming a collect into it that was interrupted (benchmark scripts share demos)."""
    if not out.exists():
        collect_demos(CollectConfig(out=out, resume=partial_dir(out).exists(), **fields))
    return out
