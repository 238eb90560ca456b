"""Vector env whose workers run whole chunks.

One MetaWorld step costs about as much as a pipe round trip, so one env per process gains
nothing. Instead each worker process owns several envs and, per call, runs a whole chunk in
each of them; the policy is queried once per chunk for all envs in one batch.
`num_workers=0` runs the same code in-process (deterministic, easiest to debug).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import wait as wait_for_replies
from typing import Any

import gymnasium as gym
import numpy as np

from chunkrl.core.errors import EnvError, WorkerDiedError
from chunkrl.core.jobs import exit_status
from chunkrl.envs.chunked import discounted_sum, step_success

log = logging.getLogger(__name__)

MAX_TRIES_PER_CALL = 3
"""Replacement workers one call may use up before the run stops (Ray backend)."""


@dataclass(frozen=True)
class ResetSpec:
    """How an env's next episode starts: on goal `seed` (None: the env draws its own), then
    stepping `replay_actions` `(n, action_dim)` right after the reset (a demo's first actions
    on its own goal: a start from a demo state; passed as `options={"replay_actions": a}`)."""

    seed: int | None = None
    replay_actions: np.ndarray | None = None


HOLD = "hold"
"""A `next_reset` entry that says: if this episode ends in this call, leave the env at its end
(no auto-reset); the caller resets it once it knows how the next episode starts."""


def _as_spec(spec: ResetSpec | int | None) -> ResetSpec | None:
    """An int is a goal seed; a numpy integer counts as one."""
    if spec is None or isinstance(spec, ResetSpec):
        return spec
    return ResetSpec(seed=int(spec))


@dataclass
class VecChunkStep:
    """Result of one vector chunk step; every array has leading dim `num_envs`.

    `obs` is the observation to act on next: after an auto-reset it is the new episode's
    first observation, while `final_obs` is where the finished episode ended (use it to
    bootstrap a truncated episode). `rewards` is `(N, h)`, zero past `steps`; `step_obs`
    `(N, h, obs_dim)` is the observation each action of the chunk was taken in (zero past
    `steps`), so a caller can keep every step of an episode, not only chunk starts.
    Episode statistics (`episode_*`) are valid where `terminated | truncated`;
    `episode_first_success` is the step of the first success (0: none), which is the episode's
    length when it terminates on success; `episode_max_stage` the highest `info["stage"]` of
    the episode (suites with staged rewards, e.g. ALOHA's 0-4; 0 elsewhere);
    `episode_score` the highest `info["score"]` (Push-T: coverage / 0.95, capped at 1;
    suites without a score: 1 if the episode succeeded, else 0); `episode_physics_error`
    whether the simulator diverged and cut the episode off (`info["physics_error"]`, ALOHA).
    `sim_seconds` is the time each env spent simulating its part of the call (its steps and
    an auto-reset; not rendering), `sim_cpu_seconds` the CPU time of the same (without the
    time the worker waited for a core: another process's, or the hypervisor's), and
    `sim_wall` / `sim_cpu` the busiest worker's totals of each: what the call would have
    taken with nothing but the simulator running.
    """

    obs: np.ndarray
    final_obs: np.ndarray
    rewards: np.ndarray
    step_obs: np.ndarray
    reward_sum: np.ndarray
    steps: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    success: np.ndarray
    episode_return: np.ndarray
    episode_length: np.ndarray
    episode_success: np.ndarray
    episode_first_success: np.ndarray
    episode_max_stage: np.ndarray
    episode_score: np.ndarray
    episode_physics_error: np.ndarray
    sim_seconds: np.ndarray
    sim_cpu_seconds: np.ndarray
    frames: dict[int, list[np.ndarray]]
    sim_wall: float = 0.0
    sim_cpu: float = 0.0

    @property
    def done(self) -> np.ndarray:
        return self.terminated | self.truncated

    def select(self, ids: np.ndarray) -> VecChunkStep:
        """The rows `ids` only (renumbered 0..len(ids)-1), e.g. the envs that were active."""
        ids = np.asarray(ids)
        where = {int(i): j for j, i in enumerate(ids)}
        skip = ("frames", "sim_wall", "sim_cpu")
        arrays = {k: v[ids] for k, v in vars(self).items() if k not in skip}
        frames = {where[i]: f for i, f in self.frames.items() if i in where}
        return VecChunkStep(**arrays, frames=frames, sim_wall=self.sim_wall, sim_cpu=self.sim_cpu)


_EPISODE_KEYS = (
    "return",
    "length",
    "success",
    "first_success",
    "max_stage",
    "score",
    "physics_error",
)


def _render_into(env, frames: list, spent: list[float]) -> None:
    """Append `env`'s frame to `frames`, adding the wall-clock and CPU seconds it took to
    `spent` (rendering is not simulation)."""
    t, cpu = time.perf_counter(), time.thread_time()
    frames.append(env.render())
    spent[0] += time.perf_counter() - t
    spent[1] += time.thread_time() - cpu


class _EnvGroup:
    """A list of envs stepped chunk by chunk; the unit a worker process owns."""

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], gamma: float, autoreset: bool):
        self.envs = [fn() for fn in env_fns]
        self.gamma = gamma
        self.autoreset = autoreset
        n = len(self.envs)
        self.ep_return = np.zeros(n)
        self.ep_length = np.zeros(n, np.int64)
        self.ep_success = np.zeros(n, bool)
        self.ep_first_success = np.zeros(n, np.int64)
        self.ep_max_stage = np.zeros(n, np.int64)
        self.ep_score = np.zeros(n)
        self.ep_physics_error = np.zeros(n, bool)
        self.ended = np.zeros(n, bool)  # an episode ended and no reset since (no autoreset)
        self.last_obs = [None] * n

    def spaces(self):
        env = self.envs[0]
        for e in self.envs:
            if not hasattr(e, "task") or not hasattr(e, "task_index"):
                raise EnvError(
                    f"{type(e.unwrapped).__name__} has no `task` and `task_index` attributes "
                    "(docs/adding.md, step 3; a wrapper forwards them as a TaskEnvWrapper)"
                )
        attrs = [{"task": e.task, "task_index": e.task_index} for e in self.envs]
        return env.observation_space, env.action_space, attrs

    def reset(self, ids: Sequence[int], specs: Sequence[ResetSpec | None]):
        obs = []
        for i, spec in zip(ids, specs):
            spec = spec or ResetSpec()
            seed = None if spec.seed is None else int(spec.seed)
            replay = spec.replay_actions
            options = None if replay is None else {"replay_actions": replay}
            o, info = self.envs[i].reset(seed=seed, options=options)
            if replay is not None and info.get("replayed_steps") != len(replay):
                raise EnvError(
                    f"{type(self.envs[i].unwrapped).__name__} did not replay a start's actions (reset's "
                    'options["replay_actions"], reported as info["replayed_steps"]), which '
                    "demo starts need: pass --starts.demo-starts 0"
                )
            self.ep_return[i] = 0.0
            self.ep_length[i] = 0
            self.ep_success[i] = False
            self.ep_first_success[i] = 0
            self.ep_max_stage[i] = 0
            self.ep_score[i] = 0.0
            self.ep_physics_error[i] = False
            self.ended[i] = False
            self.last_obs[i] = o
            obs.append(o)
        return np.stack(obs)

    def step(
        self,
        chunks: np.ndarray,
        lengths: np.ndarray,
        active: np.ndarray,
        render: set,
        next_reset: Sequence[ResetSpec | None] | None = None,
    ):
        n, h, _ = chunks.shape
        out = self._empty_out(n, h)
        for i in range(n):
            if not active[i]:
                if self.last_obs[i] is not None:  # else never reset: zeros
                    out["obs"][i] = out["final_obs"][i] = self.last_obs[i]
                continue
            next_i = None if next_reset is None else next_reset[i]
            self._step_env(i, chunks[i], int(lengths[i]), i in render, next_i, out)
        return out

    def _empty_out(self, n: int, h: int) -> dict:
        obs_dim = self.envs[0].observation_space.shape[0]  # env 0 may never have been reset
        return {
            "obs": np.zeros((n, obs_dim), np.float32),
            "final_obs": np.zeros((n, obs_dim), np.float32),
            "rewards": np.zeros((n, h), np.float32),
            "step_obs": np.zeros((n, h, obs_dim), np.float32),
            "reward_sum": np.zeros(n, np.float64),
            "steps": np.zeros(n, np.int64),
            "terminated": np.zeros(n, bool),
            "truncated": np.zeros(n, bool),
            "success": np.zeros(n, bool),
            "episode_return": np.zeros(n),
            "episode_length": np.zeros(n, np.int64),
            "episode_success": np.zeros(n, bool),
            "episode_first_success": np.zeros(n, np.int64),
            "episode_max_stage": np.zeros(n, np.int64),
            "episode_score": np.zeros(n),
            "episode_physics_error": np.zeros(n, bool),
            "sim_seconds": np.zeros(n),
            "sim_cpu_seconds": np.zeros(n),
            "frames": {},
        }

    def _step_env(self, i: int, chunk, length: int, render: bool, next_reset, out: dict) -> None:
        """Run env i's chunk (its first `length` actions) and write row i of `out`."""
        env = self.envs[i]
        if self.ended[i]:  # a simulator stepped past its episode's end: silent or a crash
            raise EnvError(
                f"an env of task {env.task!r} was stepped after its episode ended; reset it "
                "first (the vector env runs without autoreset, or held it at the end)"
            )
        frames = [] if render else None
        t0, cpu0 = time.perf_counter(), time.thread_time()
        rendering = [0.0, 0.0]  # wall-clock, CPU seconds
        if frames is not None and self.ep_length[i] == 0:  # a video starts at the reset
            _render_into(env, frames, rendering)
        obs, term, trunc, k = self.last_obs[i], False, False, 0
        for k in range(length):
            out["step_obs"][i, k] = obs
            obs, r, term, trunc, info = env.step(chunk[k])
            success = step_success(env, info)
            out["rewards"][i, k] = r
            self.ep_max_stage[i] = max(self.ep_max_stage[i], info.get("stage", 0))
            score = info.get("score", float(success))
            self.ep_score[i] = max(self.ep_score[i], score)
            self.ep_physics_error[i] |= bool(info.get("physics_error", False))
            if success:
                out["success"][i] = True
                if not self.ep_first_success[i]:
                    self.ep_first_success[i] = self.ep_length[i] + k + 1
            if frames is not None:
                _render_into(env, frames, rendering)
            if term or trunc:
                break
        steps = k + 1
        out["steps"][i] = steps
        out["reward_sum"][i] = discounted_sum(out["rewards"][i, :steps], self.gamma)
        self.ep_return[i] += out["rewards"][i, :steps].sum()
        self.ep_length[i] += steps
        self.ep_success[i] |= out["success"][i]
        out["final_obs"][i] = obs
        out["terminated"][i], out["truncated"][i] = term, trunc
        if frames is not None:
            out["frames"][i] = frames
        if term or trunc:
            for key in _EPISODE_KEYS:
                out[f"episode_{key}"][i] = getattr(self, f"ep_{key}")[i]
            self.ended[i] = True  # until a reset: the autoreset's below, or the caller's
            if self.autoreset and not (isinstance(next_reset, str) and next_reset == HOLD):
                obs = self.reset([i], [next_reset])[0]
        out["sim_seconds"][i] = time.perf_counter() - t0 - rendering[0]
        out["sim_cpu_seconds"][i] = time.thread_time() - cpu0 - rendering[1]
        self.last_obs[i] = obs
        out["obs"][i] = obs

    def replay(self, specs: Sequence[ResetSpec | None], chunks: Sequence[list[np.ndarray]]):
        """Bring fresh envs to where lost ones were: env i restarts its episode from
        `specs[i]` and steps the chunks it had run since (None: never started). The same
        seed and actions give the same state, episode statistics included."""
        for i, (spec, done_chunks) in enumerate(zip(specs, chunks)):
            if spec is None:
                continue
            self.reset([i], [spec])
            for chunk in done_chunks:
                scratch = self._empty_out(len(self.envs), len(chunk))
                self._step_env(i, chunk, len(chunk), False, None, scratch)

    def close(self):
        for env in self.envs:
            env.close()


def _worker(conn, parent_ends, env_fns, gamma, autoreset):
    # Ctrl-C reaches the whole process group: the parent handles it and closes the workers
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # the parent's ends of this pipe and of the earlier workers', inherited by fork: closed,
    # so that a parent that dies (SIGKILL, the OOM killer) leaves each pipe with no writer
    # and `recv` ends every worker at once
    for end in parent_ends:
        end.close()
    try:
        group = _EnvGroup(env_fns, gamma, autoreset)
        conn.send(("ok", None))
    except BaseException as e:  # report construction errors to the parent
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    while True:
        try:
            cmd, args = conn.recv()
        except EOFError:  # the parent is gone
            cmd = "close"
        if cmd == "close":
            group.close()
            conn.close()
            return
        try:
            conn.send(("ok", getattr(group, cmd)(*args)))
        except BaseException as e:
            conn.send(("error", f"{type(e).__name__}: {e}"))


class _LocalGroups:
    """One env group in this process (`num_workers=0`): deterministic, easiest to debug."""

    restartable = False

    def __init__(self, fn_groups, gamma: float, autoreset: bool):
        self.groups = [_EnvGroup(fns, gamma, autoreset) for fns in fn_groups]
        self._results: dict[int, Any] = {}

    def submit(self, g: int, cmd: str, args: tuple) -> None:
        self._results[g] = getattr(self.groups[g], cmd)(*args)

    def result(self, g: int):
        return self._results.pop(g)

    def pid(self, g: int) -> int:
        return os.getpid()

    def close(self) -> None:
        for group in self.groups:
            group.close()


class _ProcessGroups:
    """One worker process per env group, talking over a pipe (the default backend)."""

    restartable = False

    def __init__(self, fn_groups, gamma: float, autoreset: bool, context: str):
        ctx = mp.get_context(context)
        self._conns, self._procs, self._broken = [], [], False
        for fns in fn_groups:
            parent, child = ctx.Pipe()
            args = (child, [*self._conns, parent], list(fns), gamma, autoreset)
            p = ctx.Process(target=_worker, args=args, daemon=True)
            p.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(p)
        try:
            for g in range(len(fn_groups)):
                self.result(g)  # construction errors surface here
        except BaseException:
            self.close()
            raise

    def submit(self, g: int, cmd: str, args: tuple) -> None:
        try:
            self._conns[g].send((cmd, args))
        except OSError:  # BrokenPipeError / ConnectionResetError: the worker is gone
            raise self._died(g) from None

    def result(self, g: int):
        try:
            status, payload = self._conns[g].recv()
        except (EOFError, OSError):
            raise self._died(g) from None
        if status == "error":
            raise EnvError(f"vector env worker failed: {payload}")
        return payload

    def pid(self, g: int) -> int:
        return self._procs[g].pid

    def ready(self, groups: list[int]) -> int:
        """The first of `groups` (oldest first) whose reply has arrived, waiting for one."""
        by_conn = {self._conns[g]: g for g in groups}
        arrived = {by_conn[c] for c in wait_for_replies(list(by_conn))}
        return next(g for g in groups if g in arrived)

    def _died(self, g: int) -> EnvError:
        """The one-line error for a worker that vanished (killed, out of memory, crashed)."""
        self._broken = True
        p = self._procs[g]
        return WorkerDiedError(f"vector env worker {g} (pid {p.pid}) died ({exit_status(p)})")

    def close(self) -> None:
        for conn, p in zip(self._conns, self._procs):
            if self._broken:
                # after a worker died the others may be blocked sending replies no one reads
                p.terminate()
                continue
            try:
                conn.send(("close", ()))
            except OSError:
                pass
        for conn, p in zip(self._conns, self._procs):
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)
            conn.close()


class ChunkVecEnv:
    """`num_envs` envs split over `num_workers` workers (0 = in-process).

    `step(chunks, lengths)` takes `(N, h, action_dim)` chunks and, optionally, how many of
    each chunk's actions to run (`lengths`, default all `h`) and which envs take part
    (`active`, default all). With `autoreset` a finished env is reset at once as
    `next_reset[i]` says (a `ResetSpec`: goal seed and demo actions to replay; None, or no
    `next_reset`, lets the env draw its next goal from its own generator); otherwise the
    caller resets it with `reset_envs`.

    `backend`: "process" (worker processes on this machine; one that dies raises one
    `EnvError`) or "ray" (Ray actors, on this machine or on the cluster at `ray_address`;
    one that dies is replaced and its envs' episodes are re-run from their start specs and
    the chunks they had run, so the run goes on with the same trajectories). Both backends
    run the same env-group code: same seeds, same trajectories.
    """

    def __init__(
        self,
        env_fns: Sequence[Callable[[], gym.Env]],
        num_workers: int = 0,
        gamma: float = 0.99,
        autoreset: bool = True,
        context: str = "fork",
        backend: str = "process",
        ray_address: str | None = None,
    ):
        if not env_fns:
            raise EnvError("ChunkVecEnv needs at least one env")
        if backend not in ("process", "ray"):
            raise EnvError(f"backend must be 'process' or 'ray', got {backend!r}")
        self.num_envs = len(env_fns)
        num_workers = min(num_workers, self.num_envs)
        self.num_workers, self.gamma, self.autoreset = num_workers, gamma, autoreset
        self._closed = False
        self._in_flight: list[int] = []
        """Workers sent a `submit_worker` call whose reply is not read yet, oldest first."""
        self.restarts = 0
        """Workers replaced after they died (Ray backend)."""
        bounds = np.linspace(0, self.num_envs, max(num_workers, 1) + 1).round().astype(int)
        self._slices = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]
        fn_groups = [list(env_fns[sl]) for sl in self._slices]
        if backend == "ray":
            from chunkrl.envs.ray_backend import RayGroups

            self._groups = RayGroups(fn_groups, gamma, autoreset, ray_address)
        elif num_workers == 0:
            self._groups = _LocalGroups(fn_groups, gamma, autoreset)
        else:
            self._groups = _ProcessGroups(fn_groups, gamma, autoreset, context)
        # what a replacement worker needs to rebuild its envs' episodes
        self._episode_start: list[ResetSpec | None] = [None] * self.num_envs
        self._episode_chunks: list[list[np.ndarray]] = [[] for _ in range(self.num_envs)]
        try:
            spaces = self._call({g: ("spaces", ()) for g in range(len(self._slices))})
        except BaseException:
            self.close()
            raise
        spaces = [spaces[g] for g in range(len(self._slices))]
        self.single_observation_space, self.single_action_space = spaces[0][0], spaces[0][1]
        attrs = [a for s in spaces for a in s[2]]
        self.tasks = [a["task"] for a in attrs]
        self.task_indices = np.array([a["task_index"] for a in attrs])

    def _call(self, calls: dict[int, tuple[str, tuple]]) -> dict[int, Any]:
        """Send each group its call, then gather the replies (the groups run side by side).
        Every reply is read before the first error is raised: one left in its pipe would be
        read as the answer to the next call."""
        for g, (cmd, args) in calls.items():
            self._groups.submit(g, cmd, args)
        replies, error = {}, None
        for g, (cmd, args) in calls.items():
            try:
                replies[g] = self._result(g, cmd, args)
            except EnvError as e:
                error = error or e
        if error is not None:
            raise error
        return replies

    def _result(self, g: int, cmd: str, args: tuple, tries: int = 0):
        try:
            return self._groups.result(g)
        except WorkerDiedError as e:
            if not self._groups.restartable or self._closed:
                raise
            if tries >= MAX_TRIES_PER_CALL:  # it dies where it stands: a fault, not bad luck
                raise WorkerDiedError(f"{e}, the same call {tries + 1} times in a row") from None
            log.warning("%s: replacing it and re-running its envs' episodes from their seeds", e)
            self._restart(g)
            self._groups.submit(g, cmd, args)
            return self._result(g, cmd, args, tries + 1)

    def _restart(self, g: int) -> None:
        self._groups.restart(g)
        self.restarts += 1
        sl = self._slices[g]
        starts, chunks = self._episode_start[sl], list(self._episode_chunks[sl])
        for j, spec in enumerate(starts):
            if spec is not None and spec.seed is None:
                log.warning(
                    "env %d: no goal seed, its episode restarts on a fresh goal", sl.start + j
                )
                chunks[j] = []
        self._groups.submit(g, "replay", (starts, chunks))
        self._groups.result(g)
        log.warning("worker %d replaced (%d restart(s) so far); the run goes on", g, self.restarts)

    def _track_resets(self, ids: Sequence[int], specs: Sequence[ResetSpec | None]) -> None:
        for i, spec in zip(ids, specs):
            self._episode_start[i] = spec or ResetSpec()
            self._episode_chunks[i] = []

    def _track_step(self, chunks, out: VecChunkStep, active, next_reset) -> None:
        for i in np.nonzero(active)[0]:
            spec = None if next_reset is None else next_reset[i]
            held = isinstance(spec, str) and spec == HOLD  # waits at its end: still that episode
            if out.done[i] and self.autoreset and not held:
                self._track_resets([i], [spec])
            else:
                self._episode_chunks[i].append(chunks[i, : out.steps[i]].copy())

    def reset(self, seeds: Sequence[int | None] | None = None) -> np.ndarray:
        """Reset every env; `seeds[i]` fixes env i's goal. Returns `(N, obs_dim)`."""
        seeds = list(seeds) if seeds is not None else [None] * self.num_envs
        return self.reset_envs(list(range(self.num_envs)), seeds)

    def reset_envs(self, ids: Sequence[int], specs: Sequence[ResetSpec | int | None]) -> np.ndarray:
        """Reset the envs `ids`; `specs[j]` says how env `ids[j]` starts: a `ResetSpec`, a
        goal seed, or None (the env draws its own goal). Returns `(len(ids), obs_dim)`."""
        if len(ids) != len(specs):
            raise EnvError(f"reset_envs: {len(ids)} env ids but {len(specs)} reset specs")
        by_group: list[tuple[list[int], list]] = [([], []) for _ in self._slices]
        where = []
        for i, spec in zip(ids, specs):
            g = self._group_of(i)
            by_group[g][0].append(i - self._slices[g].start)
            by_group[g][1].append(_as_spec(spec))
            where.append((g, len(by_group[g][0]) - 1))
        calls = {g: ("reset", by_group[g]) for g, (ids_g, _) in enumerate(by_group) if ids_g}
        results = self._call(calls)
        if self._groups.restartable:
            self._track_resets(ids, [_as_spec(spec) for spec in specs])
        return np.stack([results[g][j] for g, j in where]) if where else np.zeros((0,))

    def worker_of(self, i: int) -> int:
        """Which worker (slice of envs) steps env `i` (0 when in-process)."""
        return self._group_of(i)

    def worker_pid(self, g: int) -> int:
        """The process id of worker g (tests kill it)."""
        return self._groups.pid(g)

    def _group_of(self, i: int) -> int:
        for g, sl in enumerate(self._slices):
            if sl.start <= i < sl.stop:
                return g
        raise EnvError(f"env index {i} outside [0, {self.num_envs})")

    def step(
        self,
        chunks: np.ndarray,
        lengths: np.ndarray | None = None,
        active: np.ndarray | None = None,
        render: Sequence[int] = (),
        next_reset: Sequence[ResetSpec | None] | None = None,
    ) -> VecChunkStep:
        """Run chunk `i` `(h, action_dim)` in env `i`; `next_reset[i]` is how env i's
        auto-reset starts its next episode if this one ends in this call."""
        chunks = np.asarray(chunks, dtype=np.float32)
        if chunks.ndim != 3 or chunks.shape[0] != self.num_envs:
            raise EnvError(
                f"chunks must have shape ({self.num_envs}, h, action_dim), got {chunks.shape}"
            )
        n, h, _ = chunks.shape
        lengths = np.full(n, h) if lengths is None else np.asarray(lengths)
        active = np.ones(n, bool) if active is None else np.asarray(active, bool)
        run = lengths[active] if lengths.shape == (n,) and active.shape == (n,) else None
        if run is None or ((run < 1) | (run > h)).any():
            raise EnvError(f"lengths must be ({n},) with 1..{h} actions for each active env")
        render = set(render)
        if next_reset is not None:
            # an int is a goal seed, as in reset_envs
            next_reset = [
                r if isinstance(r, str) and r == HOLD else _as_spec(r) for r in next_reset
            ]
            if len(next_reset) != n:
                raise EnvError(
                    f"next_reset must have one entry per env ({n}), got {len(next_reset)}"
                )
        args = [
            (
                chunks[sl],
                lengths[sl],
                active[sl],
                {i - sl.start for i in render if sl.start <= i < sl.stop},
                None if next_reset is None else next_reset[sl],
            )
            for sl in self._slices
        ]
        replies = self._call({g: ("step", a) for g, a in enumerate(args)})
        out = self.merge([replies[g] for g in range(len(args))])
        if self._groups.restartable:
            self._track_step(chunks, out, active, next_reset)
        return out

    def merge(self, parts: list[dict]) -> VecChunkStep:
        """One call's replies of every worker, in worker order -> the pool's `VecChunkStep`."""
        merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k != "frames"}
        frames = {}
        for sl, p in zip(self._slices, parts):
            for i, f in p["frames"].items():
                frames[sl.start + i] = f
        # a worker steps its envs one after another, the workers side by side
        sim_wall = max(float(p["sim_seconds"].sum()) for p in parts)
        sim_cpu = max(float(p["sim_cpu_seconds"].sum()) for p in parts)
        return VecChunkStep(**merged, frames=frames, sim_wall=sim_wall, sim_cpu=sim_cpu)

    # --- workers one at a time (the collector's overlapped schedule) ------------------------
    @property
    def worker_slices(self) -> list[slice]:
        """The envs each worker owns, in worker order."""
        return list(self._slices)

    @property
    def overlappable(self) -> bool:
        """Whether its workers can be stepped one at a time (`submit_worker`, `next_result`),
        so that one simulates while another waits for its next chunks: the process pool with
        two or more workers. Ray actors step together: a replaced one replays its envs up to
        the last call that every actor finished."""
        return isinstance(self._groups, _ProcessGroups) and len(self._slices) > 1

    def submit_worker(self, g: int, chunks, lengths, active, next_reset) -> None:
        """Worker g runs chunk j `(h, action_dim)` in its j-th env (rows of its slice only;
        `next_reset` entries may be `HOLD`). The reply comes from `next_result`."""
        if not self.overlappable:
            raise EnvError("submit_worker needs the process backend with 2+ workers")
        chunks = np.asarray(chunks, dtype=np.float32)
        self._groups.submit(g, "step", (chunks, lengths, active, set(), next_reset))
        self._in_flight.append(g)

    def next_result(self) -> tuple[int, dict]:
        """The reply of a worker that has finished its call (the oldest submitted first when
        several have): `(worker, its reply)`; `merge` joins a call's replies."""
        g = self._groups.ready(self._in_flight)
        self._in_flight.remove(g)
        try:
            return g, self._groups.result(g)
        except EnvError:
            for other in self._in_flight:  # their replies would answer the next calls
                with contextlib.suppress(EnvError):
                    self._groups.result(other)
            self._in_flight.clear()
            raise

    def close(self):
        if self._closed:
            return
        self._closed = True
        groups = getattr(self, "_groups", None)  # None if the constructor failed early
        if groups is not None:
            groups.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
