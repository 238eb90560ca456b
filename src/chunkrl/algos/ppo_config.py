"""`chunkrl finetune`'s settings, grouped as tyro renders them, and the named presets.

The defaults are the best-known recipe for MetaWorld MT10 at 500 k env steps (preset
`mt10-500k`); every other preset is a `PPOConfig` instance that differs from them only where a
documented result needs it (BENCHMARKS.md). A preset is data, not a code path.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import ClassVar, Literal

from chunkrl.algos.run_dir import RunConfig
from chunkrl.core.errors import ConfigError
from chunkrl.core.validation import as_paths, require_at_least, require_positive
from chunkrl.policies.heads import LOG_STD_RANGE


@dataclass
class RewardConfig:
    """What a training step pays (evaluation only counts successes)."""

    mode: Literal["sparse", "dense"] = "dense"
    """sparse: 1 at success; dense: the suite's shaped reward."""
    scale: float = 0.01
    """Multiplies every reward (MetaWorld's dense reward is 0-10 a step)."""
    success_bonus: float = 10.0
    """Added on the success step, after scaling (10 = r_max / (1 - gamma): ending the episode
    at the goal is worth as much as staying there forever)."""


@dataclass
class TrainEnvConfig:
    """The training envs: which, how many, how long, how they are shared out among tasks."""

    name: str | None = None
    """Env to fine-tune on (default: the checkpoint's)."""
    tasks: tuple[str, ...] = ()
    """Train and evaluate on these tasks of the suite only (default: all)."""
    envs_per_task: int = 4
    """Active envs per task (uniform) or on average (adaptive)."""
    task_sampling: Literal["uniform", "adaptive"] = "adaptive"
    """adaptive: the active envs are re-divided among the tasks in proportion to their training
    failure rate (algos/env_scheduler.py); uniform: `envs_per_task` each, always."""
    max_envs_per_task: int = 8
    """adaptive: envs built per task (the pool the active envs are drawn from)."""
    task_floor: float = 0.05
    """adaptive: a task's weight is max(1 - its training success, this)."""
    reschedule_every: int = 10
    """adaptive: iterations between re-divisions (the re-divided envs start fresh episodes)."""
    episode_steps: int = 200
    """Training episode limit (truncation bootstraps from V; at most the suite's own limit): a
    stuck episode stops costing env steps, so hard tasks get more fresh attempts."""
    reward: RewardConfig = field(default_factory=RewardConfig)


@dataclass
class PPOCoreConfig:
    """Chunk- or action-level PPO (k = 1) and the Gaussian head around the policy's chunk."""

    steps: int = 500_000
    """Total env steps (rounded up to whole iterations: a run ends after the iteration that
    reaches it)."""
    chunk: int | None = None
    """k: actions executed and scored per decision (default the policy's h; 1 = action level)."""
    rollout_chunks: int = 16
    """Decisions per env per iteration."""
    epochs: int = 4
    minibatch_size: int = 128
    """Chunks a minibatch. Each epoch takes floor(batch / this) minibatches of a fresh
    permutation: a remainder sits out that epoch, a different one each epoch (aloha-residual:
    40 of 104; using every chunk in every epoch scored lower, BENCHMARKS.md § ACT-RL)."""
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    anneal_lr: bool = True
    """Decay both learning rates linearly to 0 over `steps` (CleanRL's `anneal_lr`)."""
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    value_clip: float | None = None
    """Clip range of the value loss (None: unclipped)."""
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    target_kl: float | None = None
    """End an iteration's update at the first minibatch whose approx-KL to the rollout's
    policy exceeds this, before that minibatch's step (SB3 checks 1.5 x its target_kl)."""
    warmup_steps: float = 40_000
    """T_warmup of beta_t = tanh(t / T_warmup), t in env steps after the iteration's rollout
    (0: beta = 1). beta weighs the PPO term against self-BC and the KL anchor: AdamW's steps
    do not scale with a loss, so with neither of those on it barely changes an update."""
    init_log_std: float = -1.0
    """Log-std of the Gaussian head when the checkpoint has none (a BC policy)."""
    value_task_heads: bool = True
    """One value output layer per task (needs a task one-hot in the observation)."""
    trainable: Literal["all", "heads", "action_head", "residual"] = "all"
    """What the policy loss trains besides the log-std (the value head always trains):
    the whole family ("all"), nothing more ("heads": the family frozen, e.g. a pretrained
    ACT), the family's output layer ("action_head", ACT), or a zero-initialised residual
    MLP added to the frozen family's chunk ("residual")."""
    kl_coef: float = 0.0
    """beta_KL of the anchor KL(pi || pi_0) to the initial policy (0: off)."""
    kl_decay: float = 1.0
    """beta_KL is multiplied by this after every iteration."""


@dataclass
class SelfBCConfig:
    """The self-BC term: -log pi(chunk | o) on a buffer of demos that grows with the agent's
    own successes that are no longer than the task's longest demo."""

    enabled: bool = True
    demos: Path | None = None
    """Expert demos for the buffer (default: the dataset recorded in the checkpoint)."""
    max_demos_per_task: int | None = None
    """First N demos per task (default: what the checkpoint recorded, when --bc.demos is unset)."""
    grow: bool = True
    """Admit the agent's own successes (False: the fixed expert demos only)."""
    coef: float = 0.1
    batch_size: int = 256
    extra_steps: int = 0
    """BC-only gradient steps per iteration after the PPO epochs."""
    capacity: int = 600_000
    length_limit: int | None = None
    """Admission limit on episode length (default: each task's longest expert demo)."""


@dataclass
class StartsConfig:
    """Where training episodes start (algos/starts.py)."""

    goal_replay: float = 0.3
    """Probability that an episode replays a goal its task failed earlier (0: fresh goals)."""
    demo_starts: float = 0.0
    """Probability that an episode starts late in one of its task's demos, with a backward
    curriculum per task (0: off)."""
    demo_start_stride: int = 10
    """Steps before the demo's end of the first demo starts, and of each move back."""


@dataclass
class PPOEvalConfig:
    """Periodic and final evaluation (deterministic policy, held-out goals)."""

    every: int = 100_000
    """Evaluate every N env steps (0: only at the end)."""
    episodes: int = 10
    """Episodes per task at each periodic evaluation."""
    final_episodes: int = 50
    max_episode_steps: int | None = None
    """An evaluation episode's limit (None: the suite's own: MetaWorld 500, ALOHA 400)."""


@dataclass
class PPOConfig:
    """`chunkrl finetune`: chunk- or action-level PPO with self-BC from a BC checkpoint."""

    RESUME_MAY_CHANGE: ClassVar[tuple[str, ...]] = ("eval.final_episodes",)

    init: Path = Path("runs/bc/policy.safetensors")
    """Checkpoint to start from (a BC policy, or a fine-tuned one)."""
    run: RunConfig = field(default_factory=lambda: RunConfig(run_dir=Path("runs/ppo")))
    env: TrainEnvConfig = field(default_factory=TrainEnvConfig)
    ppo: PPOCoreConfig = field(default_factory=PPOCoreConfig)
    bc: SelfBCConfig = field(default_factory=SelfBCConfig)
    starts: StartsConfig = field(default_factory=StartsConfig)
    eval: PPOEvalConfig = field(default_factory=PPOEvalConfig)

    def validate(self) -> None:
        as_paths(self, ("init",))
        as_paths(self.bc, ("demos",))
        self.run.validate()
        e, p, b, s = self.env, self.ppo, self.bc, self.starts
        require_at_least(e, ("envs_per_task", "episode_steps", "reschedule_every"), "env")
        require_at_least(p, ("steps", "rollout_chunks", "epochs", "minibatch_size"), "ppo")
        require_at_least(b, ("batch_size", "capacity"), "bc")
        require_at_least(b, ("extra_steps", "coef"), "bc", minimum=0)
        if b.max_demos_per_task is not None:
            require_at_least(b, ("max_demos_per_task",), "bc")
        twice = sorted({t for t in e.tasks if e.tasks.count(t) > 1})
        if twice:
            raise ConfigError(f"env.tasks names {', '.join(twice)} more than once")
        if b.length_limit is not None:
            require_at_least(b, ("length_limit",), "bc")
        low, high = LOG_STD_RANGE
        if not low <= p.init_log_std <= high:  # outside, the clamp leaves it without gradient
            raise ConfigError(f"ppo.init_log_std must be in [{low}, {high}], got {p.init_log_std}")
        require_positive(p, ("actor_lr", "critic_lr", "clip"), "ppo")
        require_positive(p, ("max_grad_norm",), "ppo", allow_inf=True)
        require_at_least(p, ("vf_coef", "ent_coef", "kl_coef", "warmup_steps"), "ppo", minimum=0)
        for name in ("value_clip", "target_kl"):
            if getattr(p, name) is not None:
                require_positive(p, (name,), "ppo")
        if not 0 < p.kl_decay <= 1:
            raise ConfigError(f"ppo.kl_decay must be in (0, 1], got {p.kl_decay}")
        require_positive(e.reward, ("scale",), "env.reward")
        require_at_least(e.reward, ("success_bonus",), "env.reward", minimum=0)
        require_at_least(self.eval, ("every", "episodes", "final_episodes"), "eval", minimum=0)
        if self.eval.every and not self.eval.episodes:  # its points would be NaN
            raise ConfigError(
                f"eval.episodes is 0 with eval.every {self.eval.every}: pass --eval.every 0 "
                "for no periodic evaluation"
            )
        if self.eval.max_episode_steps is not None:
            require_at_least(self.eval, ("max_episode_steps",), "eval")
        if not 0 < p.gamma <= 1 or not 0 <= p.gae_lambda <= 1:
            raise ConfigError("ppo.gamma must be in (0, 1] and ppo.gae_lambda in [0, 1]")
        if p.chunk is not None:
            require_at_least(p, ("chunk",), "ppo")
        if e.task_sampling not in ("uniform", "adaptive"):
            raise ConfigError(
                f"env.task_sampling must be uniform or adaptive, got {e.task_sampling!r}"
            )
        if e.task_sampling == "adaptive":
            if e.max_envs_per_task < e.envs_per_task:
                raise ConfigError(
                    f"env.max_envs_per_task ({e.max_envs_per_task}) must be >= "
                    f"env.envs_per_task ({e.envs_per_task})"
                )
            if not 0 < e.task_floor <= 1:
                raise ConfigError(f"env.task_floor must be in (0, 1], got {e.task_floor}")
        if e.reward.mode not in ("sparse", "dense"):
            raise ConfigError(f"env.reward.mode must be sparse or dense, got {e.reward.mode!r}")
        for name in ("goal_replay", "demo_starts"):
            if not 0 <= getattr(s, name) <= 1:
                raise ConfigError(f"starts.{name} must be in [0, 1], got {getattr(s, name)}")
        require_at_least(s, ("demo_start_stride",), "starts")


def _preset(**groups) -> PPOConfig:
    """The defaults with some groups' fields replaced: `_preset(ppo={"steps": 10})`."""
    base = PPOConfig()
    return replace(base, **{g: replace(getattr(base, g), **kv) for g, kv in groups.items()})


PRESETS: dict[str, PPOConfig] = {
    # 0.984 +- 0.008 MT10 success over 5 seeds from SFT10 (BENCHMARKS.md, README)
    "mt10-500k": PPOConfig(),
    # at 1 M steps the value clip helps and goal replay does not (2 seeds each)
    "mt10-1m": _preset(ppo={"steps": 1_000_000, "value_clip": 0.2}, starts={"goal_replay": 0.0}),
    # from 2 demos per task: peg-insert-side only succeeds from demo starts, and the buffer
    # needs a looser length limit than the longer of two demos
    "low-data": _preset(
        ppo={"anneal_lr": False, "value_clip": 0.2},
        bc={"length_limit": 200},
        starts={"goal_replay": 0.0, "demo_starts": 0.5},
    ),
    # ACT-RL (SPEC 2.2) on ALOHA from an ACT checkpoint: the ACT frozen, k = 8 of its chunk,
    # no self-BC; --env.name aloha/insertion for the cross-task runs (BENCHMARKS.md)
    "aloha-chunk": _preset(
        env={
            "task_sampling": "uniform",
            "episode_steps": 400,
            # staged 0-4 a step -> at most 0.05; the bonus is 0.05 / (1 - gamma)
            "reward": RewardConfig(scale=0.0125, success_bonus=10.0),
        },
        ppo={
            "steps": 1_000_000,
            "chunk": 8,
            "rollout_chunks": 64,  # 4 envs x 64 x 8 = 2048 steps an iteration
            "minibatch_size": 64,
            "actor_lr": 3e-5,
            "gamma": 0.995,
            "clip": 0.1,
            "warmup_steps": 0,
            "init_log_std": -4.0,  # std 0.018: insertion fails under more (BENCHMARKS.md)
            "value_task_heads": False,
            "trainable": "heads",
            # off: ahead at 1 M steps, behind on one of two seeds at aloha-residual's 2 M
            "kl_coef": 1e-4,
            "kl_decay": 0.995,
        },
        bc={"enabled": False},
        starts={"goal_replay": 0.0},
        eval={"every": 100_000, "episodes": 10, "max_episode_steps": 400},
    ),
}
# action level: the same with k = 1 (2048 steps an iteration as well)
PRESETS["aloha-action"] = replace(
    PRESETS["aloha-chunk"],
    ppo=replace(PRESETS["aloha-chunk"].ppo, chunk=1, rollout_chunks=512),
)
# what moved the Insertion ACT (0.40 / 0.38 / 0.48 -> 0.90 / 0.82 / 0.94 in 2 M steps; seeds
# 0 / 1 gave 0.78 / 0.72 in 1 M): a residual MLP on the frozen ACT's chunk at 1e-4 (3e-5 did not move in 200 k
# steps, 3e-4 collapsed), over the ACT's whole 20-action chunk (at k = 8, 1 M: 0.54 / 0.70);
# ~2 080 steps an iteration; from the aloha-act-18k ACTs (0.70 / 0.60 / 0.64) it ends at 0.90 / 0.94 / 0.86
PRESETS["aloha-residual"] = replace(
    PRESETS["aloha-chunk"],
    ppo=replace(
        PRESETS["aloha-chunk"].ppo,
        steps=2_000_000,
        trainable="residual",
        actor_lr=1e-4,
        chunk=20,
        rollout_chunks=26,
    ),
)
