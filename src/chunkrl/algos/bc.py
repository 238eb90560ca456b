"""Behaviour cloning of a chunk policy from an HDF5 demo dataset.

Readable top to bottom: load demos -> chunk windows -> fit normaliser -> AdamW on a masked
L1 / MSE / Gaussian-NLL loss -> periodic eval and checkpoints -> final policy + eval report.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tqdm import tqdm

from chunkrl.algos.run_dir import start_run
from chunkrl.algos.training_state import latest_state, load_training_state, save_training_state
from chunkrl.core import ConfigError, seed_everything
from chunkrl.core.validation import require_at_least, require_positive
from chunkrl.data import make_chunk_windows, read_episodes
from chunkrl.data.episodes import Episode
from chunkrl.eval import evaluate, write_report
from chunkrl.policies import ChunkPolicy, MLPChunkPolicy, MLPPolicyConfig, save_policy

log = logging.getLogger(__name__)


@dataclass
class BCConfig:
    """`chunkrl train`: behaviour cloning of an MLP chunk policy."""

    dataset: Path = Path("runs/demos/mt10_10.h5")
    """HDF5 demos written by `chunkrl collect`."""
    run_dir: Path = Path("runs/bc")
    """Output folder: config.json, checkpoints/, tb/, eval/, policy.safetensors."""
    chunk_size: int = 4
    """h: actions per predicted chunk."""
    hidden: tuple[int, ...] = (256, 256, 256)
    obs_features: str = ""
    """Extra policy inputs from the raw observation: "" or "metaworld_relative" (hand,
    object and goal position differences)."""
    task_heads: bool = False
    """One output layer per task (actor and value head) on shared hidden layers; needs an
    env whose observation ends with a task one-hot (MetaWorld MT10/MT50)."""
    loss: Literal["mse", "l1", "nll"] = "mse"
    """MSE / L1 on the mean, or Gaussian NLL (also trains the log-std PPO starts from)."""
    steps: int = 20_000
    batch_size: int = 256
    lr: float = 1e-3
    lr_schedule: Literal["cosine", "constant"] = "cosine"
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    init_log_std: float = -1.0
    obs_noise: float = 0.0
    """Std of Gaussian noise added to every training observation, in units of each dimension's
    std over the dataset (the task one-hot stays clean): input-noise augmentation, so the
    policy also sees states a little off the demonstrated paths. 0: off."""
    max_demos_per_task: int | None = None
    """Use only the first N demos of each task (e.g. 2 of a 10-demo file)."""
    seed: int = 0
    eval_every: int = 0
    """Evaluate every N steps during training (0 = only at the end)."""
    eval_episodes: int = 10
    """Episodes per task for the final evaluation (0 = none)."""
    eval_episodes_during: int = 5
    executor: Literal["open_loop", "closed_loop", "temporal_ensemble"] = "open_loop"
    num_workers: int = 2
    """Eval worker processes."""
    checkpoint_every: int = 5_000
    log_every: int = 200
    num_threads: int = 1
    """torch threads for the update (one is fastest for this small MLP)."""
    resume: bool = False
    """Continue from run_dir/checkpoints/last_state.safetensors."""
    overwrite: bool = False
    """Delete an existing run_dir first."""
    halt_at: int | None = None
    """Stop after this step as if killed (after checkpointing): preemptible jobs and tests."""
    video: int = 0
    """MP4s of the first K evaluation episodes per task."""
    progress: bool = True

    def validate(self) -> None:
        require_at_least(
            self,
            ("chunk_size", "steps", "batch_size", "checkpoint_every", "log_every", "num_threads"),
        )
        require_positive(self, ("lr",))
        if self.obs_noise < 0:
            raise ConfigError(f"obs_noise must be >= 0, got {self.obs_noise}")
        require_at_least(self, ("eval_episodes", "eval_every", "video"), minimum=0)
        if self.loss not in ("mse", "l1", "nll"):
            raise ConfigError(f"loss must be mse, l1 or nll, got {self.loss!r}")
        if self.max_demos_per_task is not None:
            require_at_least(self, ("max_demos_per_task",))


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


def bc_loss(policy: ChunkPolicy, obs, actions, mask, kind: str) -> torch.Tensor:
    """Masked loss in normalised action space. `actions` `(B, h, A)`, `mask` `(B, h)`."""
    target = policy.normalizer.normalize_actions(actions)
    m = mask.unsqueeze(-1).float()
    denom = m.sum() * target.shape[-1]
    if kind == "nll":
        dist = policy.distribution(obs)
        return -(dist.log_prob(target) * m).sum() / denom
    pred = policy.mean(obs)
    err = (pred - target).abs() if kind == "l1" else (pred - target) ** 2
    return (err * m).sum() / denom


def lr_at(step: int, cfg: BCConfig) -> float:
    if cfg.lr_schedule == "constant":
        return cfg.lr
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(step, cfg.steps) / cfg.steps))


def train_bc(cfg: BCConfig) -> dict:
    """Train, checkpoint, evaluate. Returns `{"policy": path, "eval": summary | None, ...}`."""
    cfg.validate()
    episodes, meta = read_episodes(cfg.dataset)  # fails before touching run_dir
    episodes = subsample_demos(episodes, cfg.max_demos_per_task)
    start_run(cfg)
    torch.set_num_threads(cfg.num_threads)
    seed_everything(cfg.seed)

    windows = make_chunk_windows(episodes, cfg.chunk_size)
    pcfg = MLPPolicyConfig(
        obs_dim=windows.obs.shape[1],
        action_dim=windows.actions.shape[2],
        chunk_size=cfg.chunk_size,
        hidden=tuple(cfg.hidden),
        obs_features=cfg.obs_features,
        task_heads=cfg.task_heads,
        value_task_heads=cfg.task_heads,
        init_log_std=cfg.init_log_std,
        env=meta["env"],
        tasks=tuple(meta["tasks"]),
    )
    if cfg.task_heads:
        if not _ends_with_onehot(windows.obs, len(pcfg.tasks)):
            raise ConfigError(
                f"task_heads: the observations in {cfg.dataset} do not end with a one-hot over "
                f"its {len(pcfg.tasks)} tasks (a multi-task env such as metaworld/mt10 has one)"
            )
    policy = MLPChunkPolicy(pcfg)
    policy.normalizer.fit(windows.obs, windows.actions[windows.mask])
    params = [p for n, p in policy.named_parameters() if not n.startswith("value_head")]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    start = 0
    if cfg.resume:
        state_meta, _ = load_training_state(
            latest_state(cfg.run_dir), {"policy": policy}, {"opt": opt}, {"batches": gen}
        )
        start = int(state_meta["step"])
        log.info("resumed %s at step %d", cfg.run_dir, start)

    from torch.utils.tensorboard import SummaryWriter

    tb = SummaryWriter(str(cfg.run_dir / "tb"), purge_step=start if start else None)
    ckpt_dir = cfg.run_dir / "checkpoints"
    # recorded in every policy file so `finetune` can find the same demos for its BC buffer
    data_info = {"dataset": str(cfg.dataset), "max_demos_per_task": cfg.max_demos_per_task}

    def checkpoint(step: int) -> None:
        save_training_state(
            ckpt_dir / "last_state.safetensors",
            {"policy": policy},
            {"opt": opt},
            {"batches": gen},
            {"step": step},
        )
        save_policy(policy, ckpt_dir / "last.safetensors", extra={**data_info, "step": step})

    noise_scale = cfg.obs_noise * policy.normalizer.obs_std.clone()
    if pcfg.tasks and _ends_with_onehot(windows.obs, len(pcfg.tasks)):
        noise_scale[-len(pcfg.tasks) :] = 0.0
    n_samples = len(windows)
    log.info("BC on %d windows from %d episodes (%s)", n_samples, len(episodes), cfg.dataset)
    bar = tqdm(
        range(start, cfg.steps), initial=start, total=cfg.steps, desc="bc", disable=not cfg.progress
    )
    t0, loss_acc = time.perf_counter(), 0.0
    policy.train()
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg)
        obs, actions, mask = windows.sample(cfg.batch_size, gen)
        if cfg.obs_noise > 0:
            noise = torch.randn(obs.shape, generator=gen) * noise_scale
            obs = obs + noise
        loss = bc_loss(policy, obs, actions, mask, cfg.loss)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        loss_acc += loss.item()
        done = step + 1
        if done % cfg.log_every == 0:
            sps = cfg.log_every / (time.perf_counter() - t0)
            tb.add_scalar("bc/loss", loss_acc / cfg.log_every, done)
            tb.add_scalar("bc/lr", opt.param_groups[0]["lr"], done)
            tb.add_scalar("perf/updates_per_s", sps, done)
            bar.set_postfix(loss=f"{loss_acc / cfg.log_every:.4f}")
            t0, loss_acc = time.perf_counter(), 0.0
        if cfg.eval_every and done % cfg.eval_every == 0 and done < cfg.steps:
            res = evaluate(
                policy,
                meta["env"],
                cfg.eval_episodes_during,
                executor=cfg.executor,
                num_workers=cfg.num_workers,
                progress=False,
            )
            policy.train()
            tb.add_scalar("eval/success", float(np.mean([r.success for r in res])), done)
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            checkpoint(done)
        if cfg.halt_at is not None and done >= cfg.halt_at:
            checkpoint(done)
            tb.close()
            return {"halted_at": done, "run_dir": str(cfg.run_dir)}
    bar.close()
    final = cfg.run_dir / "policy.safetensors"
    save_policy(policy, final, extra={**data_info, "step": cfg.steps})
    report = None
    if cfg.eval_episodes > 0:
        results = evaluate(
            policy,
            meta["env"],
            cfg.eval_episodes,
            executor=cfg.executor,
            num_workers=cfg.num_workers,
            video_episodes=cfg.video,
            progress=cfg.progress,
        )
        report = write_report(
            results,
            cfg.run_dir / "eval",
            {
                "title": f"BC h={cfg.chunk_size} on {cfg.dataset.name}, seed {cfg.seed}",
                "checkpoint": str(final),
                "executor": cfg.executor,
                "episodes_per_task": cfg.eval_episodes,
            },
        )
        tb.add_scalar("eval/success", report["summary"]["mean"]["success"], cfg.steps)
    tb.close()
    return {"policy": str(final), "run_dir": str(cfg.run_dir), "report": report}
