"""Batched evaluation over a fixed, recorded list of goal seeds.

Each task gets `episodes_per_task` episodes with goal seeds `seed_base + k` (k = 0, 1, ...),
disjoint from demo seeds. Envs run in a `ChunkVecEnv`; the policy is queried once per chunk
for every env that needs one, in one batch.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from chunkrl.core.errors import EnvError
from chunkrl.data.episodes import EVAL_SEED_BASE
from chunkrl.envs import ChunkVecEnv, get_suite, task_env_fns
from chunkrl.experts import ScriptedPolicy
from chunkrl.policies import ChunkPolicy
from chunkrl.steering import make_executor


@dataclass
class EpisodeResult:
    task: str
    seed: int
    success: bool
    ret: float
    length: int
    queries: int
    seconds: float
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
) -> list[EpisodeResult]:
    """Roll out `policy` and return one result per episode (ordered by task, then seed).

    The first `video_episodes` episodes of each task keep their rendered frames.
    """
    suite = get_suite(env_name)
    tasks = list(suite.tasks) if tasks is None else list(tasks)
    envs_per_task = max(1, min(envs_per_task, episodes_per_task))
    kwargs = {}
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    if video_episodes > 0:
        kwargs.update(render_mode="rgb_array", width=video_size, height=video_size)
    fns = task_env_fns(env_name, tasks, envs_per_task, **kwargs)
    venv = ChunkVecEnv(fns, num_workers=num_workers, autoreset=False)
    env_obs_dim = venv.single_observation_space.shape[0]
    if policy.config.obs_dim != env_obs_dim:
        venv.close()
        raise EnvError(
            f"policy observation size {policy.config.obs_dim} does not match env {env_name} "
            f"({env_obs_dim}) — evaluate it on the env it was trained on "
            f"({policy.config.env or 'unknown'})"
        )
    n = venv.num_envs
    h, a = policy.chunk_size, policy.config.action_dim
    ex = make_executor(executor, n, h, a, **(executor_kwargs or {}))

    # env i runs episodes k = slot, slot + envs_per_task, ... of its task
    slot = np.arange(n) % envs_per_task
    next_k = slot.copy()
    current_k = np.full(n, -1)
    active = next_k < episodes_per_task
    results: list[EpisodeResult] = []
    queries = np.zeros(n, np.int64)
    t_start = np.zeros(n)

    obs = np.zeros((n, policy.config.obs_dim), np.float32)
    recording = np.zeros(n, bool)
    frames: dict[int, list] = {}

    def start(ids):
        """Begin each env's next episode, or retire the env when its list is done."""
        ids = list(ids)
        for i in ids:
            active[i] = next_k[i] < episodes_per_task
        ids = [i for i in ids if active[i]]
        if not ids:
            return
        obs[ids] = venv.reset_envs(ids, [seed_base + int(next_k[i]) for i in ids])
        for i in ids:
            current_k[i] = next_k[i]
            next_k[i] += envs_per_task
            queries[i] = 0
            t_start[i] = time.perf_counter()
            recording[i] = current_k[i] < video_episodes
            frames[i] = []
        ex.reset(ids)

    start(range(n))
    bar = tqdm(
        total=len(tasks) * episodes_per_task,
        desc=f"eval {env_name}",
        unit="ep",
        disable=not progress,
    )
    policy.eval()
    try:
        while active.any():
            ask = active & ex.needs_query()
            if ask.any():
                ids = np.nonzero(ask)[0]
                ex.update(ids, policy.predict(obs[ids], deterministic=deterministic))
                queries[ids] += 1
            plan, lengths = ex.plan()
            out = venv.step(
                plan,
                lengths=lengths,
                active=active,
                render=np.nonzero(active & recording)[0].tolist(),
            )
            ex.advance(np.where(active, out.steps, 0))
            obs[active] = out.obs[active]
            for i, fr in out.frames.items():
                frames[i].extend(fr)
            finished = np.nonzero(active & out.done)[0]
            for i in finished:
                results.append(
                    EpisodeResult(
                        task=venv.tasks[i],
                        seed=seed_base + int(current_k[i]),
                        success=bool(out.episode_success[i]),
                        ret=float(out.episode_return[i]),
                        length=int(out.episode_length[i]),
                        queries=int(queries[i]),
                        seconds=time.perf_counter() - t_start[i],
                        frames=frames[i] if recording[i] else [],
                    )
                )
                bar.update()
            start(finished)
    finally:
        bar.close()
        venv.close()
    order = {t: j for j, t in enumerate(tasks)}
    results.sort(key=lambda r: (order[r.task], r.seed))
    return results
