"""The rollout collector: an actor-critic and a chunk vector env -> chunk transitions and the
episodes that finished (SB3's `collect_rollouts`, one batched policy call per decision).

One decision = one chunk: the policy samples `k` actions, the env runs them, and the
transition is `(o_t, chunk, R_t = sum gamma^i r, steps run, o_{t+k}, terminated, truncated)`.
The collector owns the episode bookkeeping: every active env has a current `Start` and the
next one, handed to the env ahead of its auto-reset, and each finished episode's outcome goes
back to the episode-start source before the env's next start is drawn.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from chunkrl.algos.starts import EpisodeStarts, Start
from chunkrl.envs import ChunkVecEnv
from chunkrl.policies import GaussianChunkHead


@dataclass
class Rollout:
    """`T` decisions of `N` active envs; chunks `(T, N, k, A)` in normalised action units."""

    obs: torch.Tensor
    chunks: torch.Tensor
    logp: torch.Tensor
    values: torch.Tensor
    rewards: torch.Tensor
    steps: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    final_obs: torch.Tensor
    """Where each chunk ended (before an auto-reset): bootstraps a truncated episode."""
    tasks: np.ndarray
    """Task index of each of the `N` columns."""
    env_steps: int
    wall: float
    sim_wall: float
    """The busiest worker's simulator time over the rollout (what it would take alone)."""


@dataclass
class EpisodeEnd:
    task: int
    start: Start
    success: bool
    length: int
    """Steps to the first success (where a training episode ends), else the episode's length."""
    obs: np.ndarray
    """`(length, obs_dim)`: the observation each step was taken in."""
    actions: np.ndarray
    """`(length, action_dim)`: the actions the env executed (clipped to its action space)."""
    physics_error: bool = False
    """The simulator diverged and the env cut the episode off there (ALOHA)."""


class ChunkRolloutCollector:
    def __init__(self, venv: ChunkVecEnv, starts: EpisodeStarts, rng: np.random.Generator, k: int):
        self.venv, self.starts, self.rng, self.k = venv, starts, rng, k
        self.active = np.arange(0)

    def begin(self, active: np.ndarray) -> None:
        """Start new episodes in the envs `active` (pool ids); the others stay idle."""
        tasks = self.venv.task_indices[active]
        now = [self.starts.next(int(t), self.rng) for t in tasks]
        nxt = [self.starts.next(int(t), self.rng) for t in tasks]
        self._restart(active, now, nxt)

    def _restart(self, active: np.ndarray, now: list[Start], nxt: list[Start]) -> None:
        self.active, self.now, self.next = np.asarray(active), now, nxt
        self.tasks = self.venv.task_indices[self.active]
        self.run_mask = np.zeros(self.venv.num_envs, bool)
        self.run_mask[self.active] = True
        self.next_reset = [None] * self.venv.num_envs
        for i, s in zip(self.active, nxt):
            self.next_reset[i] = s.reset_spec()
        self.obs = self.venv.reset_envs(self.active.tolist(), [s.reset_spec() for s in now])
        self.traj: list[tuple[list, list]] = [([], []) for _ in self.active]

    def state(self) -> dict:
        """The active envs and their current and next starts (JSON)."""
        return {
            "active": self.active.tolist(),
            "now": [s.to_json() for s in self.now],
            "next": [s.to_json() for s in self.next],
        }

    def restore(self, state: dict) -> None:
        """Resume between two reschedules: the interrupted episodes start again from their
        starts (same goals, same demo prefixes), so a resumed run is the same in distribution,
        not bit for bit."""
        now = [Start.from_json(x) for x in state["now"]]
        nxt = [Start.from_json(x) for x in state["next"]]
        self._restart(np.asarray(state["active"], int), now, nxt)

    def collect(self, ac, num_chunks: int) -> tuple[Rollout, list[EpisodeEnd]]:
        """`num_chunks` decisions of every active env with the sampling policy `ac`."""
        T, N, k, A = num_chunks, len(self.active), self.k, ac.config.action_dim
        D = ac.config.obs_dim
        buf = {
            "obs": torch.zeros(T, N, D),
            "chunks": torch.zeros(T, N, k, A),
            "final_obs": torch.zeros(T, N, D),
            **{name: torch.zeros(T, N) for name in ("logp", "values", "rewards")},
            "steps": torch.zeros(T, N, dtype=torch.long),
            "terminated": torch.zeros(T, N, dtype=torch.bool),
            "truncated": torch.zeros(T, N, dtype=torch.bool),
        }
        ends: list[EpisodeEnd] = []
        t0, env_steps, sim_wall = time.perf_counter(), 0, 0.0
        for t in range(T):
            obs_t = torch.as_tensor(self.obs)
            with torch.no_grad():
                dist = ac.distribution(obs_t, k)
                chunk = dist.sample()
                logp = GaussianChunkHead.log_prob(dist, chunk)
                value = ac.value(obs_t)
            env_chunk = ac.normalizer.unnormalize_actions(chunk).numpy()
            pool_chunk = np.zeros((self.venv.num_envs, k, A), np.float32)
            pool_chunk[self.active] = env_chunk
            out = self.venv.step(pool_chunk, active=self.run_mask, next_reset=self.next_reset)
            out = out.select(self.active)
            buf["obs"][t], buf["chunks"][t], buf["logp"][t], buf["values"][t] = (
                obs_t,
                chunk,
                logp,
                value,
            )
            buf["rewards"][t] = torch.as_tensor(out.reward_sum, dtype=torch.float32)
            buf["steps"][t] = torch.as_tensor(out.steps)
            buf["terminated"][t] = torch.as_tensor(out.terminated)
            buf["truncated"][t] = torch.as_tensor(out.truncated)
            buf["final_obs"][t] = torch.as_tensor(out.final_obs)
            env_steps += int(out.steps.sum())
            sim_wall += out.sim_wall
            space = self.venv.single_action_space  # what the env executes: clipped to it
            ends += self._bookkeep(out, np.clip(env_chunk, space.low, space.high))
            self.obs = out.obs
        rollout = Rollout(
            **buf,
            tasks=self.tasks,
            env_steps=env_steps,
            wall=time.perf_counter() - t0,
            sim_wall=sim_wall,
        )
        return rollout, ends

    def _bookkeep(self, out, executed: np.ndarray) -> list[EpisodeEnd]:
        """Extend each env's trajectory; close the finished ones and draw their next starts
        (in env order: a replay store changed by one episode's end serves the next draw)."""
        ends = []
        for i in range(len(self.active)):
            ran = int(out.steps[i])
            self.traj[i][0].append(out.step_obs[i, :ran])
            self.traj[i][1].append(executed[i, :ran])
            if not out.done[i]:
                continue
            task, start = int(self.tasks[i]), self.now[i]
            success = bool(out.episode_success[i])
            length = int(out.episode_first_success[i] if success else out.episode_length[i])
            self.starts.on_episode_end(task, start, success)
            self.now[i] = self.next[i]  # the auto-reset just started it
            self.next[i] = self.starts.next(task, self.rng)
            self.next_reset[self.active[i]] = self.next[i].reset_spec()
            obs, actions = (np.concatenate(x)[:length] for x in self.traj[i])
            diverged = bool(out.episode_physics_error[i])
            ends.append(EpisodeEnd(task, start, success, length, obs, actions, diverged))
            self.traj[i] = ([], [])
        return ends
