"""Observation features a policy computes itself from the raw observation.

A feature set is appended to the normalised observation before the network sees it, so a
checkpoint carries everything it needs (no env wrapper to remember at evaluation). The suite
declares its feature sets (`Suite.obs_features`, e.g. MetaWorld's `metaworld_relative`);
training copies the chosen one into `PolicyConfig.obs_feature_spec`, so the checkpoint holds
the spec itself and this module never imports `envs/`. `PolicyConfig.obs_features` names it;
"" means the raw observation only.

A spec is JSON: `{"positions": {name: [lo, hi]}, "pairs": [[a, b], ...], "scale": s}`; the
features are `cat([pos(a) - pos(b) for a, b in pairs]) / scale`. Relative positions help
because scripted experts act on exactly these differences (move toward `object - hand`,
switch phase when it is small); a small MLP given only absolute positions must learn each
subtraction from few demos, and its failures from 10 demos per task are mostly "stops at the
wrong place" (measured in BENCHMARKS.md).
"""

from __future__ import annotations

import torch

from chunkrl.core.errors import ConfigError


def _parse(name: str, spec: dict) -> tuple[list[tuple[slice, slice]], float, int, int]:
    """-> (slice pairs, scale, number of features, the obs_dim the spec reads up to)."""
    where = f"policy.obs_feature_spec (feature set {name!r})"
    try:
        positions = {k: (int(lo), int(hi)) for k, (lo, hi) in spec["positions"].items()}
        pairs = [(str(a), str(b)) for a, b in spec["pairs"]]
        scale = float(spec["scale"])
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(
            f"{where} must be {{'positions': {{name: [lo, hi]}}, 'pairs': [[a, b], ...], "
            f"'scale': s}}; got {spec!r} ({type(e).__name__}: {e})"
        ) from None
    for a, b in pairs:
        for p in (a, b):
            if p not in positions:
                raise ConfigError(f"{where}: pair {[a, b]} names no position {p!r}")
        if positions[a][1] - positions[a][0] != positions[b][1] - positions[b][0]:
            raise ConfigError(f"{where}: positions {a!r} and {b!r} differ in size")
    if not pairs or not scale > 0:
        raise ConfigError(f"{where} needs at least one pair and a scale > 0")
    slices = [(slice(*positions[a]), slice(*positions[b])) for a, b in pairs]
    dim = sum(sa.stop - sa.start for sa, _ in slices)
    needs = max(hi for a, b in pairs for _, hi in (positions[a], positions[b]))
    return slices, scale, dim, needs


class ObsFeatures(torch.nn.Module):
    """Parameter-free feature map; `dim` extra inputs (0 for "")."""

    def __init__(self, name: str, spec: dict, obs_dim: int):
        super().__init__()
        self.name = name
        self._pairs: list[tuple[slice, slice]] = []
        self.dim = 0
        if not name:
            if spec:
                raise ConfigError("policy.obs_feature_spec is set but policy.obs_features is ''")
            return
        if not spec:
            raise ConfigError(
                f"policy.obs_features: unknown feature set {name!r} (policy.obs_feature_spec "
                "is empty; training fills it in from the suite's `obs_features`)"
            )
        self._pairs, self._scale, self.dim, needs = _parse(name, spec)
        if obs_dim < needs:
            raise ConfigError(
                f"policy.obs_features={name!r} reads observation dims up to {needs}, "
                f"but obs_dim is {obs_dim}"
            )

    def forward(self, obs_raw: torch.Tensor, obs_norm: torch.Tensor) -> torch.Tensor:
        if not self._pairs:
            return obs_norm
        diffs = [obs_raw[:, a] - obs_raw[:, b] for a, b in self._pairs]
        return torch.cat([obs_norm, torch.cat(diffs, dim=1) / self._scale], dim=1)
