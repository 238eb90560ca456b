"""What a PPO iteration logs, and the in-run throughput probe (kept out of the loop so the
loop reads as the algorithm)."""

from __future__ import annotations

import logging
import time

import numpy as np
import torch

from chunkrl.algos.advantages import explained_variance
from chunkrl.algos.demo_starts import DemoStartCurriculum
from chunkrl.algos.goal_replay import FailedGoalReplay

log = logging.getLogger(__name__)


def ppo_scalars(stats, batch, rollout, ends, parts, raw_sps, names, staged=False) -> dict:
    """TensorBoard scalars of one iteration: losses, schedules, buffer, episode starts,
    throughput, the training episodes' success, length, return and, on a suite with a
    `staged` reward, highest stage (over `ends` not started from a demo), and the episodes
    the simulator cut off by diverging."""
    ac, opt, buffer, starts = parts.ac, parts.opt, parts.buffer, parts.starts
    train_ends = [e for e in ends if not e.start.from_demo]
    sps = rollout.env_steps / rollout.wall
    out = {
        **stats,
        # how well the rollout's values (before this update) predicted its returns
        "ppo/explained_variance": explained_variance(batch["values"], batch["ret"]),
        "policy/log_std": ac.gaussian.log_std.mean().item(),
        "schedule/actor_lr": opt.param_groups[0]["lr"],
        "buffer/size": len(buffer),
        "buffer/agent_fraction": buffer.agent_fraction,
        "buffer/admitted": buffer.admitted,
        "buffer/rejected_too_long": buffer.rejected_too_long,
        "buffer/rejected_no_room": buffer.rejected_no_room,
        "perf/rollout_steps_per_s": sps,
        # includes auto-resets and the bookkeeping for the demo buffer
        "perf/rollout_over_raw_sim": sps / raw_sps,
        # against this rollout's own simulator time, so other load hits both sides alike
        "perf/rollout_over_sim_time": rollout.sim_wall / rollout.wall,
        "perf/rollout_over_sim_cpu_time": rollout.sim_cpu / rollout.wall,
        "env/physics_errors": sum(e.physics_error for e in ends),
    }
    replay = starts.find(FailedGoalReplay)
    if replay is not None:
        out["goal_replay/stored"] = len(replay)
        out["goal_replay/replayed"] = replay.replayed
        out["goal_replay/solved"] = replay.solved
        out["goal_replay/dropped"] = replay.dropped
    curriculum = starts.find(DemoStartCurriculum)
    if curriculum is not None:
        out["demo_starts/started"] = curriculum.starts
        for t, b in curriculum.back.items():
            out[f"demo_starts/back/{names[t]}"] = b
    if train_ends:
        out["train/success"] = np.mean([e.success for e in train_ends])
        out["train/episode_length"] = np.mean([e.length for e in train_ends])
        out["train/episode_return"] = np.mean([e.episode_return for e in train_ends])
        if staged:
            out["train/max_stage"] = np.mean([e.max_stage for e in train_ends])
        for t in sorted({e.task for e in train_ends}):
            out[f"train_task/{names[t]}"] = np.mean([e.success for e in train_ends if e.task == t])
    return out


def throughput_probe(venv, ac, k: int, steps: int = 2_000) -> float:
    """Raw simulator env steps/s on these envs, measured against the same run's policy loop.

    Runs about `steps` env steps of decisions with the policy sampling (its own generator,
    so the training RNG stream is untouched and resume stays exact), then resets to the same
    goals and replays the very same chunks without the policy. Runs before the first
    training reset; logs both. (A fixed step budget: 80 MT10 envs x 40 chunks took 13 s.)
    """
    chunks = max(4, -(-steps // (venv.num_envs * k)))
    gen = torch.Generator().manual_seed(0)
    seeds = list(range(venv.num_envs))
    obs = venv.reset(seeds)
    sent, steps = [], 0
    t0 = time.perf_counter()
    for _ in range(chunks):
        with torch.no_grad():
            dist = ac.distribution(torch.as_tensor(obs), k)
            chunk = torch.normal(dist.loc, dist.scale, generator=gen)
            env_chunk = ac.normalizer.unnormalize_actions(chunk).numpy()
        out = venv.step(env_chunk)
        sent.append(env_chunk)
        obs, steps = out.obs, steps + int(out.steps.sum())
    with_policy = steps / (time.perf_counter() - t0)
    venv.reset(seeds)
    t0 = time.perf_counter()
    for c in sent:
        venv.step(c)
    raw = steps / (time.perf_counter() - t0)
    log.info(
        "raw simulator %.0f env steps/s, with the policy in the loop %.0f (ratio %.2f; %d envs, "
        "%d-step chunks)",
        raw,
        with_policy,
        with_policy / raw,
        venv.num_envs,
        k,
    )
    return raw
