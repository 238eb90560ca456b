"""Chunked PPO with self behaviour cloning (seed 000, SPEC §1-2), top to bottom.

One decision = one chunk: the policy samples `k` actions (k = h: chunk level, k = 1: action
level — the same code), the vector env runs them, and the transition is
`(o_t, chunk, R_t = sum gamma^i r, steps run, o_{t+k}, terminated, truncated)`.

    loss = beta_t * (L_clip - c_ent * H) + c_v * L_value + c_bc * L_BC + beta_KL * KL(pi || pi_0)

with `beta_t = tanh(env_steps / T_warmup)`. The critic is trained at full weight from the
start (warm-up only holds back the policy-gradient term), `L_BC = -log pi(chunk | o)` on
minibatches from the self-updating demo buffer, and the KL anchor to a frozen copy of the
initial policy decays by `kl_decay` each iteration. After the PPO epochs, `bc_extra_steps`
BC-only updates fit the growing buffer (the env, not the update, is the bottleneck). An admitted
agent episode enters the buffer as a window at every step (`buffer_windows="steps"`, like the
expert demos) or as the chunks it executed (`"chunks"`, one sample per decision).
With `task_sampling="adaptive"` the envs that run are re-chosen at every episode boundary from a
larger pool, so that tasks that fail more get more of them (algos/task_sampling.py). With
`goal_replay > 0` the run picks every training episode's goal itself — fresh, or a goal the task
failed earlier (algos/goal_replay.py) — and hands it to the worker ahead of the auto-reset;
with `demo_starts > 0` some goals come with a demo's first actions, which the worker replays
after the reset (a start late in a demo, algos/demo_starts.py); such episodes teach the
curriculum, the policy and the buffer, but not the task sampler, the goal replay or the
training-success scalars.

Resume is exact: checkpoints are written at *episode boundaries* — every
`checkpoint_every` iterations all envs start fresh episodes with goal seeds drawn from the
run's generator, in a straight run and a resumed run alike.
"""

from __future__ import annotations

import copy
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tqdm import tqdm

from chunkrl.algos.advantages import chunk_gae, explained_variance, td_targets
from chunkrl.algos.bc import subsample_demos
from chunkrl.algos.demo_buffer import DemoBuffer
from chunkrl.algos.demo_starts import DemoStartCurriculum
from chunkrl.algos.goal_replay import FailedGoalReplay
from chunkrl.algos.run_dir import start_run
from chunkrl.algos.schedules import decayed, linear, ppo_weight
from chunkrl.algos.task_sampling import TaskAllocator
from chunkrl.algos.training_state import latest_state, load_training_state, save_training_state
from chunkrl.core import (
    EVAL_SEED_BASE,
    ConfigError,
    atomic_write_json,
    rng_state,
    seed_everything,
    set_rng_state,
)
from chunkrl.core.validation import require_at_least, require_positive
from chunkrl.data import read_episodes
from chunkrl.data.windows import chunk_indices
from chunkrl.envs import ChunkVecEnv, get_suite, task_env_fns
from chunkrl.eval import evaluate, write_report
from chunkrl.eval.report import summarize_results
from chunkrl.policies import GaussianChunkHead, load_policy, load_tensors, save_policy

log = logging.getLogger(__name__)


@dataclass
class PPOConfig:
    """`chunkrl finetune`: chunk- or action-level PPO with an optional self-BC term."""

    init: Path = Path("runs/bc/policy.safetensors")
    """BC checkpoint to start from (also the frozen KL prior)."""
    demos: Path | None = None
    """Expert demos for the BC buffer (default: the dataset recorded in the checkpoint)."""
    max_demos_per_task: int | None = None
    """First N demos per task (default: what the BC checkpoint recorded, when --demos is unset)."""
    env: str | None = None
    """Env to fine-tune on (default: the checkpoint's)."""
    tasks: tuple[str, ...] = ()
    """Train and evaluate on these tasks of the suite only (default: all)."""
    run_dir: Path = Path("runs/ppo")
    chunk: int | None = None
    """k: actions executed and scored per decision (default the policy's h; 1 = action level)."""
    steps: int = 500_000
    """Total env steps."""
    envs_per_task: int = 4
    """Active envs per task (uniform sampling) or on average (adaptive)."""
    task_sampling: Literal["uniform", "adaptive"] = "uniform"
    """adaptive: at each episode boundary give the active envs to the tasks in proportion to
    their training failure rate (algos/task_sampling.py); uniform: `envs_per_task` each."""
    max_envs_per_task: int = 8
    """adaptive: envs built per task (the pool the active envs are drawn from)."""
    task_floor: float = 0.05
    """adaptive: a task's weight is max(1 - its training success, this)."""
    goal_replay: float = 0.0
    """Probability that a training episode replays a goal its task failed earlier in training
    instead of a fresh one (algos/goal_replay.py; 0: fresh goals only, as before)."""
    goal_replay_tries: int = 3
    """A replayed goal is given up after this many failed replays."""
    goal_replay_solves: int = 1
    """A replayed goal leaves the store after this many successes (> 1: a goal solved once by
    the luck of the exploration noise is trained on again)."""
    demo_starts: float = 0.0
    """Probability that a training episode starts late in one of its task's expert demos
    (replaying the demo's first actions on its goal) instead of at a reset, with a backward
    curriculum per task (algos/demo_starts.py; 0: off)."""
    demo_start_stride: int = 10
    """Steps before the demo's end of the first demo starts, and how far each move of the
    curriculum takes them back (after half of the last 10 starts succeed)."""
    num_workers: int = 2
    rollout_chunks: int = 16
    """Decisions per env per iteration."""
    epochs: int = 4
    minibatch_size: int = 128
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    anneal_lr: bool = False
    """Decay both learning rates linearly to 0 over `steps` (CleanRL's `anneal_lr`), so the
    policy stops drifting at the end of the run: with adaptive task sampling a task that is
    solved gets few envs, and shared-weight updates for the others can undo it late."""
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    value_clip: float | None = 0.2
    """Clip range of the value loss (None: unclipped)."""
    value_target: Literal["gae", "td"] = "gae"
    """Critic target: GAE lambda-return, or the paper's one-chunk TD target."""
    advantage_norm: Literal["minibatch", "task"] = "minibatch"
    """minibatch: normalise advantages over each minibatch (standard PPO). task: normalise
    them within each task over the whole rollout batch, so every task's policy gradient has
    the same scale whatever its reward scale, horizon or number of envs (multi-task PPO)."""
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    target_kl: float | None = None
    """Stop an iteration's epochs early once approx-KL exceeds this."""
    self_bc: bool = True
    """Add the BC term on the demo buffer."""
    grow_buffer: bool = True
    """Admit the agent's own successful, short-enough episodes (False: fixed expert demos)."""
    bc_coef: float = 1.0
    bc_batch_size: int = 256
    bc_task_balance: bool = False
    """Draw BC minibatches task-balanced (a uniform task, then a uniform window of it) instead
    of uniform over windows, where tasks with long episodes dominate."""
    bc_extra_steps: int = 20
    """BC-only gradient steps per iteration after the PPO epochs (fresh buffer minibatches):
    the env is the bottleneck and the growing buffer needs more updates than PPO's."""
    buffer_capacity: int = 600_000
    length_limit: int | None = None
    """Admission limit on episode length (default: each task's longest expert demo)."""
    buffer_windows: Literal["chunks", "steps"] = "steps"
    """How an admitted agent episode enters the buffer: the chunks as executed (one sample per
    decision), or a window at every step of it, like the expert demos (k times the samples)."""
    admit_quantile: float | None = None
    """Also require an agent episode to be no longer than this quantile of the lengths of the
    task's episodes already in the buffer (e.g. 0.5: faster than the median), so the buffer
    drifts toward faster successes (None: the fixed limit only)."""
    warmup_steps: float = 40_000
    """T_warmup of beta_t = tanh(t / T_warmup), t in env steps (0: beta = 1)."""
    kl_coef: float = 0.0
    """beta_KL of the anchor to the initial policy (0: off)."""
    kl_decay: float = 1.0
    """beta_KL is multiplied by this after every iteration."""
    task_heads: bool = False
    """Give the actor one output layer per task, each starting as a copy of the checkpoint's
    shared one (the policy acts as before; RL then adapts each task's layer on its own)."""
    value_task_heads: bool = False
    """Give the value head one output layer per task (rebuilt fresh when the checkpoint has
    none: BC never trains it), so each task's returns get their own."""
    init_log_std: float | None = None
    """Reset the Gaussian head's log-std before training (None: keep the checkpoint's)."""
    final_log_std: float | None = None
    """Anneal the log-std linearly from its start to this value over `steps` (set before each
    rollout, not trained) so the sampled policy PPO improves approaches the deterministic
    one that is evaluated (None: learned by the PPO and BC losses)."""
    reward_mode: Literal["sparse", "dense", "progress"] = "sparse"
    """sparse: 1 at success (episodes end there); dense: MetaWorld's shaped reward; progress:
    its change, `γ·d_t − d_{t−1}` with this config's γ (potential-based shaping: pays for
    getting closer, not for lingering close; see MetaWorldEnv)."""
    reward_scale: float = 1.0
    """Multiplies every reward (dense MetaWorld rewards are 0-10 per step)."""
    success_bonus: float = 0.0
    """Added on the success step, after scaling (see MetaWorldEnv)."""
    step_penalty: float = 0.0
    """Subtracted from every training step's reward, after scaling: a price on time, so faster
    successes are worth more (see MetaWorldEnv)."""
    train_terminate_on_success: bool = True
    """False: training episodes go on after the first success to the training limit, and the
    sparse reward pays every step spent succeeding, so the agent learns to get well inside the
    success region instead of grazing its edge (evaluation still ends at the first success);
    episode lengths and buffer admission use the first success, and admitted episodes enter
    the buffer up to it. Needs `buffer_windows=steps`."""
    max_episode_steps: int = 500
    """Episode limit for evaluation (and training unless --train-episode-steps is set)."""
    train_episode_steps: int | None = None
    """Shorter limit for training episodes (truncation bootstraps from V): a stuck episode
    stops costing env steps, so hard tasks get more attempts from fresh starts."""
    eval_every: int = 100_000
    """Evaluate every N env steps (0: only at the end)."""
    eval_episodes: int = 10
    final_eval_episodes: int = 50
    checkpoint_every: int = 10
    """Iterations between checkpoints (= episode boundaries, see module doc)."""
    seed: int = 0
    num_threads: int = 1
    resume: bool = False
    overwrite: bool = False
    halt_at: int | None = None
    """Stop after this iteration's checkpoint, as if killed (preemptible jobs, tests)."""
    progress: bool = True

    @property
    def train_limit(self) -> int:
        """Episode limit of the training envs."""
        return self.train_episode_steps or self.max_episode_steps

    def validate(self) -> None:
        require_at_least(
            self,
            (
                "steps",
                "envs_per_task",
                "rollout_chunks",
                "epochs",
                "minibatch_size",
                "bc_batch_size",
                "checkpoint_every",
                "num_threads",
                "max_episode_steps",
            ),
        )
        require_at_least(self, ("bc_extra_steps", "step_penalty"), minimum=0)
        if self.train_episode_steps is not None:
            require_at_least(self, ("train_episode_steps",))
        if self.admit_quantile is not None and not 0 < self.admit_quantile <= 1:
            raise ConfigError(f"admit_quantile must be in (0, 1], got {self.admit_quantile}")
        require_positive(self, ("actor_lr", "critic_lr", "clip"))
        require_at_least(self, ("eval_every", "eval_episodes", "final_eval_episodes"), minimum=0)
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ConfigError("gamma must be in (0, 1] and gae_lambda in [0, 1]")
        if self.chunk is not None:
            require_at_least(self, ("chunk",))
        if not self.train_terminate_on_success and self.buffer_windows != "steps":
            raise ConfigError("train_terminate_on_success=False needs buffer_windows='steps'")
        if self.advantage_norm not in ("minibatch", "task"):
            raise ConfigError(
                f"advantage_norm must be 'minibatch' or 'task', got {self.advantage_norm!r}"
            )
        if self.task_sampling not in ("uniform", "adaptive"):
            raise ConfigError(
                f"task_sampling must be 'uniform' or 'adaptive', got {self.task_sampling!r}"
            )
        if self.task_sampling == "adaptive":
            if self.max_envs_per_task < self.envs_per_task:
                raise ConfigError(
                    f"max_envs_per_task ({self.max_envs_per_task}) must be >= envs_per_task "
                    f"({self.envs_per_task})"
                )
            require_positive(self, ("task_floor",))
        if not 0 <= self.goal_replay <= 1:
            raise ConfigError(f"goal_replay must be in [0, 1], got {self.goal_replay}")
        require_at_least(self, ("goal_replay_tries", "goal_replay_solves", "demo_start_stride"))
        if not 0 <= self.demo_starts <= 1:
            raise ConfigError(f"demo_starts must be in [0, 1], got {self.demo_starts}")


def finetune(cfg: PPOConfig) -> dict:
    cfg.validate()
    # ---- inputs first, so a bad input writes nothing --------------------------------------
    policy = load_policy(cfg.init)
    if cfg.task_heads or cfg.value_task_heads:
        with torch.random.fork_rng():  # the new heads' init, seeded, before seed_everything
            torch.manual_seed(cfg.seed)
            # ConfigError without a task one-hot
            policy = policy.with_task_heads(actor=cfg.task_heads, value=cfg.value_task_heads)
    env_name = cfg.env or policy.config.env
    suite = get_suite(env_name)
    tasks = list(cfg.tasks) or list(suite.tasks)
    unknown = [t for t in tasks if t not in suite.tasks]
    if unknown:
        raise ConfigError(f"tasks {unknown} not in {env_name}; valid: {', '.join(suite.tasks)}")
    h = policy.chunk_size
    k = cfg.chunk or h
    if k > h:
        raise ConfigError(f"chunk {k} exceeds the policy's chunk size {h}")
    recorded = _training_data_of(cfg.init)
    demos_path = cfg.demos or recorded.get("dataset")
    demos_path = Path(demos_path) if demos_path else None
    # default: the same demos the BC policy saw (e.g. the first 10 per task of a bigger file)
    max_demos = cfg.max_demos_per_task
    if max_demos is None and cfg.demos is None:
        max_demos = recorded.get("max_demos_per_task")
    if cfg.self_bc and demos_path is None:
        raise ConfigError("self_bc needs --demos (the checkpoint records no dataset)")
    expert = []
    if cfg.demo_starts and demos_path is None:
        raise ConfigError("demo_starts needs --demos (the checkpoint records no dataset)")
    if cfg.self_bc or cfg.demo_starts:
        expert, _ = read_episodes(demos_path)
        expert = subsample_demos([e for e in expert if e.task in tasks], max_demos)
    start_run(cfg)
    torch.set_num_threads(cfg.num_threads)
    seed_everything(cfg.seed)
    np_rng = np.random.default_rng(cfg.seed)

    # ---- model, prior, optimiser, buffer ----------------------------------------------------
    policy.train()
    if cfg.init_log_std is not None:
        with torch.no_grad():
            policy.gaussian.log_std.fill_(cfg.init_log_std)
    prior = copy.deepcopy(policy).eval().requires_grad_(False)
    if cfg.final_log_std is not None:
        policy.gaussian.log_std.requires_grad_(False)  # follows the schedule instead
    actor_params = [p for n, p in policy.named_parameters() if not n.startswith("value_head")]
    opt = torch.optim.AdamW(
        [
            {"params": actor_params, "lr": cfg.actor_lr},
            {"params": policy.value_head.parameters(), "lr": cfg.critic_lr},
        ],
        weight_decay=0.0,
    )
    mb_gen = torch.Generator().manual_seed(cfg.seed + 1)
    bc_gen = torch.Generator().manual_seed(cfg.seed + 2)
    buffer = DemoBuffer(
        policy.config.obs_dim,
        k,
        policy.config.action_dim,
        cfg.buffer_capacity,
        admit_quantile=cfg.admit_quantile,
    )
    if cfg.self_bc:
        limits = None
        if cfg.length_limit is not None:
            limits = {i: cfg.length_limit for i in range(len(suite.tasks))}
        buffer.add_expert(expert, limits)

    iteration, env_steps, history = 0, 0, []
    if cfg.resume:
        meta, extra = load_training_state(
            latest_state(cfg.run_dir),
            {"policy": policy},
            {"opt": opt},
            {"minibatch": mb_gen, "bc": bc_gen},
        )
        iteration, env_steps, history = meta["iteration"], meta["env_steps"], meta["history"]
        set_rng_state(meta["rng"], np_rng)
        buffer.load_state_tensors(
            {k_[7:]: v for k_, v in extra.items() if k_.startswith("buffer.")}
        )
        log.info("resumed at iteration %d (%d env steps)", iteration, env_steps)

    from torch.utils.tensorboard import SummaryWriter

    tb = SummaryWriter(str(cfg.run_dir / "tb"), purge_step=env_steps or None)
    fns = train_env_fns(cfg, env_name, tasks)
    venv = ChunkVecEnv(fns, num_workers=cfg.num_workers, gamma=cfg.gamma, autoreset=True)
    n_envs, T, A = cfg.envs_per_task * len(tasks), cfg.rollout_chunks, policy.config.action_dim
    # the envs that run until the next episode boundary (all of them unless adaptive)
    active = np.arange(venv.num_envs)
    allocator = None
    if cfg.task_sampling == "adaptive":
        allocator = TaskAllocator(
            venv.task_indices,
            np.array([venv.worker_of(i) for i in range(venv.num_envs)]),
            n_envs,
            floor=cfg.task_floor,
        )
        if cfg.resume:
            allocator.load_state(meta["task_sampler"])  # same config: start_run checked it
    replay = None
    if cfg.goal_replay:
        replay = FailedGoalReplay(
            cfg.goal_replay, cfg.goal_replay_tries, solves=cfg.goal_replay_solves
        )
    if replay is not None and cfg.resume:
        replay.load_state(meta["goal_replay"])
    starts = None
    if cfg.demo_starts:
        by_task: dict[int, list] = {}
        for e in expert:
            ran = e.actions if e.executed_actions is None else e.executed_actions
            by_task.setdefault(e.task_index, []).append((e.seed, ran))
        starts = DemoStartCurriculum(cfg.demo_starts, by_task, stride=cfg.demo_start_stride)
        if cfg.resume:
            starts.load_state(meta["demo_starts"])
    # the run picks every episode's goal itself (else each env draws its own)
    own_goals = replay is not None or starts is not None

    def pick_goal(task: int) -> tuple[int, bool, np.ndarray | None]:
        """(goal seed, replayed?, demo actions to replay first or None)."""
        if starts is not None:
            start = starts.next_start(task, np_rng)
            if start is not None:
                return start[0], False, start[1]
        if replay is not None:
            return (*replay.next_goal(task, np_rng, EVAL_SEED_BASE), None)
        return int(np_rng.integers(EVAL_SEED_BASE)), False, None

    if T * k * cfg.checkpoint_every < cfg.train_limit:
        log.warning(
            "episode boundaries every %d steps per env cut episodes shorter than the %d-step "
            "limit: raise --checkpoint-every or --rollout-chunks",
            T * k * cfg.checkpoint_every,
            cfg.train_limit,
        )
    raw_sps, probe_sps = _throughput_probe(venv, policy, k)
    sim_time_ratios: list[float] = []  # per iteration, this process (median in the result)
    log.info(
        "raw simulator %.0f env steps/s, with the policy in the loop %.0f (ratio %.2f; "
        "%d envs, %d workers, %d-step chunks)",
        raw_sps,
        probe_sps,
        probe_sps / raw_sps,
        n_envs,
        cfg.num_workers,
        k,
    )

    def checkpoint():
        extra = {f"buffer.{k_}": v for k_, v in buffer.state_tensors().items()}
        save_training_state(
            cfg.run_dir / "checkpoints" / "last_state.safetensors",
            {"policy": policy},
            {"opt": opt},
            {"minibatch": mb_gen, "bc": bc_gen},
            {
                "iteration": iteration,
                "env_steps": env_steps,
                "history": history,
                "rng": rng_state(np_rng),
                **({"task_sampler": allocator.state()} if allocator else {}),
                **({"goal_replay": replay.state()} if replay else {}),
                **({"demo_starts": starts.state()} if starts else {}),
            },
            extra,
        )
        save_policy(
            policy,
            cfg.run_dir / "checkpoints" / "last.safetensors",
            extra={"env_steps": env_steps, "dataset": str(demos_path)},
        )

    def run_eval(episodes: int, video: int = 0):
        res = evaluate(
            policy,
            env_name,
            episodes,
            tasks=tasks,
            executor="open_loop",
            executor_kwargs={"n_exec": k},
            num_workers=cfg.num_workers,
            max_episode_steps=cfg.max_episode_steps,
            video_episodes=video,
            progress=False,
        )
        policy.train()
        return res

    if not history and cfg.eval_every:
        history.append(_eval_point(run_eval(cfg.eval_episodes), 0))

    # rollout storage, one row per decision
    obs_buf = torch.zeros(T, n_envs, policy.config.obs_dim)
    act_buf = torch.zeros(T, n_envs, k, A)
    logp_buf, val_buf, rew_buf = (torch.zeros(T, n_envs) for _ in range(3))
    steps_buf = torch.zeros(T, n_envs, dtype=torch.long)
    term_buf = torch.zeros(T, n_envs, dtype=torch.bool)
    trunc_buf = torch.zeros(T, n_envs, dtype=torch.bool)
    final_obs_buf = torch.zeros(T, n_envs, policy.config.obs_dim)

    bar = tqdm(
        total=cfg.steps, initial=env_steps, desc=f"ppo k={k}", unit="step", disable=not cfg.progress
    )
    next_eval = (env_steps // cfg.eval_every + 1) * cfg.eval_every if cfg.eval_every else None
    ep_stats: list[tuple[int, bool, int]] = []
    obs = None
    while env_steps < cfg.steps:
        if iteration % cfg.checkpoint_every == 0 or obs is None:
            # episode boundary: fresh goals for every env (see module docstring)
            if allocator is not None:
                allocator.update()
                counts = allocator.counts()
                active = allocator.active_ids(counts)
                for ti, c in zip(allocator.labels, counts):
                    tb.add_scalar(f"task_envs/{suite.tasks[ti]}", c, env_steps)
            task_idx = venv.task_indices[active]
            reset_seeds = None  # auto-reset goals per pool env (None: each env draws its own)
            prefixes, reset_prefixes = None, None  # demo actions to replay after a reset
            if not own_goals:
                seeds = np_rng.integers(EVAL_SEED_BASE, size=n_envs).tolist()
            else:
                # each env's current and next goal (the next one is handed to the worker
                # before the episode ends, for its auto-reset): (seed, replayed?, prefix)
                goal_now = [pick_goal(int(t)) for t in task_idx]
                goal_next = [pick_goal(int(t)) for t in task_idx]
                seeds = [g[0] for g in goal_now]
                reset_seeds = np.full(venv.num_envs, -1, np.int64)
                reset_seeds[active] = [g[0] for g in goal_next]
                prefixes = {
                    int(active[i]): g[2] for i, g in enumerate(goal_now) if g[2] is not None
                }
                reset_prefixes = {
                    int(active[i]): g[2] for i, g in enumerate(goal_next) if g[2] is not None
                }
            obs = venv.reset_envs(active.tolist(), seeds, prefixes)
            run_mask = np.zeros(venv.num_envs, bool)
            run_mask[active] = True
            traj = [([], [], []) for _ in range(n_envs)]  # per env: obs, chunk, mask
        if cfg.anneal_lr:
            for group, lr in zip(opt.param_groups, (cfg.actor_lr, cfg.critic_lr)):
                group["lr"] = linear(lr, 0.0, env_steps, cfg.steps)
        if cfg.final_log_std is not None:
            with torch.no_grad():
                start = prior.gaussian.log_std
                end = torch.full_like(start, cfg.final_log_std)
                policy.gaussian.log_std.copy_(linear(start, end, env_steps, cfg.steps))
        # ---- rollout: one batched policy call per decision ---------------------------------
        t_roll = time.perf_counter()
        iter_steps, sim_wall = 0, 0.0
        for t in range(T):
            obs_t = torch.as_tensor(obs)
            with torch.no_grad():
                dist = policy.distribution(obs_t, k)
                chunk = dist.sample()
                logp = GaussianChunkHead.log_prob(dist, chunk)
                value = policy.value(obs_t)
            env_chunk = policy.normalizer.unnormalize_actions(chunk).numpy()
            if allocator is None:  # every env runs
                out = venv.step(env_chunk, reset_seeds=reset_seeds, reset_prefixes=reset_prefixes)
            else:  # only the active part of the pool steps
                pool_chunk = np.zeros((venv.num_envs, k, A), np.float32)
                pool_chunk[active] = env_chunk
                out = venv.step(
                    pool_chunk,
                    active=run_mask,
                    reset_seeds=reset_seeds,
                    reset_prefixes=reset_prefixes,
                )
                out = out.select(active)
            obs_buf[t], act_buf[t], logp_buf[t], val_buf[t] = obs_t, chunk, logp, value
            rew_buf[t] = torch.as_tensor(out.reward_sum, dtype=torch.float32)
            steps_buf[t] = torch.as_tensor(out.steps)
            term_buf[t] = torch.as_tensor(out.terminated)
            trunc_buf[t] = torch.as_tensor(out.truncated)
            final_obs_buf[t] = torch.as_tensor(out.final_obs)
            iter_steps += int(out.steps.sum())
            sim_wall += out.sim_wall
            executed = np.clip(env_chunk, -1.0, 1.0)
            for i in range(n_envs):
                ran = int(out.steps[i])
                if cfg.buffer_windows == "steps":  # every step: its obs and action
                    traj[i][0].append(out.step_obs[i, :ran])
                    traj[i][1].append(executed[i, :ran])
                else:
                    traj[i][0].append(obs[i][None])
                    traj[i][1].append(executed[i][None])
                    traj[i][2].append((np.arange(k) < ran)[None])
                if out.done[i]:
                    success = bool(out.episode_success[i])
                    # steps to the first success (= the episode when it ends there)
                    length = int(out.episode_first_success[i] if success else out.episode_length[i])
                    from_demo = own_goals and goal_now[i][2] is not None
                    if from_demo:  # a demo start: only the curriculum learns from its outcome
                        starts.record(int(task_idx[i]), success)
                    else:
                        ep_stats.append((int(task_idx[i]), success, length))
                        if allocator is not None:
                            allocator.record(int(task_idx[i]), success)
                    if replay is not None and not from_demo:
                        replay.record(int(task_idx[i]), goal_now[i][0], success, goal_now[i][1])
                    if own_goals:
                        goal_now[i] = goal_next[i]  # the auto-reset just started it
                        goal_next[i] = pick_goal(int(task_idx[i]))
                        reset_seeds[active[i]] = goal_next[i][0]
                        if goal_next[i][2] is None:
                            reset_prefixes.pop(int(active[i]), None)
                        else:
                            reset_prefixes[int(active[i])] = goal_next[i][2]
                    if cfg.self_bc and cfg.grow_buffer:
                        o, c = np.concatenate(traj[i][0]), np.concatenate(traj[i][1])
                        if cfg.buffer_windows == "steps":
                            o, c = o[:length], c[:length]  # up to the first success
                            idx, m = chunk_indices(len(c), k)
                            c = c[idx]
                        else:
                            m = np.concatenate(traj[i][2])
                        buffer.add_episode(int(task_idx[i]), success, length, o, c, m)
                    traj[i] = ([], [], [])
            obs = out.obs
        roll_wall = time.perf_counter() - t_roll
        rollout_sps = iter_steps / roll_wall
        env_steps += iter_steps
        iteration += 1

        # ---- advantages ----------------------------------------------------------------------
        with torch.no_grad():
            next_val = policy.value(final_obs_buf.flatten(0, 1)).view(T, n_envs)
        adv, ret = chunk_gae(
            rew_buf, val_buf, next_val, steps_buf, term_buf, trunc_buf, cfg.gamma, cfg.gae_lambda
        )
        if cfg.value_target == "td":
            ret = td_targets(rew_buf, next_val, steps_buf, term_buf, cfg.gamma)

        # ---- update -------------------------------------------------------------------------
        beta = ppo_weight(env_steps, cfg.warmup_steps)
        beta_kl = decayed(cfg.kl_coef, cfg.kl_decay, iteration - 1)
        b_obs, b_act = obs_buf.flatten(0, 1), act_buf.flatten(0, 1)
        b_logp, b_val = logp_buf.flatten(), val_buf.flatten()
        b_adv, b_ret = adv.flatten(), ret.flatten()
        if cfg.advantage_norm == "task":
            b_adv = normalize_per_task(b_adv, torch.as_tensor(task_idx).repeat(T))
        n = len(b_obs)
        mb = min(cfg.minibatch_size, n)
        stats: dict[str, list[float]] = {}
        stop = False
        for _ in range(cfg.epochs):
            perm = torch.randperm(n, generator=mb_gen)
            for start in range(0, n - mb + 1, mb):
                idx = perm[start : start + mb]
                out = ppo_losses(
                    policy,
                    b_obs[idx],
                    b_act[idx],
                    b_logp[idx],
                    b_val[idx],
                    b_adv[idx],
                    b_ret[idx],
                    cfg.clip,
                    cfg.value_clip,
                    normalize_adv=cfg.advantage_norm == "minibatch",
                )
                dist, pg_loss, v_loss, entropy = (
                    out["dist"],
                    out["policy"],
                    out["value"],
                    out["entropy"],
                )
                approx_kl, clipfrac = out["approx_kl"], out["clipfrac"]
                loss = beta * (pg_loss - cfg.ent_coef * entropy) + cfg.vf_coef * v_loss
                if cfg.self_bc:
                    bc_loss = bc_nll(
                        policy, *buffer.sample(cfg.bc_batch_size, bc_gen, cfg.bc_task_balance)
                    )
                    loss = loss + cfg.bc_coef * bc_loss
                    _acc(stats, "loss/bc", bc_loss.item())
                if beta_kl > 0:
                    kl = GaussianChunkHead.kl(dist, prior.distribution(b_obs[idx], k)).mean()
                    loss = loss + beta_kl * kl
                    _acc(stats, "loss/kl_prior", kl.item())
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.max_grad_norm)
                opt.step()
                for name, val in (
                    ("loss/policy", pg_loss.item()),
                    ("loss/value", v_loss.item()),
                    ("loss/entropy", entropy.item()),
                    ("ppo/approx_kl", approx_kl),
                    ("ppo/clipfrac", clipfrac),
                ):
                    _acc(stats, name, val)
                if cfg.target_kl is not None and approx_kl > cfg.target_kl:
                    stop = True
                    break
            if stop:
                break
        if cfg.self_bc:
            for _ in range(cfg.bc_extra_steps):
                bc_loss = bc_nll(
                    policy, *buffer.sample(cfg.bc_batch_size, bc_gen, cfg.bc_task_balance)
                )
                opt.zero_grad(set_to_none=True)
                (cfg.bc_coef * bc_loss).backward()
                torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.max_grad_norm)
                opt.step()
                _acc(stats, "loss/bc_extra", bc_loss.item())

        # ---- logging, eval, checkpoint ---------------------------------------------------
        for name, vals in stats.items():
            tb.add_scalar(name, float(np.mean(vals)), env_steps)
        tb.add_scalar("schedule/beta_ppo", beta, env_steps)
        # how well the rollout's values (before this update) predicted its returns
        tb.add_scalar("ppo/explained_variance", explained_variance(b_val, b_ret), env_steps)
        tb.add_scalar("schedule/beta_kl", beta_kl, env_steps)
        tb.add_scalar("policy/log_std", policy.gaussian.log_std.mean().item(), env_steps)
        tb.add_scalar("schedule/actor_lr", opt.param_groups[0]["lr"], env_steps)
        tb.add_scalar("buffer/size", len(buffer), env_steps)
        tb.add_scalar("buffer/agent_fraction", buffer.agent_fraction, env_steps)
        tb.add_scalar("buffer/admitted", buffer.admitted, env_steps)
        tb.add_scalar("buffer/rejected_too_long", buffer.rejected_too_long, env_steps)
        if replay is not None:
            tb.add_scalar("goal_replay/stored", len(replay), env_steps)
            tb.add_scalar("goal_replay/replayed", replay.replayed, env_steps)
            tb.add_scalar("goal_replay/solved", replay.solved, env_steps)
            tb.add_scalar("goal_replay/dropped", replay.dropped, env_steps)
        if starts is not None:
            tb.add_scalar("demo_starts/started", starts.starts, env_steps)
            for t, b in starts.back.items():
                tb.add_scalar(f"demo_starts/back/{suite.tasks[t]}", b, env_steps)
        tb.add_scalar("perf/rollout_steps_per_s", rollout_sps, env_steps)
        # per iteration: includes auto-resets and the bookkeeping for the demo buffer
        tb.add_scalar("perf/rollout_over_raw_sim", rollout_sps / raw_sps, env_steps)
        # the same ratio against this iteration's own simulator time (the busiest worker's
        # env steps and resets), so load from other jobs hits both sides alike
        tb.add_scalar("perf/rollout_over_sim_time", sim_wall / roll_wall, env_steps)
        sim_time_ratios.append(sim_wall / roll_wall)
        if ep_stats:
            tb.add_scalar("train/success", np.mean([s for _, s, _ in ep_stats]), env_steps)
            tb.add_scalar("train/episode_length", np.mean([n_ for _, _, n_ in ep_stats]), env_steps)
            for ti in sorted({t_ for t_, _, _ in ep_stats}):
                succ_t = [s_ for t_, s_, _ in ep_stats if t_ == ti]
                tb.add_scalar(f"train_task/{suite.tasks[ti]}", np.mean(succ_t), env_steps)
            bar.set_postfix(
                succ=f"{np.mean([s for _, s, _ in ep_stats]):.2f}",
                sps=f"{rollout_sps:.0f}",
                beta=f"{beta:.2f}",
            )
            ep_stats = []
        bar.update(iter_steps)
        if next_eval is not None and env_steps >= next_eval and env_steps < cfg.steps:
            point = _eval_point(run_eval(cfg.eval_episodes), env_steps)
            history.append(point)
            tb.add_scalar("eval/success", point["success"], env_steps)
            tb.add_scalar("eval/length_success", point["length_success"], env_steps)
            next_eval += cfg.eval_every
        if iteration % cfg.checkpoint_every == 0:
            checkpoint()
            if cfg.halt_at is not None and iteration >= cfg.halt_at:
                bar.close()
                venv.close()
                tb.close()
                return {"halted_at": iteration, "run_dir": str(cfg.run_dir)}
    bar.close()
    venv.close()

    # ---- final policy, evaluation, learning curve ----------------------------------------
    final = cfg.run_dir / "policy.safetensors"
    save_policy(policy, final, extra={"env_steps": env_steps, "dataset": str(demos_path)})
    report = None
    if cfg.final_eval_episodes > 0:
        results = run_eval(cfg.final_eval_episodes)
        history.append(_eval_point(results, env_steps))
        report = write_report(
            results,
            cfg.run_dir / "eval",
            {
                "title": f"PPO k={k}{' + self-BC' if cfg.self_bc else ''} on {env_name}, seed {cfg.seed}",
                "checkpoint": str(final),
                "env_steps": env_steps,
                "episodes_per_task": cfg.final_eval_episodes,
            },
        )
        tb.add_scalar("eval/success", report["summary"]["mean"]["success"], env_steps)
    atomic_write_json(cfg.run_dir / "eval_history.json", history)
    plot_learning_curve(history, cfg.run_dir / "learning_curve.png", f"{env_name} PPO k={k}")
    tb.close()
    return {
        "policy": str(final),
        "run_dir": str(cfg.run_dir),
        "report": report,
        "history": history,
        "env_steps": env_steps,
        "raw_sps": raw_sps,
        "probe_sps": probe_sps,
        "rollout_over_sim_time": float(np.median(sim_time_ratios)) if sim_time_ratios else None,
    }


def train_env_fns(cfg: PPOConfig, env_name: str, tasks: list[str]) -> list:
    """Factories of the training envs: the training episode limit and reward settings.

    Uniform sampling: `envs_per_task` per task, task by task. Adaptive: a pool of
    `max_envs_per_task` per task, copy by copy (task 0 … T-1, then again), so that each
    worker's contiguous share of the envs holds copies of every task."""
    adaptive = cfg.task_sampling == "adaptive"
    per_task = cfg.max_envs_per_task if adaptive else cfg.envs_per_task
    fns = task_env_fns(
        env_name,
        tasks,
        per_task,
        max_episode_steps=cfg.train_limit,
        terminate_on_success=cfg.train_terminate_on_success,
        reward_mode=cfg.reward_mode,
        reward_scale=cfg.reward_scale,
        success_bonus=cfg.success_bonus,
        step_penalty=cfg.step_penalty,
        shaping_gamma=cfg.gamma,  # used by reward_mode="progress"
    )
    if adaptive:
        fns = [fns[t * per_task + j] for j in range(per_task) for t in range(len(tasks))]
    return fns


def normalize_per_task(adv: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
    """Advantages standardised within each task's samples (`task` `(N,)` indices); a task
    with a single sample keeps its advantage centred only."""
    out = torch.empty_like(adv)
    for t in task.unique():
        sel = task == t
        a = adv[sel] - adv[sel].mean()
        out[sel] = a / (a.std() + 1e-8) if sel.sum() > 1 else a
    return out


def ppo_losses(
    policy,
    obs,
    chunks,
    old_logp,
    old_values,
    adv,
    returns,
    clip: float,
    value_clip: float | None,
    normalize_adv: bool = True,
) -> dict:
    """Clipped surrogate on whole-chunk likelihood ratios, clipped value loss, entropy.

    `chunks` `(B, k, A)` normalised; the ratio is `exp(sum of k*A log-prob differences)`.
    Advantages are normalised per minibatch (unless `normalize_adv` is False: the caller
    normalised them already, e.g. per task).
    """
    k = chunks.shape[1]
    dist = policy.distribution(obs, k)
    log_ratio = GaussianChunkHead.log_prob(dist, chunks) - old_logp
    ratio = log_ratio.exp()
    a = adv
    if normalize_adv and len(adv) > 1:
        a = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg_loss = torch.max(-a * ratio, -a * ratio.clamp(1 - clip, 1 + clip)).mean()
    v = policy.value(obs)
    v_loss = (v - returns) ** 2
    if value_clip is not None:
        v_clipped = old_values + (v - old_values).clamp(-value_clip, value_clip)
        v_loss = torch.max(v_loss, (v_clipped - returns) ** 2)
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean().item()
        clipfrac = ((ratio - 1).abs() > clip).float().mean().item()
    return {
        "dist": dist,
        "ratio": ratio,
        "policy": pg_loss,
        "value": 0.5 * v_loss.mean(),
        "entropy": GaussianChunkHead.entropy(dist).mean(),
        "approx_kl": approx_kl,
        "clipfrac": clipfrac,
    }


def bc_nll(policy, obs, chunks, mask) -> torch.Tensor:
    """`L_BC = -log pi(chunk | o)` per action dimension (the sum's scale grows with k * A);
    `chunks` in env units, `mask` marks the steps that ran."""
    dist = policy.distribution(obs, chunks.shape[1])
    target = policy.normalizer.normalize_actions(chunks)
    n_dims = mask.sum(1) * chunks.shape[2]
    return -(GaussianChunkHead.log_prob(dist, target, mask) / n_dims).mean()


def _acc(stats: dict, name: str, value: float) -> None:
    stats.setdefault(name, []).append(value)


def _training_data_of(ckpt: Path) -> dict:
    """What a checkpoint records of its training data (`dataset`, `max_demos_per_task`)."""
    _, meta = load_tensors(ckpt)
    return meta.get("extra", {})


def _eval_point(results, env_steps: int) -> dict:
    s = summarize_results(results)
    return {
        "env_steps": env_steps,
        "success": s["mean"]["success"],
        "length_success": s["mean"]["length_success"],
        "tasks": {t: m["success"] for t, m in s["tasks"].items()},
    }


def _throughput_probe(venv: ChunkVecEnv, policy, k: int, chunks: int = 40) -> tuple[float, float]:
    """(raw simulator steps/s, steps/s with the policy in the loop), same run, same physics.

    Runs `chunks` decisions with the policy sampling (its own generator, so the training RNG
    stream is untouched and resume stays exact), then resets to the same goals and replays
    the very same chunks without the policy. Runs before the first training reset.
    """
    gen = torch.Generator().manual_seed(0)
    seeds = list(range(venv.num_envs))
    obs = venv.reset(seeds)
    sent, steps = [], 0
    t0 = time.perf_counter()
    for _ in range(chunks):
        with torch.no_grad():
            dist = policy.distribution(torch.as_tensor(obs), k)
            chunk = torch.normal(dist.loc, dist.scale, generator=gen)
            env_chunk = policy.normalizer.unnormalize_actions(chunk).numpy()
        out = venv.step(env_chunk)
        sent.append(env_chunk)
        obs, steps = out.obs, steps + int(out.steps.sum())
    with_policy = steps / (time.perf_counter() - t0)
    venv.reset(seeds)
    t0 = time.perf_counter()
    for c in sent:
        venv.step(c)
    return steps / (time.perf_counter() - t0), with_policy


def plot_learning_curve(history: list[dict], path: Path, title: str) -> None:
    if not history:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [p["env_steps"] for p in history]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(x, [p["success"] for p in history], marker="o")
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval success (deterministic)")
    ax.set_ylim(0, 1.02)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
