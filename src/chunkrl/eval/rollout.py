"""Batched evaluation over a fixed, recorded list of goal seeds.

Each task gets `episodes_per_task` episodes with goal seeds `seed_base + k` (k = 0, 1, ...),
disjoint from demo seeds. Envs run in a `ChunkVecEnv`; the policy is queried once per chunk
for every env that needs one, in one batch.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from chunkrl.core.errors import EnvError, NonFiniteError
from chunkrl.core.progress import ProgressBar
from chunkrl.core.seeding import EVAL_SEED_BASE, torch_threads
from chunkrl.envs import ChunkVecEnv, get_suite, task_env_fns
from chunkrl.experts import ScriptedPolicy
from chunkrl.policies import ChunkPolicy
from chunkrl.steering import make_executor
from chunkrl.steering.executors import NORMALISED_EXECUTORS


@dataclass
class EpisodeResult:
    task: str
    seed: int
    success: bool
    ret: float
    length: int
    queries: int
    seconds: float
    """Wall-clock of the episode: its env's equal share of each round of the evaluation loop
    (a batched query and a vector step) it ran in, so the episodes' seconds add up to the
    evaluation's (resets aside) and `ms_per_step` is its wall-clock per env step, however many
    envs run side by side."""
    max_stage: int = 0
    """Highest reward stage reached (staged suites: ALOHA's 0-4; 0 elsewhere)."""
    score: float = 0.0
    """The episode's highest `info["score"]` (Push-T's metric; else success as 0/1)."""
    evaluations: float = 0.0
    """Network evaluations spent on this episode (one per sample row per forward pass;
    diffusion: x denoising steps, x2 with self-guidance), where the policy counts them."""
    policy_seconds: float = 0.0
    """Wall-clock of the policy calls, this env's share of each batched call."""
    physics_error: bool = False
    """The simulator diverged and the env cut the episode off (ALOHA): a failure, flagged."""
    staged: bool = False
    """The suite pays reward stages (ALOHA): its stages are reported even where every episode
    stays at stage 0."""
    frames: list = field(default_factory=list, repr=False)


def evaluate(
    policy: ChunkPolicy | ScriptedPolicy,
    env_name: str,
    episodes_per_task: int = 50,
    tasks: list[str] | None = None,
    executor: str = "open_loop",
    executor_kwargs: dict | None = None,
    envs_per_task: int = 1,
    num_workers: int = 2,
    seed_base: int = EVAL_SEED_BASE,
    max_episode_steps: int | None = None,
    video_episodes: int = 0,
    video_size: int = 224,
    deterministic: bool = True,
    progress: bool = True,
    perturb: float = 0.0,
    chunk_source=None,
    backend: str = "process",
    ray_address: str | None = None,
    venv: ChunkVecEnv | None = None,
) -> list[EpisodeResult]:
    """Roll out `policy` and return one result per episode (ordered by task, then seed).

    The first `video_episodes` episodes of each task keep their rendered frames. `perturb`
    pushes each env's object every step (envs/wrappers.py `Perturbation`). `chunk_source`
    replaces `policy.predict` as the source of chunks: `chunk_source(obs, env_ids,
    executor)` (BID, steering/bid.py). A policy with `reseed` is reseeded with `seed_base` (a
    `chunk_source` with `reseed` instead: it reseeds what it samples from).
    `backend`, `ray_address`: where the env workers run (`ChunkVecEnv`). `venv`: envs made
    by `eval_venv` for the same tasks, left open for the next evaluation (a trainer that
    evaluates often saves building them each time); then the envs, not the arguments, decide
    envs per task, step limit, perturbation, rendering and workers.
    """
    tasks = list(get_suite(env_name).tasks) if tasks is None else list(tasks)
    owned = venv is None
    if owned:
        envs_per_task = max(1, min(envs_per_task, episodes_per_task))
        venv = eval_venv(
            policy,
            env_name,
            tasks,
            envs_per_task,
            num_workers,
            max_episode_steps,
            perturb,
            video_episodes,
            video_size,
            backend,
            ray_address,
        )
    else:
        envs_per_task = _envs_per_task(venv, tasks)
    try:
        _check_obs_size(policy, venv, env_name)
        ex = _executor(policy, executor, executor_kwargs, venv.num_envs)
        book = _Episodes(venv, ex, envs_per_task, episodes_per_task, seed_base, video_episodes)
        book.staged = _staged(env_name)
        chunk_source, counter = _seeded_source(policy, chunk_source, seed_base, deterministic)
        bar = ProgressBar(
            total=len(tasks) * episodes_per_task,
            desc=f"eval {env_name}",
            unit="ep",
            disable=not progress,
        )
        policy.eval()
        # one thread, as inside a training run: the same episodes whoever calls (an ACT
        # evaluated on two threads moves about one episode in 50)
        with torch_threads(1):
            results = _run_episodes(venv, ex, book, chunk_source, counter, bar)
    finally:
        if owned:
            venv.close()
    order = {t: j for j, t in enumerate(tasks)}
    results.sort(key=lambda r: (order[r.task], r.seed))
    return results


def _seeded_source(policy, chunk_source, seed_base: int, deterministic: bool):
    """(where chunks come from, what counts their network evaluations), reseeded with
    `seed_base`: a `chunk_source` with `reseed` (BID: the policy and its weak one), else the
    policy."""
    if hasattr(chunk_source, "reseed"):
        chunk_source.reseed(seed_base)
    elif hasattr(policy, "reseed"):
        policy.reseed(seed_base)
    counter = chunk_source if hasattr(chunk_source, "evaluations") else policy
    if chunk_source is None:

        def chunk_source(obs, ids, ex):
            return policy.predict(obs, deterministic=deterministic)

    return chunk_source, counter


def _run_episodes(venv, ex, book, chunk_source, counter, bar) -> list[EpisodeResult]:
    """Query chunks for the envs that need one (one batched call), step every active env,
    start each finished env's next episode, until every env has retired."""
    results: list[EpisodeResult] = []
    while book.active.any():
        t_round, running = time.perf_counter(), np.nonzero(book.active)[0]
        ask = book.active & ex.needs_query()
        if ask.any():
            ids = np.nonzero(ask)[0]
            before, t0 = getattr(counter, "evaluations", 0), time.perf_counter()
            chunks = chunk_source(book.obs[ids], ids, ex)
            ex.update(ids, chunks)
            spent = getattr(counter, "evaluations", 0) - before
            book.charge(ids, time.perf_counter() - t0, spent)
            if not np.isfinite(chunks).all():  # would reach the simulator as NaN actions
                raise NonFiniteError(
                    "evaluation: the policy's actions are not finite (NaN/inf); check the "
                    "checkpoint and the steering settings"
                )
        plan, lengths = ex.plan()
        render = np.nonzero(book.active & book.recording)[0].tolist()
        out = venv.step(plan, lengths=lengths, active=book.active, render=render)
        finished = book.advance(out)
        book.wall_seconds[running] += (time.perf_counter() - t_round) / len(running)
        results += [book.result(i, out) for i in finished]
        bar.update(len(finished))
        book.start(finished)
    bar.close()
    return results


def eval_venv(
    policy,
    env_name: str,
    tasks: list[str],
    envs_per_task: int = 1,
    num_workers: int = 2,
    max_episode_steps: int | None = None,
    perturb: float = 0.0,
    video_episodes: int = 0,
    video_size: int = 224,
    backend: str = "process",
    ray_address: str | None = None,
) -> ChunkVecEnv:
    """The envs `evaluate` runs `policy` on: `envs_per_task` per task, grouped by task, reset
    by the evaluation itself (no autoreset)."""
    kwargs = _env_kwargs(policy, max_episode_steps, perturb, video_episodes, video_size)
    return ChunkVecEnv(
        task_env_fns(env_name, tasks, envs_per_task, **kwargs),
        num_workers=num_workers,
        autoreset=False,
        backend=backend,
        ray_address=ray_address,
    )


def _envs_per_task(venv: ChunkVecEnv, tasks: list[str]) -> int:
    """A caller's eval envs must be `eval_venv`'s layout for `tasks`."""
    per = venv.num_envs // max(len(tasks), 1)
    if per < 1 or list(venv.tasks) != [t for t in tasks for _ in range(per)]:
        raise EnvError(
            f"evaluation envs run tasks {sorted(set(venv.tasks))} in another layout than "
            f"eval_venv gives for {tasks}"
        )
    return per


def _env_kwargs(policy, max_episode_steps, perturb, video_episodes, video_size) -> dict:
    """Task-env keywords: step limit, perturbation, the policy's observation history,
    rendering for videos."""
    kwargs = {}
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    if perturb:
        kwargs["perturb"] = perturb
    frames = getattr(policy.config, "obs_frames", 1)
    if frames != 1:
        kwargs["obs_frames"] = frames
    if video_episodes > 0:
        kwargs.update(render_mode="rgb_array", width=video_size, height=video_size)
    return kwargs


def _executor(policy, name: str, kwargs: dict | None, num_envs: int):
    """The executor; those that compare actions get the policy's action statistics."""
    kwargs = dict(kwargs or {})
    if name in NORMALISED_EXECUTORS and hasattr(policy, "normalizer"):
        kwargs.setdefault("action_mean", policy.normalizer.act_mean.numpy())
        kwargs.setdefault("action_std", policy.normalizer.act_std.numpy())
    return make_executor(name, num_envs, policy.chunk_size, policy.config.action_dim, **kwargs)


def _check_obs_size(policy, venv: ChunkVecEnv, env_name: str) -> None:
    env_obs_dim = venv.single_observation_space.shape[0]
    if policy.config.obs_dim != env_obs_dim:
        raise EnvError(
            f"policy observation size {policy.config.obs_dim} does not match env {env_name} "
            f"({env_obs_dim}) — evaluate it on the env it was trained on "
            f"({policy.config.env or 'unknown'})"
        )


def _staged(env_name: str) -> bool:
    """Whether the suite pays reward stages (False for envs no suite names: a `venv` of the
    caller's own)."""
    try:
        return get_suite(env_name).reward_stages > 0
    except EnvError:
        return False


class _Episodes:
    """Which episode each env runs: env i runs episodes k = slot, slot + envs_per_task, ...
    of its task (goal seed `seed_base + k`), and retires when its list is done."""

    def __init__(self, venv, executor, envs_per_task, episodes_per_task, seed_base, video):
        n = venv.num_envs
        self.venv, self.ex, self.step_k, self.total = (
            venv,
            executor,
            envs_per_task,
            episodes_per_task,
        )
        self.seed_base, self.video, self.staged = seed_base, video, False
        self.next_k = np.arange(n) % envs_per_task
        self.current_k = np.full(n, -1)
        self.active = self.next_k < episodes_per_task
        self.queries = np.zeros(n, np.int64)
        self.evaluations = np.zeros(n)
        self.policy_seconds = np.zeros(n)
        self.wall_seconds = np.zeros(n)
        self.obs = np.zeros((n, venv.single_observation_space.shape[0]), np.float32)
        self.recording = np.zeros(n, bool)
        self.frames: dict[int, list] = {}
        self.start(range(n))

    def start(self, ids) -> None:
        """Begin each env's next episode, or retire the env when its list is done."""
        ids = list(ids)
        for i in ids:
            self.active[i] = self.next_k[i] < self.total
        ids = [i for i in ids if self.active[i]]
        if not ids:
            return
        self.obs[ids] = self.venv.reset_envs(
            ids, [self.seed_base + int(self.next_k[i]) for i in ids]
        )
        for i in ids:
            self.current_k[i] = self.next_k[i]
            self.next_k[i] += self.step_k
            self.queries[i] = self.evaluations[i] = self.policy_seconds[i] = 0
            self.wall_seconds[i] = 0
            self.recording[i] = self.current_k[i] < self.video
            self.frames[i] = []
        self.ex.reset(ids)

    def charge(self, ids: np.ndarray, seconds: float, evaluations: float) -> None:
        """One policy call for `ids`: each gets a query and an equal share of its cost."""
        self.queries[ids] += 1
        self.policy_seconds[ids] += seconds / len(ids)
        self.evaluations[ids] += evaluations / len(ids)

    def advance(self, out) -> np.ndarray:
        """Fold in a vector step; the envs whose episode just ended."""
        self.ex.advance(np.where(self.active, out.steps, 0))
        self.obs[self.active] = out.obs[self.active]
        for i, fr in out.frames.items():
            self.frames[i].extend(fr)
        return np.nonzero(self.active & out.done)[0]

    def result(self, i: int, out) -> EpisodeResult:
        return EpisodeResult(
            task=self.venv.tasks[i],
            seed=self.seed_base + int(self.current_k[i]),
            success=bool(out.episode_success[i]),
            ret=float(out.episode_return[i]),
            length=int(out.episode_length[i]),
            queries=int(self.queries[i]),
            seconds=float(self.wall_seconds[i]),
            max_stage=int(out.episode_max_stage[i]),
            score=float(out.episode_score[i]),
            evaluations=float(self.evaluations[i]),
            policy_seconds=float(self.policy_seconds[i]),
            physics_error=bool(out.episode_physics_error[i]),
            staged=self.staged,
            frames=self.frames[i] if self.recording[i] else [],
        )
