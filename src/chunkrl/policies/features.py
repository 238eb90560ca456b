"""Observation features a policy computes itself from the raw observation.

A feature set is appended to the normalised observation before the network sees it, so a
checkpoint carries everything it needs (no env wrapper to remember at evaluation). Features
are named in `PolicyConfig.obs_features`; "" means the raw observation only.

`metaworld_relative`: the vectors hand→object, hand→second object, object→goal and
hand→goal, in units of 10 cm. MetaWorld's scripted experts act on exactly these differences
(move toward `object - hand`, switch phase when it is small); a small MLP given only absolute
positions must learn each subtraction from few demos, and its failures from 10 demos per task
are mostly "stops at the wrong place" (measured in BENCHMARKS.md).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from chunkrl.core.errors import ConfigError
from chunkrl.envs.metaworld import POSITION_SLICES


def _metaworld_relative(obs: torch.Tensor) -> torch.Tensor:
    def pos(name: str) -> torch.Tensor:
        lo, hi = POSITION_SLICES[name]
        return obs[:, lo:hi]

    hand, obj, obj2, goal = pos("hand"), pos("object"), pos("object2"), pos("goal")
    return torch.cat([obj - hand, obj2 - hand, goal - obj, goal - hand], dim=1) / 0.1


# name -> (number of features, function (B, obs_dim) -> (B, n)); the minimum obs_dim it reads
OBS_FEATURES: dict[str, tuple[int, int, Callable[[torch.Tensor], torch.Tensor]]] = {
    "metaworld_relative": (12, max(hi for _, hi in POSITION_SLICES.values()), _metaworld_relative),
}


class ObsFeatures(torch.nn.Module):
    """Parameter-free feature map; `dim` extra inputs (0 for "")."""

    def __init__(self, name: str, obs_dim: int):
        super().__init__()
        self.name = name
        if not name:
            self.dim, self._fn = 0, None
            return
        if name not in OBS_FEATURES:
            raise ConfigError(
                f"policy.obs_features: unknown feature set {name!r}; valid: '', "
                + ", ".join(OBS_FEATURES)
            )
        self.dim, needs, self._fn = OBS_FEATURES[name]
        if obs_dim < needs:
            raise ConfigError(
                f"policy.obs_features={name!r} reads observation dims up to {needs}, "
                f"but obs_dim is {obs_dim}"
            )

    def forward(self, obs_raw: torch.Tensor, obs_norm: torch.Tensor) -> torch.Tensor:
        if self._fn is None:
            return obs_norm
        return torch.cat([obs_norm, self._fn(obs_raw)], dim=1)
