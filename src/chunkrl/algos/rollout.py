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

from chunkrl.algos.lifecycle import usable_cores
from chunkrl.algos.starts import EpisodeStarts, Start
from chunkrl.envs import HOLD, ChunkVecEnv
from chunkrl.policies import GaussianChunkHead

APART_MAX_POLICY_SHARE = 0.15
"""Stepping the workers apart was faster where one policy call cost 2-8 % of a decision's
simulation (MetaWorld's MLP: 1.12-1.25x), slower where it cost 32 % (the ALOHA ACT at k = 8:
0.90x) and no faster at 184 % (the ACT at action level): benchmarks/rollout_schedules.py."""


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
    sim_cpu: float
    """The same in CPU time: without the time a worker waited for a core."""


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
    episode_return: float = 0.0
    """The training reward summed over the episode (after the run's scaling and bonus)."""
    max_stage: int = 0
    """Highest reward stage reached (staged suites: ALOHA's 0-4; 0 elsewhere)."""


class ChunkRolloutCollector:
    def __init__(self, venv: ChunkVecEnv, starts: EpisodeStarts, rng: np.random.Generator, k: int):
        self.venv, self.starts, self.rng, self.k = venv, starts, rng, k
        self.active = np.arange(0)
        self._last_costs: tuple[float, float] | None = None
        """(policy seconds a call, busiest worker's simulation seconds a decision), last rollout"""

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

    @staticmethod
    def parse_state(state: dict) -> tuple[np.ndarray, list[Start], list[Start]]:
        """`state()`'s record read back: active envs, their current and next starts."""
        now = [Start.from_json(x) for x in state["now"]]
        nxt = [Start.from_json(x) for x in state["next"]]
        return np.asarray(state["active"], int), now, nxt

    def restore(self, parsed: tuple[np.ndarray, list[Start], list[Start]]) -> None:
        """Resume between two reschedules from `parse_state`'s result: the interrupted
        episodes start again from their starts (same goals, same demo prefixes), so a resumed
        run is the same in distribution, not bit for bit."""
        self._restart(*parsed)

    def collect(self, ac, num_chunks: int) -> tuple[Rollout, list[EpisodeEnd]]:
        """`num_chunks` decisions of every active env with the sampling policy `ac`.

        With two or more worker processes the workers are stepped one at a time
        (`_Overlapped`): each gets its next chunks as soon as its own envs are done,
        so none waits for the others or for the policy call. That runs the policy once per
        worker and decision, so it is used where the last rollout's policy calls were cheap
        beside its simulation (`_overlap_pays`). The same run gives the same rollout either
        way, bit for bit (tested)."""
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
        t0 = time.perf_counter()
        self._ends, self._env_steps, self._sim_wall, self._sim_cpu = [], 0, 0.0, 0.0
        self._policy_calls, self._policy_s = 0, 0.0
        if self._overlap_pays(ac):
            _Overlapped(self, ac, T, buf).run()
        else:
            self._collect_in_step(ac, T, buf)
        self._last_costs = (self._policy_s / max(self._policy_calls, 1), self._sim_wall / T)
        rollout = Rollout(
            **buf,
            tasks=self.tasks,
            env_steps=self._env_steps,
            wall=time.perf_counter() - t0,
            sim_wall=self._sim_wall,
            sim_cpu=self._sim_cpu,
        )
        return rollout, self._ends

    def _overlap_pays(self, ac) -> bool:
        """Whether stepping the workers one at a time is worth its extra policy calls: a
        worker then waits for its own call only, but the policy runs once per worker, and on
        a 2-core machine those calls take cores from the simulating workers. So each worker
        needs a core of its own (more workers share the cores anyway), and the G - 1 extra
        calls must cost under `APART_MAX_POLICY_SHARE` of a decision's simulation, as
        measured on the last rollout (the first one steps the workers together)."""
        if not self.venv.overlappable or _draws_random_numbers(ac) or self._last_costs is None:
            return False
        if len(self.venv.worker_slices) > usable_cores():
            return False
        policy_s, sim_s = self._last_costs
        extra = (len(self.venv.worker_slices) - 1) * policy_s
        return extra < APART_MAX_POLICY_SHARE * sim_s

    def _policy_step(self, ac, obs: torch.Tensor, noise: torch.Tensor | None = None):
        """Chunk, log-prob and value for every row of `obs` (a sample, or `noise` scaled)."""
        t0 = time.perf_counter()
        with torch.no_grad():
            dist = ac.distribution(obs, self.k)
            chunk = dist.sample() if noise is None else noise * dist.scale + dist.loc
            logp = GaussianChunkHead.log_prob(dist, chunk)
            value = ac.value(obs)
        self._policy_calls += 1
        self._policy_s += time.perf_counter() - t0
        return chunk, logp, value

    def _collect_in_step(self, ac, T: int, buf: dict) -> None:
        """All workers step together: one policy call, one vector-env call per decision."""
        k, A = self.k, ac.config.action_dim
        for t in range(T):
            obs_t = torch.as_tensor(self.obs)
            chunk, logp, value = self._policy_step(ac, obs_t)
            env_chunk = ac.normalizer.unnormalize_actions(chunk).numpy()
            pool_chunk = np.zeros((self.venv.num_envs, k, A), np.float32)
            pool_chunk[self.active] = env_chunk
            out = self.venv.step(pool_chunk, active=self.run_mask, next_reset=self.next_reset)
            buf["obs"][t], buf["chunks"][t], buf["logp"][t], buf["values"][t] = (
                obs_t,
                chunk,
                logp,
                value,
            )
            out = out.select(self.active)
            self._finish_step(buf, t, out, env_chunk)
            self.obs = out.obs

    def _finish_step(self, buf: dict, t: int, out, env_chunk: np.ndarray) -> None:
        """Decision t's outcome (rows: the active envs) into the buffer and the bookkeeping."""
        buf["rewards"][t] = torch.as_tensor(out.reward_sum, dtype=torch.float32)
        buf["steps"][t] = torch.as_tensor(out.steps)
        buf["terminated"][t] = torch.as_tensor(out.terminated)
        buf["truncated"][t] = torch.as_tensor(out.truncated)
        buf["final_obs"][t] = torch.as_tensor(out.final_obs)
        self._env_steps += int(out.steps.sum())
        self._sim_wall += out.sim_wall
        self._sim_cpu += out.sim_cpu
        space = self.venv.single_action_space  # what the env executes: clipped to it
        self._ends += self._bookkeep(out, np.clip(env_chunk, space.low, space.high))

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
            ret, stage = float(out.episode_return[i]), int(out.episode_max_stage[i])
            ends.append(
                EpisodeEnd(task, start, success, length, obs, actions, diverged, ret, stage)
            )
            self.traj[i] = ([], [])
        return ends


def _draws_random_numbers(ac) -> bool:
    """Whether the policy's forward pass draws random numbers (dropout in training mode). The
    overlapped schedule runs it once per worker and decision, so only the in-step schedule
    keeps such a policy's stream of random numbers."""
    dropouts = (torch.nn.Dropout, torch.nn.Dropout1d, torch.nn.Dropout2d, torch.nn.AlphaDropout)
    for m in ac.modules():
        if m.training and isinstance(m, dropouts) and m.p > 0:
            return True
        if m.training and isinstance(m, torch.nn.MultiheadAttention) and m.dropout > 0:
            return True
    return False


class _Overlapped:
    """One rollout with the workers stepped one at a time: worker g's decision t goes out as
    soon as g's own decision t-1 is back, so no worker waits for another, and the policy call
    for one worker's envs runs while the others simulate. What the in-step schedule gets by
    doing everything in order, this one keeps by construction, so both give the same rollout:
    - the policy runs on all N rows every time (the rows of other workers hold whatever they
      last saw): each row is computed in a batch of the same size, at the same place;
    - decision t's sampling noise is drawn for all N rows at once, by the first worker to
      reach t;
    - decision t's episode ends are booked (next starts drawn, in env order) once every
      worker has returned t;
    - an env whose episode ended in a decision not booked yet is sent `HOLD`: should its new
      episode end in this call too, the env waits at that end, and is reset from the start
      the booking gives it before its worker goes on."""

    def __init__(self, collector: ChunkRolloutCollector, ac, T: int, buf: dict):
        self.c, self.ac, self.T, self.buf = collector, ac, T, buf
        venv = collector.venv
        self.slices = venv.worker_slices
        self.row_of = {int(i): r for r, i in enumerate(collector.active)}
        self.next_t = [0] * len(self.slices)
        self.parts: list[dict[int, dict]] = [{} for _ in range(T)]
        self.ended: list[list[int]] = [[] for _ in range(T)]
        self.unbooked_ends = np.zeros(venv.num_envs, np.int64)
        self.held: dict[int, list[int]] = {}  # decision -> envs waiting at an episode end
        self.noise: list[torch.Tensor] = []
        shape = (T, len(collector.active), collector.k, ac.config.action_dim)
        self.env_chunks = np.zeros(shape, np.float32)
        self.sent_hold: list[set[int]] = [set() for _ in self.slices]
        self.busy: set[int] = set()
        self.booked = 0

    def run(self) -> None:
        for g in range(len(self.slices)):
            self._send(g)
        while self.booked < self.T:
            g, reply = self.c.venv.next_result()
            self._take(g, reply)
            while self.booked < self.T and len(self.parts[self.booked]) == len(self.slices):
                self._book(self.booked)
                self.booked += 1
            for w in range(len(self.slices)):
                if self._can_send(w):
                    self._send(w)

    def _can_send(self, g: int) -> bool:
        """Worker g is idle, has decisions left, and none of its envs waits for a reset."""
        sl = self.slices[g]
        waiting = any(sl.start <= i < sl.stop for envs in self.held.values() for i in envs)
        return self.next_t[g] < self.T and g not in self.busy and not waiting

    def _send(self, g: int) -> None:
        c, t, sl = self.c, self.next_t[g], self.slices[g]
        obs = torch.as_tensor(c.obs)
        if len(self.noise) == t:  # the draw the in-step schedule's dist.sample() makes
            shape = (len(obs), c.k, self.ac.config.action_dim)
            self.noise.append(torch.empty(shape).normal_())
        chunk, logp, value = c._policy_step(self.ac, obs, self.noise[t])
        rows = [self.row_of[i] for i in range(sl.start, sl.stop) if i in self.row_of]
        for key, x in (("obs", obs), ("chunks", chunk), ("logp", logp), ("values", value)):
            self.buf[key][t, rows] = x[rows]
        self.env_chunks[t, rows] = self.ac.normalizer.unnormalize_actions(chunk[rows]).numpy()
        n = sl.stop - sl.start
        chunks = np.zeros((n, c.k, self.ac.config.action_dim), np.float32)
        hold = {i for i in range(sl.start, sl.stop) if self.unbooked_ends[i]}
        next_reset = [HOLD if i in hold else c.next_reset[i] for i in range(sl.start, sl.stop)]
        for r in rows:
            chunks[int(c.active[r]) - sl.start] = self.env_chunks[t, r]
        active = c.run_mask[sl]
        self.c.venv.submit_worker(g, chunks, np.full(n, c.k), active, next_reset)
        self.sent_hold[g], self.next_t[g] = hold, t + 1
        self.busy.add(g)

    def _take(self, g: int, reply: dict) -> None:
        """Worker g's reply to its last decision: its envs' next observations, and which of
        them ended an episode (and, if sent `HOLD`, wait at its end)."""
        t, sl = self.next_t[g] - 1, self.slices[g]
        self.parts[t][g] = reply
        self.busy.discard(g)
        for i in range(sl.start, sl.stop):
            if i not in self.row_of:
                continue
            j = i - sl.start
            self.c.obs[self.row_of[i]] = reply["obs"][j]
            if reply["terminated"][j] or reply["truncated"][j]:
                self.ended[t].append(i)
                self.unbooked_ends[i] += 1
                if i in self.sent_hold[g]:
                    self.held.setdefault(t, []).append(i)

    def _book(self, t: int) -> None:
        """Decision t is back from every worker: book it as the in-step schedule would, then
        reset the envs that waited at an episode end from the starts the booking drew."""
        c = self.c
        out = c.venv.merge([self.parts[t].pop(g) for g in range(len(self.slices))])
        c._finish_step(self.buf, t, out.select(c.active), self.env_chunks[t])
        for i in self.ended[t]:
            self.unbooked_ends[i] -= 1
        for i in self.held.pop(t, []):
            spec = c.now[self.row_of[i]].reset_spec()  # the start its auto-reset would take
            c.obs[self.row_of[i]] = c.venv.reset_envs([i], [spec])[0]
