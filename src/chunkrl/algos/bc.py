"""Behaviour cloning of a chunk policy from an HDF5 demo dataset.

Readable top to bottom: load demos -> chunk windows -> fit normaliser -> AdamW on the
family's own loss (`policy.loss`) -> periodic eval and checkpoints -> final policy + eval
report, inside the run lifecycle PPO uses too (lifecycle.py). The policy has no RL heads: its
checkpoints are plain `ChunkPolicy` files.
"""

from __future__ import annotations

import logging
import math
import re
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import ClassVar, Literal

import torch

from chunkrl.algos.lifecycle import RunLifecycle, finite_output, resumed_curve
from chunkrl.algos.run_dir import RunConfig
from chunkrl.algos.training_state import adamw, clipped_step
from chunkrl.core import EVAL_SEED_BASE, ConfigError
from chunkrl.core.plugins import plugin_hint
from chunkrl.core.validation import as_paths, require_at_least, require_positive
from chunkrl.data import make_chunk_windows, read_episodes
from chunkrl.data.episodes import Episode
from chunkrl.data.hdf5 import check_suite_sizes
from chunkrl.envs import get_suite
from chunkrl.eval import evaluate
from chunkrl.eval.report import eval_point
from chunkrl.policies import FAMILIES, PolicyConfig
from chunkrl.policies.act import ACTSettings
from chunkrl.policies.diffusion import DiffusionSettings
from chunkrl.policies.features import ObsFeatures

log = logging.getLogger(__name__)


@dataclass
class BCPolicyConfig:
    """The chunk policy to train (its observation and action sizes come from the data)."""

    family: str = "mlp"
    """A registered policy family (policies/checkpoint.py `register_family`)."""
    chunk_size: int = 4
    """h: actions per predicted chunk."""
    hidden: tuple[int, ...] = (256, 256, 256)
    """mlp: widths of the hidden layers."""
    obs_features: str = ""
    """Extra inputs the suite offers (e.g. "metaworld_relative": hand, object and goal
    position differences), computed inside the policy."""
    task_heads: bool = False
    """One output layer per task on shared hidden layers (needs a task one-hot observation)."""
    loss: Literal["mse", "l1"] = "mse"
    """mlp: MSE or L1 on the predicted chunk (normalised action units)."""
    act: ACTSettings = field(default_factory=ACTSettings)
    """act: sizes, CVAE and beta_KL (policies/act.py)."""
    diffusion: DiffusionSettings = field(default_factory=DiffusionSettings)
    """diffusion: denoiser, history, schedule and sampler (policies/diffusion.py)."""

    def obs_frames(self) -> int:
        """Observations stacked per input: a diffusion policy's history plus the one frame
        self-guidance conditions on (policies/diffusion.py); another family's own config
        default (1 for MLP and ACT; a plugin family may stack more)."""
        if self.family == "diffusion":
            return self.diffusion.obs_history + 1
        family = FAMILIES.get(self.family)
        own = family.config_cls.__dataclass_fields__["obs_frames"].default if family else 1
        return own if isinstance(own, int) else 1

    def warn_unused_groups(self) -> None:
        """Another family's settings, changed from their defaults, are not used: say so."""
        for name in _FAMILY_GROUPS:
            group = getattr(self, name)
            if name != self.family and group != type(group)():
                log.warning(
                    "policy.%s settings are not used: policy.family is %s", name, self.family
                )

    def family_settings(self) -> dict:
        """The shared fields plus the chosen family's own group (e.g. `act`)."""
        shared = {k: v for k, v in asdict(self).items() if k not in _FAMILY_GROUPS}
        group = getattr(self, self.family, None) if self.family in _FAMILY_GROUPS else None
        return {**shared, **(asdict(group) if group is not None else {})}


_FAMILY_GROUPS = ("act", "diffusion")
"""BCPolicyConfig fields that hold one family's own settings, named after the family."""


@dataclass
class BCOptimConfig:
    steps: int = 20_000
    batch_size: int = 256
    lr: float = 1e-3
    lr_schedule: Literal["cosine", "constant"] = "cosine"
    weight_decay: float = 1e-4
    grad_clip: float = 1.0


@dataclass
class BCEvalConfig:
    every: int = 0
    """Evaluate every N updates during training (0: only at the end)."""
    episodes_during: int = 5
    episodes: int = 10
    """Episodes per task for the final evaluation (0: none)."""
    executor: Literal["open_loop", "closed_loop", "temporal_ensemble"] = "open_loop"
    video: int = 0
    """MP4s of the first K final-evaluation episodes per task."""


@dataclass
class BCConfig:
    """`chunkrl train`: behaviour cloning of a chunk policy (the family's own loss)."""

    RESUME_MAY_CHANGE: ClassVar[tuple[str, ...]] = ("eval.episodes", "eval.video")

    dataset: Path = Path("runs/demos/mt10_10.h5")
    """HDF5 demos written by `chunkrl collect`, or a LeRobot folder (`chunkrl export`)."""
    max_demos_per_task: int | None = None
    """Use only the first N demos of each task (e.g. 2 of a 10-demo file)."""
    run: RunConfig = field(
        default_factory=lambda: RunConfig(run_dir=Path("runs/bc"), checkpoint_every=5_000)
    )
    policy: BCPolicyConfig = field(default_factory=BCPolicyConfig)
    optim: BCOptimConfig = field(default_factory=BCOptimConfig)
    eval: BCEvalConfig = field(default_factory=BCEvalConfig)
    log_every: int = 200

    def validate(self) -> None:
        as_paths(self, ("dataset",))
        self.run.validate()
        require_at_least(self.policy, ("chunk_size",), "policy")
        self.policy.warn_unused_groups()
        require_at_least(self.optim, ("steps", "batch_size"), "optim")
        require_at_least(self, ("log_every",))
        require_positive(self.optim, ("lr",), "optim")
        require_positive(self.optim, ("grad_clip",), "optim", allow_inf=True)
        require_at_least(self.optim, ("weight_decay",), "optim", minimum=0)
        require_at_least(self.eval, ("every", "episodes", "video"), "eval", minimum=0)
        if self.eval.video and not self.eval.episodes:
            raise ConfigError("eval.video records final-evaluation episodes: eval.episodes is 0")
        if self.eval.every > 0:
            require_at_least(self.eval, ("episodes_during",), "eval")
        # the CLI's types say these; a config built in Python is checked here, before training
        for group, name, valid in (
            ("policy", "loss", ("mse", "l1")),
            ("optim", "lr_schedule", ("cosine", "constant")),
            ("eval", "executor", ("open_loop", "closed_loop", "temporal_ensemble")),
        ):
            value = getattr(getattr(self, group), name)
            if value not in valid:
                raise ConfigError(
                    f"{group}.{name} must be one of {', '.join(valid)}, got {value!r}"
                )
        if self.max_demos_per_task is not None:
            require_at_least(self, ("max_demos_per_task",))


BC_PRESETS: dict[str, BCConfig] = {
    # SFT10 of the MT10 results: the policy also sees hand/object/goal differences
    "mt10": BCConfig(policy=BCPolicyConfig(obs_features="metaworld_relative")),
    # the low-data row: the first 2 demos of each task
    "low-data": BCConfig(
        max_demos_per_task=2, policy=BCPolicyConfig(obs_features="metaworld_relative")
    ),
    # ACT on 50 ALOHA demos (pass --dataset for Insertion): sizes that train here at
    # ~20 updates/s (BENCHMARKS.md); one update thread, as fast as two here (290 vs 295 s)
    # and the bits of the stored ACT rows (two threads give another ACT: BENCHMARKS.md)
    "aloha-act": BCConfig(
        run=RunConfig(run_dir=Path("runs/bc"), checkpoint_every=5_000, num_threads=1),
        dataset=Path("runs/demos/aloha_transfer_cube_50.h5"),
        policy=BCPolicyConfig(
            family="act",
            chunk_size=20,
            act=ACTSettings(d_model=128, heads=4, enc_layers=2, ff_dim=512, action_patch=4),
        ),
        optim=BCOptimConfig(steps=6000, batch_size=64, lr=3e-4),
        eval=BCEvalConfig(episodes=50),
    ),
    # diffusion policy on Push-T demos (h 16, history 2, DDPM-30 from EMA weights) with the
    # MLP denoiser: what the benchmark's 3 seeds x 24 evaluations fit on 2 cores
    # (BENCHMARKS.md); 120 000 updates (2 seeds: DP 0.92 / 0.91 at P = 0 where 60 000 gave
    # 0.88 / 0.83; SG+AC 0.65 / 0.64 at P = 1 where 60 000 gave 0.55 / 0.55; 40 000 lower
    # still; 240 000 raised BID more than SG+AC); DDPM-30 because DDIM-10 scored 0.63 closed loop
    "pusht-dp": BCConfig(
        dataset=Path("runs/demos/pusht_500.h5"),
        policy=BCPolicyConfig(
            family="diffusion",
            chunk_size=16,
            diffusion=DiffusionSettings(denoiser="mlp", sampler="ddpm", sample_steps=30),
        ),
        optim=BCOptimConfig(steps=120_000, batch_size=256, lr=1e-3),
        eval=BCEvalConfig(episodes=50, executor="closed_loop"),
    ),
}
# the same ACT trained 3x longer (~15 min here): 6 000 updates leave it under-fitted
# (Insertion, 50 demos, strict success k = 20, seeds 0 / 1 / 2: 0.40 / 0.38 / 0.48 -> 0.70 /
# 0.60 / 0.64; BENCHMARKS.md)
BC_PRESETS["aloha-act-18k"] = replace(
    BC_PRESETS["aloha-act"], optim=replace(BC_PRESETS["aloha-act"].optim, steps=18_000)
)


def subsample_demos(episodes: list[Episode], per_task: int | None) -> list[Episode]:
    if per_task is None:
        return episodes
    count: dict[str, int] = {}
    out = []
    for ep in episodes:
        if count.get(ep.task, 0) < per_task:
            out.append(ep)
            count[ep.task] = count.get(ep.task, 0) + 1
    return out


def _ends_with_onehot(obs: torch.Tensor, num_tasks: int) -> bool:
    """Whether the last `num_tasks` observation columns are a task one-hot."""
    onehot = obs[:, -num_tasks:]
    return bool(((onehot == 0) | (onehot == 1)).all() and (onehot.sum(1) == 1).all())


def lr_at(step: int, cfg: BCOptimConfig) -> float:
    if cfg.lr_schedule == "constant":
        return cfg.lr
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(step, cfg.steps) / cfg.steps))


def _policy_config(cfg: BCConfig, windows, meta: dict) -> PolicyConfig:
    """The family's config (sizes from the data, features from the suite), fully checked
    before anything is written. `policy.*` settings the family's config lacks are ignored."""
    p, tasks = cfg.policy, tuple(meta["tasks"])
    if p.family not in FAMILIES:
        raise ConfigError(
            f"policy.family {p.family!r} unknown; registered: {', '.join(FAMILIES)}{plugin_hint()}"
        )
    spec = get_suite(meta["env"]).feature_spec(p.obs_features) if p.obs_features else {}
    if p.task_heads and not _ends_with_onehot(windows.obs, len(tasks)):
        raise ConfigError(
            f"policy.task_heads: the observations in {cfg.dataset} do not end with a one-hot "
            f"over its {len(tasks)} tasks (a multi-task env such as metaworld/mt10 has one)"
        )
    config_cls = FAMILIES[p.family].config_cls
    fields = config_cls.__dataclass_fields__
    own = {k: v for k, v in p.family_settings().items() if k in fields}
    _warn_unused_shared(p, fields)
    if "raw_obs_dim" in fields:
        own["raw_obs_dim"] = windows.obs.shape[1] // p.obs_frames()
    if "token_slices" in fields:  # one token per observation group of the suite
        suite = get_suite(meta["env"])
        groups = suite.obs_groups or suite.obs_slices
        own["token_slices"] = {k: list(v) for k, v in groups.items()}
    pcfg = config_cls(
        **own,
        obs_dim=windows.obs.shape[1],
        obs_frames=p.obs_frames(),
        action_dim=windows.actions.shape[2],
        obs_feature_spec=spec,
        env=meta["env"],
        tasks=tasks,
    )
    try:
        pcfg.validate()
    except ConfigError as e:
        raise ConfigError(_cli_names(str(e), p)) from None
    ObsFeatures(pcfg.obs_features, spec, pcfg.obs_dim)  # checks the spec against the data
    return pcfg


def _cli_names(message: str, p: BCPolicyConfig) -> str:
    """A family's own field as the CLI spells it: policy.d_model -> policy.act.d_model."""
    if p.family not in _FAMILY_GROUPS:
        return message
    names = "|".join(asdict(getattr(p, p.family)))
    return re.sub(rf"\bpolicy\.({names})\b", rf"policy.{p.family}.\1", message)


def train_bc(cfg: BCConfig, halt_at: int | None = None) -> dict:
    """Train, checkpoint, evaluate: `{"policy": path, "run_dir": ..., "report": ...}`.
    `halt_at` (tests) stops after that update's checkpoint, as if killed."""
    cfg.validate()
    episodes, meta = read_episodes(cfg.dataset)  # fails before touching run_dir
    check_suite_sizes(cfg.dataset, meta["env"], episodes[0])
    episodes = subsample_demos(episodes, cfg.max_demos_per_task)
    windows = make_chunk_windows(episodes, cfg.policy.chunk_size, cfg.policy.obs_frames())
    pcfg = _policy_config(cfg, windows, meta)
    run = RunLifecycle(cfg, cfg.optim.steps, "bc", halt_at=halt_at)
    run.start()
    try:
        return _train(cfg, run, pcfg, windows, episodes, meta)
    except BaseException:
        run.close()  # logs flushed, the folder's lock let go; the last checkpoint stays
        raise


def _train(cfg: BCConfig, run: RunLifecycle, pcfg, windows, episodes, meta) -> dict:
    """The run itself, from a started `run`: updates, evaluations, checkpoints, the end."""
    policy = FAMILIES[cfg.policy.family](pcfg)  # after seeding: weights follow the seed
    policy.normalizer.fit(windows.obs, windows.actions[windows.mask])
    opt = adamw(policy.parameters(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    gens = {"batches": torch.Generator().manual_seed(cfg.run.seed)}
    # a BC curve's points are at updates (their "env_steps" key: the update count)
    start, curve, loss_acc = 0, {"x": "update", "train": [], "eval": [], "loss": []}, 0.0
    resumed = run.resume({"policy": policy}, {"opt": opt}, gens)
    if resumed is not None:
        with run.reading_state():
            start, curve = int(resumed[0]["step"]), {"x": "update", **resumed_curve(resumed[0])}
            # the losses summed since the last log line (a checkpoint between two of them)
            loss_acc = float(resumed[0].get("loss_acc", 0.0))
    run.open_logs(start)
    # recorded in every policy file so `finetune` can find the same demos for its buffer;
    # absolute, as a finetune may run from another folder
    data_info = {
        "dataset": str(cfg.dataset.resolve()),
        "max_demos_per_task": cfg.max_demos_per_task,
    }
    log.info("BC on %d windows from %d episodes (%s)", len(windows), len(episodes), cfg.dataset)

    def run_eval(episodes: int, video: int = 0):
        with run.clock.phase("eval"):
            return _evaluate_bc(policy, cfg, meta["env"], episodes, video)

    probe = {"obs": windows.obs[:64], "actions": windows.actions[:64], "mask": windows.mask[:64]}
    policy.train()
    timed = _UpdateRate()
    for step in range(start, cfg.optim.steps):
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg.optim)
        with run.updating(), timed:
            loss = _bc_update(policy, opt, windows, cfg, gens["batches"], run, step)
        loss_acc += loss
        done = step + 1
        run.bar.update()
        if done % cfg.log_every == 0:
            scalars = {"bc/loss": loss_acc / cfg.log_every, "perf/updates_per_s": timed.rate()}
            run.log({**scalars, "bc/lr": opt.param_groups[0]["lr"]}, done)
            if done < cfg.optim.steps:  # the last step's split: `finish`, after the evaluation
                run.log_time(done)
            run.bar.set_postfix(loss=f"{loss_acc / cfg.log_every:.4f}")
            curve.setdefault("loss", []).append([done, loss_acc / cfg.log_every])
            loss_acc = 0.0
        if cfg.eval.every and done % cfg.eval.every == 0 and done < cfg.optim.steps:
            curve["eval"].append(eval_point(run_eval(cfg.eval.episodes_during), done))
            run.log({"eval/success": curve["eval"][-1]["success"]}, done)
        if run.checkpoint_due(done) or done == cfg.optim.steps or run.halted(done):
            if not finite_output(policy.loss, probe):
                run.stop_non_finite("loss after the update", f"update {done}")
            meta_ = {"step": done, "curve": curve, "loss_acc": loss_acc}
            policy_extra = {**data_info, "step": done, "executor": cfg.eval.executor}
            run.save({"policy": policy}, {"opt": opt}, gens, meta_, None, policy, policy_extra)
            if run.halted(done):
                return run.halt(done)
    results = run_eval(cfg.eval.episodes, cfg.eval.video) if cfg.eval.episodes > 0 else None
    if results:  # the curve ends where TensorBoard's eval/success does
        curve["eval"].append(eval_point(results, cfg.optim.steps))
    title = f"BC h={cfg.policy.chunk_size} on {cfg.dataset.name}, seed {cfg.run.seed}"
    suite = get_suite(meta["env"])
    meta_out = {"executor": cfg.eval.executor, "episodes_per_task": cfg.eval.episodes}
    meta_out |= {"env": meta["env"], "tasks": list(suite.tasks), "envs_per_task": 1}
    meta_out |= {"max_episode_steps": suite.max_episode_steps, "seed_base": EVAL_SEED_BASE}
    extra = {**data_info, "step": cfg.optim.steps, "executor": cfg.eval.executor}
    return run.finish(policy, extra, results, title, meta_out, curve, cfg.optim.steps)


class _UpdateRate:
    """Updates a second over the update steps since the last `rate()` (evaluations and
    checkpoints between them do not count)."""

    def __init__(self) -> None:
        self.seconds, self.updates = 0.0, 0

    def __enter__(self) -> None:
        self.t0 = time.perf_counter()

    def __exit__(self, *exc) -> None:
        self.seconds += time.perf_counter() - self.t0
        self.updates += 1

    def rate(self) -> float:
        rate = self.updates / max(self.seconds, 1e-9)
        self.seconds, self.updates = 0.0, 0
        return rate


def _warn_unused_shared(p: BCPolicyConfig, fields) -> None:
    """A shared `policy.*` setting the family has no field for (e.g. `--policy.loss` for
    ACT, which brings its own), changed from its default, is not used: say so."""
    defaults = BCPolicyConfig()
    unused = [
        k
        for k, v in asdict(p).items()
        if k not in _FAMILY_GROUPS and k not in fields and v != getattr(defaults, k)
    ]
    unused = [k for k in unused if k not in ("family", "obs_features", "task_heads")]
    if unused:
        log.warning(
            "policy.%s not used: the %s family has no such setting",
            ", policy.".join(unused),
            p.family,
        )


def _bc_update(policy, opt, windows, cfg: BCConfig, gen, run, step: int) -> float:
    """One BC gradient step on a fresh batch; a non-finite loss stops the run before the
    step, so the weights on disk stay good."""
    obs, actions, mask = windows.sample(cfg.optim.batch_size, gen)
    loss = policy.loss({"obs": obs, "actions": actions, "mask": mask})
    stats = {"bc/loss": loss.item()}
    bad = clipped_step(policy, opt, loss, cfg.optim.grad_clip)
    if bad is not None:
        stats[bad[0]] = bad[1]
    run.check_finite(stats, f"update {step + 1}")
    policy.after_update()
    return loss.item()


def _evaluate_bc(policy, cfg: BCConfig, env: str, episodes: int, video: int):
    res = evaluate(
        policy,
        env,
        episodes,
        executor=cfg.eval.executor,
        num_workers=cfg.run.num_workers,
        backend=cfg.run.backend,
        ray_address=cfg.run.ray_address,
        video_episodes=video,
        progress=False,
    )
    policy.train()
    return res
