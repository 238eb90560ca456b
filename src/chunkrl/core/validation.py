"""Shared checks for config dataclasses: one line naming the field (`group.field`)."""

from __future__ import annotations

from chunkrl.core.errors import ConfigError


def _name(group: str, name: str) -> str:
    return f"{group}.{name}" if group else name


def require_at_least(
    cfg: object, names: tuple[str, ...] | list[str], group: str = "", minimum: float = 1
) -> None:
    """Raise ConfigError for the first field in `names` below `minimum` (or NaN)."""
    for name in names:
        value = getattr(cfg, name)
        if not value >= minimum:
            raise ConfigError(f"{_name(group, name)} must be >= {minimum}, got {value}")


def require_positive(cfg: object, names: tuple[str, ...] | list[str], group: str = "") -> None:
    """Raise ConfigError for the first field in `names` that is not > 0."""
    for name in names:
        value = getattr(cfg, name)
        if not value > 0:
            raise ConfigError(f"{_name(group, name)} must be > 0, got {value}")
