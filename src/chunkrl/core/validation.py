"""Shared checks for config dataclasses: one line naming the field."""

from __future__ import annotations

from chunkrl.core.errors import ConfigError


def require_at_least(cfg: object, names: tuple[str, ...] | list[str], minimum: float = 1) -> None:
    """Raise ConfigError for the first field in `names` below `minimum`."""
    for name in names:
        value = getattr(cfg, name)
        if value < minimum:
            raise ConfigError(f"{name} must be >= {minimum}, got {value}")


def require_positive(cfg: object, names: tuple[str, ...] | list[str]) -> None:
    """Raise ConfigError for the first field in `names` that is not > 0."""
    for name in names:
        value = getattr(cfg, name)
        if not value > 0:
            raise ConfigError(f"{name} must be > 0, got {value}")
