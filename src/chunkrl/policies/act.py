"""ACT (Zhao et al. 2023): a transformer encoder-decoder over observation tokens that
decodes a whole action chunk from `h` learned queries, trained as a conditional VAE.

Tokens: the latent `z` and one token per named observation group (`token_slices`, from the
suite's `obs_groups`, else its `obs_slices`; ALOHA's: the joint positions, and the scene's
object slots with the task one-hot), plus one for the policy's extra features if it has any.
Each token is its group projected to `d_model` plus a learned position embedding; image
features would be more tokens in the same list.
Training (`loss`): a CVAE encoder reads `[CLS, state, a_1..a_h]` and gives `q(z | a, o)`;
the loss is the masked L1 between predicted and demonstrated chunks plus
`kl_weight * KL(q || N(0, I))`. At inference `z = 0` (the prior's mean), so `mean_chunk` is
deterministic and the policy can be the mean of ACT-RL's Gaussian.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn

from chunkrl.core.errors import ConfigError
from chunkrl.policies.base import ChunkPolicy, PolicyConfig, masked_step_mean
from chunkrl.policies.checkpoint import register_family


@dataclass
class ACTSettings:
    """The family's own knobs (`chunkrl train --policy.act.*`)."""

    d_model: int = 256
    heads: int = 8
    enc_layers: int = 4
    dec_layers: int = 1
    ff_dim: int = 1024
    dropout: float = 0.1
    latent_dim: int = 32
    cvae: bool = True
    """Train with the CVAE encoder (False: z is always 0, plain L1 regression)."""
    kl_weight: float = 10.0
    """beta_KL (ACT's default)."""
    action_patch: int = 1
    """Consecutive actions per token, in the CVAE encoder's input and the decoder's queries
    (`h / action_patch` queries, each decoding that many actions): 1 is ACT as published."""


@dataclass
class ACTPolicyConfig(PolicyConfig, ACTSettings):
    token_slices: dict[str, list[int]] = field(default_factory=dict)
    """Observation group -> `[lo, hi)` columns, one token each ({} : the whole observation
    as one token). Filled from the suite's `obs_groups` (else `obs_slices`) at training time."""

    def validate(self) -> None:
        super().validate()
        for name in ("d_model", "heads", "enc_layers", "dec_layers", "ff_dim", "latent_dim"):
            if getattr(self, name) < 1:
                raise ConfigError(f"policy.{name} must be >= 1, got {getattr(self, name)}")
        if self.action_patch < 1 or self.chunk_size % self.action_patch:
            raise ConfigError(
                f"policy.action_patch {self.action_patch} must divide chunk_size {self.chunk_size}"
            )
        if self.d_model % self.heads:
            raise ConfigError(
                f"policy.d_model {self.d_model} is not divisible by heads {self.heads}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"policy.dropout must be in [0, 1), got {self.dropout}")
        if not 0 <= self.kl_weight < math.inf:
            raise ConfigError(
                f"policy.kl_weight must be a finite number >= 0, got {self.kl_weight}"
            )
        if self.task_heads:
            raise ConfigError(
                "policy.task_heads: the ACT family has one action head for all tasks (a "
                "suite's task one-hot reaches it through its tokens); not supported"
            )
        for name, (lo, hi) in self.token_slices.items():
            if not 0 <= lo < hi <= self.obs_dim:
                raise ConfigError(
                    f"policy.token_slices[{name!r}] = [{lo}, {hi}) is outside the "
                    f"{self.obs_dim}-d observation"
                )


def _encoder(cfg: ACTPolicyConfig, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(
        cfg.d_model, cfg.heads, cfg.ff_dim, cfg.dropout, batch_first=True, norm_first=True
    )
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


@register_family
class ACTPolicy(ChunkPolicy):
    family = "act"
    config_cls = ACTPolicyConfig

    def __init__(self, config: ACTPolicyConfig):
        super().__init__(config)
        d, p = config.d_model, config.action_patch
        n_patches = config.chunk_size // p
        slices = config.token_slices or {"obs": [0, config.obs_dim]}
        self.slices = [tuple(v) for v in slices.values()]
        if self.input_dim > config.obs_dim:  # the policy's features: one more token
            self.slices.append((config.obs_dim, self.input_dim))
        self.token_proj = nn.ModuleList(nn.Linear(hi - lo, d) for lo, hi in self.slices)
        self.latent_proj = nn.Linear(config.latent_dim, d)
        self.pos = nn.Parameter(torch.randn(1 + len(self.slices), d) * 0.02)
        self.encoder = _encoder(config, config.enc_layers)
        dec = nn.TransformerDecoderLayer(
            d, config.heads, config.ff_dim, config.dropout, batch_first=True, norm_first=True
        )
        self.decoder = nn.TransformerDecoder(dec, config.dec_layers)
        self.queries = nn.Parameter(torch.randn(n_patches, d) * 0.02)
        self.norm = nn.LayerNorm(d)
        self.action_head = nn.Linear(d, p * config.action_dim)
        if config.cvae:  # q(z | actions, obs): used in training only
            self.cvae_cls = nn.Parameter(torch.randn(1, d) * 0.02)
            self.cvae_state = nn.Linear(self.input_dim, d)
            self.cvae_action = nn.Linear(p * config.action_dim, d)
            self.cvae_pos = nn.Parameter(torch.randn(2 + n_patches, d) * 0.02)
            self.cvae_encoder = _encoder(config, config.enc_layers)
            self.cvae_out = nn.Linear(d, 2 * config.latent_dim)

    # --- the network --------------------------------------------------------------------
    def tokens(self, obs_in: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Encoded obs `(B, input_dim)` and latent `(B, latent_dim)` -> tokens `(B, T, d)`."""
        toks = [self.latent_proj(z)]
        toks += [proj(obs_in[:, lo:hi]) for proj, (lo, hi) in zip(self.token_proj, self.slices)]
        return torch.stack(toks, 1) + self.pos

    def decode(self, obs_in: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """-> the decoder's output features `(B, h / action_patch, d)`."""
        memory = self.encoder(self.tokens(obs_in, z))
        tgt = self.queries.expand(len(obs_in), -1, -1)
        return self.norm(self.decoder(tgt, memory))

    def head_features(self, obs_in: torch.Tensor) -> torch.Tensor:
        """What the action head reads at inference (z = 0): `(B, h / action_patch, d)`."""
        return self.decode(obs_in, obs_in.new_zeros(len(obs_in), self.config.latent_dim))

    def action_chunk(self, features: torch.Tensor) -> torch.Tensor:
        """The action head on decoder features -> normalised chunk `(B, h, A)`."""
        return self.action_head(features).view(len(features), -1, self.config.action_dim)

    def mean_chunk(self, obs_in: torch.Tensor, task: torch.Tensor | None = None) -> torch.Tensor:
        return self.action_chunk(self.head_features(obs_in))

    def posterior(
        self, obs_in: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`q(z | a, o)`: normalised chunk `(B, h, A)` with `mask` `(B, h)` -> (mu, logvar)."""
        b, p = len(obs_in), self.config.action_patch
        patches = actions.reshape(b, -1, p * actions.shape[-1])
        seq = torch.cat(
            [
                self.cvae_cls.expand(b, 1, -1),
                self.cvae_state(obs_in)[:, None],
                self.cvae_action(patches),
            ],
            1,
        )
        # True: ignore (a patch wholly past the episode's end)
        pad = torch.cat([mask.new_zeros(b, 2), ~mask.view(b, -1, p).any(-1)], 1)
        out = self.cvae_encoder(seq + self.cvae_pos, src_key_padding_mask=pad)
        mu, logvar = self.cvae_out(out[:, 0]).chunk(2, -1)
        return mu, logvar

    # --- BC -----------------------------------------------------------------------------
    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Masked L1 on the normalised chunk + `kl_weight * KL(q(z|a,o) || N(0, I))`
        (summed over latent dims, averaged over the batch, as ACT)."""
        return sum(self.loss_terms(batch).values())

    def loss_terms(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        obs_in = self.encode_obs(batch["obs"])
        target = self.normalizer.normalize_actions(batch["actions"])
        mask = batch["mask"]
        if self.config.cvae:
            mu, logvar = self.posterior(obs_in, target, mask)
            z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
            kl = (-0.5 * (1 + logvar - mu**2 - logvar.exp())).sum(1).mean()
        else:
            z = obs_in.new_zeros(len(obs_in), self.config.latent_dim)
            kl = obs_in.new_zeros(())
        pred = self.action_chunk(self.decode(obs_in, z))
        l1 = masked_step_mean((pred - target).abs(), mask)
        return {"l1": l1, "kl": self.config.kl_weight * kl}
