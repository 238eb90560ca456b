"""Diffusion policy (Chi et al. 2023) over action chunks, with self-guidance sampling.

DDPM over the chunk `A_0` (h x A, normalised action units): `q(A_k | A_0) = N(sqrt(abar_k)
A_0, (1 - abar_k) I)` with the cosine schedule and `train_steps` steps; the network
`eps(A_k, k, c)` predicts the noise (masked MSE, the family's `loss`). It is conditioned on
the last `obs_history` observations. The env stacks one frame more than that (`obs_frames =
obs_history + 1`, oldest first): the newest `obs_history` frames are the condition `c_t`, the
oldest `obs_history` are `c_{t-1}`, the condition one control step back that self-guidance
(So et al. 2025) uses as its negative:

    eps_hat = (1 + w) * eps(A_k, k, c_t) - w * eps(A_k, k, c_{t-1}),

both conditions in one batched forward pass. `w = 0` is vanilla sampling, exactly (the
negative half of the batch is not even computed). Sampling is DDIM (`eta` 0: deterministic
for a given start noise) or DDPM with `sample_steps` steps, from EMA weights. Two denoisers:
a 1-D conv UNet over time with FiLM conditioning, and an MLP.

`predict` samples with the policy's own generator (`reseed` it for a reproducible
evaluation) and counts network evaluations (rows x calls) in `evaluations`, for compute
accounting.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from chunkrl.core.errors import ConfigError
from chunkrl.core.validation import require_at_least, require_positive
from chunkrl.policies.base import ChunkPolicy, PolicyConfig, masked_step_mean
from chunkrl.policies.checkpoint import register_family


@dataclass
class DiffusionSettings:
    """The family's own knobs (`chunkrl train --policy.diffusion.*`). The defaults are the
    recipe measured on Push-T (the `pusht-dp` preset): an MLP denoiser, DDPM over 30 of the
    100 steps. The UNet is there for larger machines: here its update costs 4-26x the MLP's
    (BENCHMARKS.md, `benchmarks/denoiser_timing.py`), and DDIM-10 scored 0.63 / 0.65 against
    DDPM-30's 0.88 / 0.83 on the same two 60 000-update Push-T policies."""

    denoiser: str = "mlp"
    """"mlp" or "unet" (1-D conv UNet, FiLM)."""
    obs_history: int = 2
    unet_dims: tuple[int, ...] = (64, 128, 256)
    """unet: channels per resolution level."""
    kernel: int = 5
    mlp_hidden: tuple[int, ...] = (512, 512, 512)
    """mlp: hidden widths."""
    time_dim: int = 64
    train_steps: int = 100
    """Diffusion steps of the (cosine) noise schedule."""
    sampler: str = "ddpm"
    """"ddpm" or "ddim"."""
    sample_steps: int = 30
    eta: float = 0.0
    """DDIM's noise (0: deterministic given the start noise)."""
    sg_weight: float = 0.0
    """Self-guidance weight w (0: vanilla)."""
    clip_sample: float = 4.0
    """Predicted clean chunks are clipped to +-this (normalised units)."""
    ema_decay: float = 0.999


SAMPLING_FIELDS = ("sampler", "sample_steps", "eta", "sg_weight")
"""Settings an evaluation may change on a trained policy (`DiffusionPolicy.set_sampling`)."""


@dataclass
class DiffusionPolicyConfig(PolicyConfig, DiffusionSettings):
    raw_obs_dim: int = 0
    """One frame's width (`obs_dim = obs_frames * raw_obs_dim`); filled at training time."""

    def validate(self) -> None:
        super().validate()
        if self.denoiser not in ("unet", "mlp"):
            raise ConfigError(f"policy.denoiser must be 'unet' or 'mlp', got {self.denoiser!r}")
        self._validate_network()
        if self.obs_features or self.task_heads:
            raise ConfigError(
                "policy.obs_features / policy.task_heads: the diffusion family conditions on "
                "the stacked observation frames alone; neither is supported"
            )
        if self.sampler not in ("ddim", "ddpm"):
            raise ConfigError(f"policy.sampler must be 'ddim' or 'ddpm', got {self.sampler!r}")
        require_at_least(self, ("obs_history",), "policy")
        if self.obs_frames != self.obs_history + 1:
            raise ConfigError(
                f"policy.obs_frames must be obs_history + 1 = {self.obs_history + 1} (the "
                f"extra frame is self-guidance's past condition), got {self.obs_frames}"
            )
        if self.raw_obs_dim * self.obs_frames != self.obs_dim:
            raise ConfigError(
                f"policy.obs_dim {self.obs_dim} is not obs_frames {self.obs_frames} x "
                f"raw_obs_dim {self.raw_obs_dim}"
            )
        if not 1 <= self.sample_steps <= self.train_steps:
            raise ConfigError(
                f"policy.sample_steps must be in [1, train_steps={self.train_steps}], "
                f"got {self.sample_steps}"
            )
        require_at_least(self, ("eta", "sg_weight"), "policy", minimum=0)  # NaN and inf too
        require_positive(self, ("clip_sample",), "policy")
        if not 0 <= self.ema_decay < 1:
            raise ConfigError(f"policy.ema_decay must be in [0, 1), got {self.ema_decay}")

    def _validate_network(self) -> None:
        """The denoiser's sizes, before a run folder exists (a bad one would otherwise fail
        at the first update, or give NaN through the time embedding)."""
        require_at_least(self, ("train_steps",), "policy")
        if self.time_dim < 4 or self.time_dim % 2:
            raise ConfigError(f"policy.time_dim must be even and >= 4, got {self.time_dim}")
        widths = self.unet_dims if self.denoiser == "unet" else self.mlp_hidden
        name = "unet_dims" if self.denoiser == "unet" else "mlp_hidden"
        if not widths or min(widths) < 1:
            raise ConfigError(f"policy.{name} must be one or more positive widths, got {widths}")
        if self.denoiser == "mlp":
            return
        if self.kernel < 1 or self.kernel % 2 == 0:
            raise ConfigError(f"policy.kernel must be odd and >= 1, got {self.kernel}")
        levels = len(self.unet_dims)
        if self.chunk_size % 2 ** (levels - 1):
            raise ConfigError(
                f"policy.chunk_size {self.chunk_size} must divide by 2^(levels - 1) = "
                f"{2 ** (levels - 1)} for a {levels}-level UNet (policy.unet_dims)"
            )


def cosine_alpha_bars(steps: int, s: float = 0.008) -> torch.Tensor:
    """abar_k for k = 0..steps-1 (Nichol & Dhariwal 2021), betas clipped at 0.999."""
    t = torch.linspace(0, steps, steps + 1, dtype=torch.float64) / steps
    f = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    betas = torch.clamp(1 - f[1:] / f[:-1], max=0.999)
    return torch.cumprod(1 - betas, 0).float()


def timestep_embedding(k: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(10_000) * torch.arange(half, dtype=torch.float32) / (half - 1))
    args = k.float()[:, None] * freqs[None]
    return torch.cat([args.sin(), args.cos()], 1)


class _ResBlock(nn.Module):
    """Two conv-GroupNorm-Mish layers; FiLM (per-channel scale and bias from the
    condition) after the first; a 1x1 conv on the skip when the width changes."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int):
        super().__init__()
        groups = 8 if c_out % 8 == 0 else 1
        self.conv1 = nn.Sequential(
            nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2),
            nn.GroupNorm(groups, c_out),
            nn.Mish(),
        )
        self.conv2 = nn.Sequential(
            nn.Conv1d(c_out, c_out, kernel, padding=kernel // 2),
            nn.GroupNorm(groups, c_out),
            nn.Mish(),
        )
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        out = self.conv1(x) * (1 + scale) + bias
        return self.conv2(out) + self.skip(x)


class UNet1D(nn.Module):
    """`(B, h, A)` noisy chunk, `(B,)` steps, `(B, C)` condition -> `(B, h, A)` noise.
    Convolves over time; halves the length between levels (h must divide by 2^(levels-1))."""

    def __init__(self, action_dim: int, cond_dim: int, dims, kernel: int, time_dim: int):
        super().__init__()
        self.time_dim = time_dim
        self.time_mlp = nn.Sequential(
            nn.Linear(time_dim, 4 * time_dim), nn.Mish(), nn.Linear(4 * time_dim, time_dim)
        )
        c = time_dim + cond_dim
        widths = [action_dim, *dims]
        self.down = nn.ModuleList()
        for i, (w_in, w_out) in enumerate(zip(widths[:-1], widths[1:])):
            last = i == len(dims) - 1
            pool = nn.Identity() if last else nn.Conv1d(w_out, w_out, 3, stride=2, padding=1)
            self.down.append(
                nn.ModuleList(
                    [_ResBlock(w_in, w_out, c, kernel), _ResBlock(w_out, w_out, c, kernel), pool]
                )
            )
        self.mid = nn.ModuleList([_ResBlock(dims[-1], dims[-1], c, kernel) for _ in range(2)])
        self.up = nn.ModuleList()
        for w_out, w_in in zip(reversed(dims[:-1]), reversed(dims[1:])):
            grow = nn.ConvTranspose1d(w_out, w_out, 4, stride=2, padding=1)
            self.up.append(
                nn.ModuleList(
                    [
                        _ResBlock(2 * w_in, w_out, c, kernel),
                        _ResBlock(w_out, w_out, c, kernel),
                        grow,
                    ]
                )
            )
        self.out = nn.Sequential(
            nn.Conv1d(dims[0], dims[0], kernel, padding=kernel // 2),
            nn.Mish(),
            nn.Conv1d(dims[0], action_dim, 1),
        )

    def forward(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c = torch.cat([self.time_mlp(timestep_embedding(k, self.time_dim)), cond], 1)
        x = x.transpose(1, 2)
        skips = []
        for block1, block2, pool in self.down:
            x = block2(block1(x, c), c)
            skips.append(x)
            x = pool(x)
        for block in self.mid:
            x = block(x, c)
        for block1, block2, grow in self.up:
            x = block2(block1(torch.cat([x, skips.pop()], 1), c), c)
            x = grow(x)
        return self.out(x).transpose(1, 2)


class MLPDenoiser(nn.Module):
    """The flattened noisy chunk, step embedding and condition -> the flattened noise."""

    def __init__(self, chunk_size: int, action_dim: int, cond_dim: int, hidden, time_dim: int):
        super().__init__()
        self.time_dim, self.shape = time_dim, (chunk_size, action_dim)
        layers, width = [], chunk_size * action_dim + time_dim + cond_dim
        for w in hidden:
            layers += [nn.Linear(width, w), nn.Mish()]
            width = w
        self.net = nn.Sequential(*layers, nn.Linear(width, chunk_size * action_dim))

    def forward(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        t = timestep_embedding(k, self.time_dim)
        out = self.net(torch.cat([x.flatten(1), t, cond], 1))
        return out.view(-1, *self.shape)


@register_family
class DiffusionPolicy(ChunkPolicy):
    family = "diffusion"
    config_cls = DiffusionPolicyConfig

    def __init__(self, config: DiffusionPolicyConfig):
        super().__init__(config)
        h, a = config.chunk_size, config.action_dim
        cond_dim = config.obs_history * config.raw_obs_dim
        if config.denoiser == "unet":
            self.net = UNet1D(a, cond_dim, config.unet_dims, config.kernel, config.time_dim)
        else:
            self.net = MLPDenoiser(h, a, cond_dim, config.mlp_hidden, config.time_dim)
        self.ema_net = copy.deepcopy(self.net).requires_grad_(False)
        self.register_buffer("alpha_bars", cosine_alpha_bars(config.train_steps))
        self.register_buffer("ema_updates", torch.zeros((), dtype=torch.long))
        self.sampling = {k: getattr(config, k) for k in SAMPLING_FIELDS}
        self.generator = torch.Generator().manual_seed(0)
        self.evaluations = 0

    # --- conditions ---------------------------------------------------------------------
    def conditions(self, obs_in: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised stacked frames -> (c_t, c_{t-1}): the newest and the oldest
        `obs_history` frames, both in the newest slots' units. Each slot of the stack has
        its own statistics, and the network only ever sees c_t's, so the oldest frames are
        taken back to env units and normalised as c_t's frames are."""
        width = self.config.obs_history * self.config.raw_obs_dim
        mean, std = self.normalizer.obs_mean, self.normalizer.obs_std
        past_raw = obs_in[:, :width] * std[:width] + mean[:width]
        return obs_in[:, -width:], (past_raw - mean[-width:]) / std[-width:]

    # --- training -----------------------------------------------------------------------
    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Masked MSE between the true and the predicted noise at a random step."""
        a0 = self.normalizer.normalize_actions(batch["actions"])
        cond, _ = self.conditions(self.encode_obs(batch["obs"]))
        k = torch.randint(self.config.train_steps, (len(a0),))
        noise = torch.randn_like(a0)
        ab = self.alpha_bars[k].view(-1, 1, 1)
        noisy = ab.sqrt() * a0 + (1 - ab).sqrt() * noise
        return masked_step_mean((self.net(noisy, k, cond) - noise) ** 2, batch["mask"])

    @torch.no_grad()
    def after_update(self) -> None:
        """EMA of the weights; the decay warms up as `(1 + n) / (10 + n)` (diffusers' `EMAModel`
        form, not diffusion_policy's power-0.75 one: both reach the 0.999 cap near 10^4 updates)."""
        n = int(self.ema_updates)
        decay = min(self.config.ema_decay, (1 + n) / (10 + n))
        for p_ema, p in zip(self.ema_net.parameters(), self.net.parameters()):
            p_ema.lerp_(p, 1 - decay)
        for b_ema, b in zip(self.ema_net.buffers(), self.net.buffers()):
            b_ema.copy_(b)
        self.ema_updates += 1

    # --- sampling -----------------------------------------------------------------------
    def set_sampling(self, **settings) -> None:
        """Change `sampler`, `sample_steps`, `eta` or `sg_weight` for later `predict`s."""
        unknown = set(settings) - set(SAMPLING_FIELDS)
        if unknown:
            raise ConfigError(f"unknown sampling settings: {', '.join(sorted(unknown))}")
        trial = {**self.sampling, **{k: v for k, v in settings.items() if v is not None}}
        probe = copy.copy(self.config)
        for k, v in trial.items():
            setattr(probe, k, v)
        probe.validate()
        self.sampling = trial

    def reseed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))

    def guided_eps(self, x, k: int, cond, past, w: float) -> torch.Tensor:
        """Self-guided noise estimate; both conditions in one batched call when w > 0."""
        net = self.ema_net
        steps = torch.full((len(x),), k, dtype=torch.long)
        if w == 0:
            self.evaluations += len(x)
            return net(x, steps, cond)
        both = net(torch.cat([x, x]), torch.cat([steps, steps]), torch.cat([cond, past]))
        self.evaluations += 2 * len(x)
        pos, neg = both.chunk(2)
        return (1 + w) * pos - w * neg

    def schedule(self) -> list[int]:
        """The denoising steps, highest first."""
        total, n = self.config.train_steps, int(self.sampling["sample_steps"])
        return [int(k) for k in np.linspace(total - 1, 0, n).round().astype(int)]

    @torch.no_grad()
    def sample(self, obs_in: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """Encoded stacked obs `(B, input_dim)` -> normalised chunks `(B, h, A)`."""
        s = self.sampling
        cond, past = self.conditions(obs_in)
        shape = (len(obs_in), self.config.chunk_size, self.config.action_dim)
        x = torch.randn(shape, generator=self.generator) if noise is None else noise.clone()
        ks = self.schedule()
        clip = self.config.clip_sample
        for i, k in enumerate(ks):
            prev = ks[i + 1] if i + 1 < len(ks) else -1
            ab = self.alpha_bars[k]
            ab_prev = self.alpha_bars[prev] if prev >= 0 else torch.tensor(1.0)
            eps = self.guided_eps(x, k, cond, past, float(s["sg_weight"]))
            x0 = ((x - (1 - ab).sqrt() * eps) / ab.sqrt()).clamp(-clip, clip)
            eps = (x - ab.sqrt() * x0) / (1 - ab).sqrt()  # consistent with the clipped x0
            eta = float(s["eta"]) if s["sampler"] == "ddim" else 1.0
            sigma = eta * ((1 - ab_prev) / (1 - ab) * (1 - ab / ab_prev)).clamp(min=0).sqrt()
            x = ab_prev.sqrt() * x0 + (1 - ab_prev - sigma**2).clamp(min=0).sqrt() * eps
            if prev >= 0 and sigma > 0:
                x = x + sigma * torch.randn(shape, generator=self.generator)
        return x

    def mean_chunk(self, obs_in: torch.Tensor, task: torch.Tensor | None = None) -> torch.Tensor:
        """A sampled chunk (a diffusion policy has no closed-form mean)."""
        return self.sample(obs_in)

    @torch.no_grad()
    def predict(self, obs, deterministic: bool = True) -> np.ndarray:
        """Env-space chunks `(B, h, A)`, sampled whatever `deterministic` says: the sampler
        draws the start noise (and DDPM's noise) from the policy's own generator, so a run of
        calls is reproducible after `reseed`, and DDIM with eta 0 is fixed given that noise."""
        chunk = self.sample(self.encode_obs(self.obs_tensor(obs)))
        return self.normalizer.unnormalize_actions(chunk).numpy()
