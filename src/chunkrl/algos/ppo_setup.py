"""Everything a PPO run is built from, checked and assembled before the loop starts: the
inputs (checkpoint, suite, demos), the actor-critic's optimiser and auxiliary losses, the
training envs, which of them run, where their episodes start, and the collector."""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from chunkrl.algos.bc import subsample_demos
from chunkrl.algos.demo_buffer import DemoBuffer
from chunkrl.algos.demo_starts import DemoStartCurriculum
from chunkrl.algos.env_scheduler import AdaptiveTasks, AllEnvs
from chunkrl.algos.goal_replay import FailedGoalReplay
from chunkrl.algos.ppo_config import PPOConfig
from chunkrl.algos.ppo_update import KLAnchor, SelfBC
from chunkrl.algos.rollout import ChunkRolloutCollector
from chunkrl.algos.starts import Chain, FreshGoals
from chunkrl.algos.training_state import adamw
from chunkrl.core import ConfigError
from chunkrl.core.io import load_tensors
from chunkrl.data import UNKNOWN_SEED, read_episodes
from chunkrl.envs import ChunkVecEnv, get_suite, task_env_fns
from chunkrl.policies import ActorCritic, load_actor_critic, load_policy

log = logging.getLogger(__name__)


@dataclass
class PPOInputs:
    ac: ActorCritic
    env_name: str
    tasks: list[str]
    expert: list
    """The expert demos of the run's tasks (for the buffer and demo starts)."""
    demos_path: Path | None

    @property
    def task_names(self) -> tuple[str, ...]:
        """Task index -> name (the suite's order), for the logs."""
        return get_suite(self.env_name).tasks

    @property
    def staged_reward(self) -> bool:
        """Whether the suite's reward has stages (ALOHA's 0-4), for the logs."""
        return get_suite(self.env_name).reward_stages > 0


@dataclass
class PPOParts:
    """The stateful parts of a run; `state`/`load_state` checkpoint all of them."""

    ac: ActorCritic
    opt: torch.optim.Optimizer
    gens: dict[str, torch.Generator]
    rng: np.random.Generator
    buffer: DemoBuffer
    aux: list
    """Auxiliary losses `ppo_update` adds (self-BC first when on, then the KL anchor)."""
    kl: KLAnchor
    venv: ChunkVecEnv
    scheduler: AdaptiveTasks | AllEnvs
    starts: Chain
    collector: ChunkRolloutCollector

    @property
    def self_bc(self) -> SelfBC | None:
        return next((a for a in self.aux if isinstance(a, SelfBC)), None)

    def state(self) -> tuple[dict, dict]:
        """(JSON meta, tensors) of everything but the model, optimiser, torch generators and
        global RNGs (the lifecycle saves those)."""
        meta = {
            "rng": self.rng.bit_generator.state,
            "scheduler": self.scheduler.state(),
            "starts": self.starts.state(),
            "collector": self.collector.state(),
        }
        return meta, {f"buffer.{n}": v for n, v in self.buffer.state_tensors().items()}

    def load_state(self, meta: dict, extra: dict) -> None:
        """The inverse of `state`, except the collector: its state (the episodes a checkpoint
        interrupted) is restored by the first rollout of the resumed run (`ppo._start_episodes`)."""
        self.rng.bit_generator.state = meta["rng"]
        self.buffer.load_state_tensors(
            {n[7:]: v for n, v in extra.items() if n.startswith("buffer.")}
        )
        self.scheduler.load_state(meta["scheduler"])
        self.starts.load_state(meta["starts"])


def build_parts(cfg: PPOConfig, inputs: PPOInputs, k: int) -> PPOParts:
    """After the run folder is set up and seeded (the order of construction is the order of
    random draws)."""
    ac = inputs.ac.train()
    opt = adamw(
        [
            {"params": ac.actor_parameters(), "lr": cfg.ppo.actor_lr},
            {"params": ac.critic_parameters(), "lr": cfg.ppo.critic_lr},
        ],
        weight_decay=0.0,
    )
    seed = cfg.run.seed
    gens = {"minibatch": torch.Generator().manual_seed(seed + 1)}
    gens["bc"] = torch.Generator().manual_seed(seed + 2)
    buffer = DemoBuffer(ac.config.obs_dim, k, ac.config.action_dim, cfg.bc.capacity)
    aux: list = []
    if cfg.bc.enabled:
        limits = None
        if cfg.bc.length_limit is not None:
            limits = {i: cfg.bc.length_limit for i in range(len(inputs.task_names))}
        buffer.add_expert(inputs.expert, limits)
        aux.append(SelfBC(buffer, cfg.bc.coef, cfg.bc.batch_size, gens["bc"]))
    # the frozen copy only where the anchor is ever on (beta = coef * decay^i)
    prior = copy.deepcopy(ac).eval().requires_grad_(False) if cfg.ppo.kl_coef > 0 else None
    kl = KLAnchor(prior, cfg.ppo.kl_coef, cfg.ppo.kl_decay)
    aux.append(kl)
    fns = _train_env_fns(cfg, inputs.env_name, inputs.tasks)
    venv = ChunkVecEnv(
        fns,
        cfg.run.num_workers,
        cfg.ppo.gamma,
        autoreset=True,
        backend=cfg.run.backend,
        ray_address=cfg.run.ray_address,
    )
    rng = np.random.default_rng(seed)
    starts = _starts(cfg, inputs.expert)
    return PPOParts(
        ac=ac,
        opt=opt,
        gens=gens,
        rng=rng,
        buffer=buffer,
        aux=aux,
        kl=kl,
        venv=venv,
        scheduler=_scheduler(cfg, venv, inputs, k),
        starts=starts,
        collector=ChunkRolloutCollector(venv, starts, rng, k),
    )


def load_inputs(cfg: PPOConfig) -> PPOInputs:
    """(actor-critic, env name, tasks, expert demos, demos path), checked before any write."""
    ac = _load_actor_critic(cfg)
    env_name = cfg.env.name or ac.config.env
    if not env_name:
        raise ConfigError(f"{cfg.init} records no env: pass --env.name")
    suite = get_suite(env_name)
    tasks = list(cfg.env.tasks) or list(suite.tasks)
    unknown = [t for t in tasks if t not in suite.tasks]
    if unknown:
        raise ConfigError(f"env.tasks {unknown} not in {env_name}; valid: {', '.join(suite.tasks)}")
    if (cfg.ppo.chunk or 0) > ac.chunk_size:
        raise ConfigError(
            f"ppo.chunk {cfg.ppo.chunk} exceeds the policy's chunk size {ac.chunk_size}"
        )
    env = task_env_fns(env_name, tasks[:1], 1)[0]()
    obs_dim = env.observation_space.shape[0]
    env.close()
    if obs_dim != ac.config.obs_dim:
        raise ConfigError(
            f"policy {cfg.init} takes {ac.config.obs_dim}-d observations but {env_name} gives "
            f"{obs_dim}-d: fine-tune it on the env it was trained for"
            + (f" ({ac.config.env})" if ac.config.env else "")
        )
    if ac.value_task_heads and len(ac.config.tasks) > 1 and not suite.multitask:
        raise ConfigError(
            f"ppo.value_task_heads: {env_name}'s observations do not end with a one-hot over "
            f"the policy's {len(ac.config.tasks)} tasks; pass --ppo.no-value-task-heads"
        )
    expert, demos_path = _load_demos(cfg, ac, tasks)
    return PPOInputs(ac, env_name, tasks, expert, demos_path)


def _load_actor_critic(cfg: PPOConfig) -> ActorCritic:
    """The init checkpoint as an actor-critic: a fine-tuned one keeps its heads, a plain
    policy gets fresh ones (seeded apart from the run's stream)."""
    ac = load_policy(cfg.init)
    settings = {"value_task_heads": cfg.ppo.value_task_heads, "trainable": cfg.ppo.trainable}
    one_task = len((ac.policy if isinstance(ac, ActorCritic) else ac).config.tasks) == 1
    if isinstance(ac, ActorCritic):
        if one_task:  # its value head as trained (per task in files before 2026-12-21)
            settings.pop("value_task_heads")
        return load_actor_critic(cfg.init, **settings)
    if one_task:  # one value output, and no one-hot in the observation to pick it by
        settings["value_task_heads"] = False
    with torch.random.fork_rng():
        torch.manual_seed(cfg.run.seed)
        return ActorCritic(ac, init_log_std=cfg.ppo.init_log_std, **settings)


def _load_demos(cfg: PPOConfig, ac: ActorCritic, tasks: list[str]) -> tuple[list, Path | None]:
    """The expert demos for the buffer and demo starts: by default the ones the BC policy
    saw (the dataset and per-task count its checkpoint records)."""
    recorded = load_tensors(cfg.init)[1].get("extra", {})
    demos_path = cfg.bc.demos or recorded.get("dataset")
    # files written before the record was absolute hold "None" where a run had no demos
    demos_path = Path(demos_path) if demos_path not in (None, "", "None") else None
    max_demos = cfg.bc.max_demos_per_task
    if max_demos is None and cfg.bc.demos is None:
        max_demos = recorded.get("max_demos_per_task")
    if not (cfg.bc.enabled or cfg.starts.demo_starts > 0):
        return [], demos_path
    if demos_path is None:
        raise ConfigError(
            "self-BC and demo starts need --bc.demos (the checkpoint records no dataset)"
        )
    if cfg.bc.demos is None and not demos_path.exists():
        raise ConfigError(
            f"the demos {cfg.init} was trained on ({demos_path}, recorded in it) are not there; "
            "pass --bc.demos"
        )
    episodes = read_episodes(demos_path)[0]
    expert = subsample_demos([e for e in episodes if e.task in tasks], max_demos)
    missing = sorted(set(tasks) - {e.task for e in expert})
    if missing:
        raise ConfigError(f"dataset {demos_path} has no demos of {', '.join(missing)}")
    if expert[0].obs.shape[1] != ac.config.obs_dim:
        raise ConfigError(
            f"dataset {demos_path} has {expert[0].obs.shape[1]}-d observations, the policy "
            f"takes {ac.config.obs_dim}-d"
        )
    size = sum(e.length for e in expert)
    if cfg.bc.enabled and size > cfg.bc.capacity:
        raise ConfigError(f"bc.capacity {cfg.bc.capacity} is below the {size} expert samples")
    return expert, demos_path


def train_episode_steps(cfg: PPOConfig, env_name: str) -> int:
    """A training episode's limit: `env.episode_steps`, at most the suite's own."""
    return min(cfg.env.episode_steps, get_suite(env_name).max_episode_steps)


def eval_episode_steps(cfg: PPOConfig, env_name: str) -> int:
    """An evaluation episode's limit: `eval.max_episode_steps`, or the suite's own."""
    return cfg.eval.max_episode_steps or get_suite(env_name).max_episode_steps


def _train_env_fns(cfg: PPOConfig, env_name: str, tasks: list[str]) -> list:
    """Factories of the training envs. Uniform: `envs_per_task` per task, task by task.
    Adaptive: a pool of `max_envs_per_task` per task, copy by copy (task 0 … T-1, then again),
    so that each worker's contiguous share of the envs holds copies of every task."""
    e = cfg.env
    adaptive = e.task_sampling == "adaptive"
    per_task = e.max_envs_per_task if adaptive else e.envs_per_task
    fns = task_env_fns(
        env_name,
        tasks,
        per_task,
        max_episode_steps=train_episode_steps(cfg, env_name),
        reward_mode=e.reward.mode,
        reward_scale=e.reward.scale,
        success_bonus=e.reward.success_bonus,
    )
    if adaptive:
        fns = [fns[t * per_task + j] for j in range(per_task) for t in range(len(tasks))]
    return fns


def _scheduler(cfg: PPOConfig, venv: ChunkVecEnv, inputs: PPOInputs, k: int):
    e = cfg.env
    if e.task_sampling == "uniform":
        return AllEnvs(venv.num_envs)
    period = cfg.ppo.rollout_chunks * k * e.reschedule_every
    limit = train_episode_steps(cfg, inputs.env_name)
    if period < limit:
        log.warning(
            "re-divisions every %d steps per env cut episodes shorter than the %d-step limit: "
            "raise --env.reschedule-every or --ppo.rollout-chunks",
            period,
            limit,
        )
    workers = np.array([venv.worker_of(i) for i in range(venv.num_envs)])
    return AdaptiveTasks(
        venv.task_indices,
        workers,
        e.envs_per_task * len(inputs.tasks),
        e.task_floor,
        e.reschedule_every,
    )


def _starts(cfg: PPOConfig, expert: list) -> Chain:
    """Demo starts (if on), then failed-goal replay (if on), else fresh goals."""
    sources: list = []
    if cfg.starts.demo_starts:
        by_task: dict[int, list] = {}
        if any(e.seed == UNKNOWN_SEED for e in expert):
            raise ConfigError(
                "starts.demo_starts: the demos come from a dataset without env seeds (a "
                "LeRobot dataset from elsewhere), so their starts cannot be replayed; "
                "pass --starts.demo-starts 0"
            )
        for e in expert:
            ran = e.actions if e.executed_actions is None else e.executed_actions
            by_task.setdefault(e.task_index, []).append((e.seed, ran))
        sources.append(
            DemoStartCurriculum(
                cfg.starts.demo_starts, by_task, stride=cfg.starts.demo_start_stride
            )
        )
    if cfg.starts.goal_replay:
        sources.append(FailedGoalReplay(cfg.starts.goal_replay))
    return Chain([*sources, FreshGoals()])
