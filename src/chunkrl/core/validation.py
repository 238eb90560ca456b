"""Shared checks for config dataclasses: one line naming the field (`group.field`)."""

from __future__ import annotations

import math
from pathlib import Path

from chunkrl.core.errors import ConfigError


def _finite(value) -> bool:
    try:
        return math.isfinite(value)
    except OverflowError:  # an int too large for a float
        return False


def as_paths(cfg: object, names: tuple[str, ...]) -> None:
    """Path fields given as `str` (from Python, not the CLI) become `Path`s."""
    for name in names:
        if isinstance(getattr(cfg, name), str):
            setattr(cfg, name, Path(getattr(cfg, name)))


def _name(group: str, name: str) -> str:
    return f"{group}.{name}" if group else name


def require_at_least(
    cfg: object, names: tuple[str, ...] | list[str], group: str = "", minimum: float = 1
) -> None:
    """Raise ConfigError for the first field in `names` below `minimum` (or NaN, or inf)."""
    for name in names:
        value = getattr(cfg, name)
        if not (value >= minimum and _finite(value)):
            raise ConfigError(f"{_name(group, name)} must be >= {minimum}, got {value}")


FLOAT32_MAX = 3.4028234663852886e38


def require_positive(
    cfg: object, names: tuple[str, ...] | list[str], group: str = "", allow_inf: bool = False
) -> None:
    """Raise ConfigError for the first field in `names` that is not a finite number > 0 that
    float32 holds (the tensors it meets are float32; torch fails on a larger one deep in an
    optimiser step) (`allow_inf`: or inf, for a limit that inf turns off, such as a
    gradient-norm clip)."""
    for name in names:
        value = getattr(cfg, name)
        held = _finite(value) and value <= FLOAT32_MAX
        if not (value > 0 and (held or (allow_inf and value == math.inf))):
            what = "a number > 0 (inf: no limit)" if allow_inf else "a finite number > 0"
            raise ConfigError(f"{_name(group, name)} must be {what}, got {value}")


def check_output_parent(path: Path, field: str = "out") -> None:
    """The nearest existing folder above `path` must be a folder, not a file."""
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"{field} {path}: {parent} is a file, not a folder")
            return


def check_output_file(path: Path, overwrite: bool, field: str = "out") -> None:
    """A file to write: under a folder, not itself a folder, not replaced unless asked."""
    check_output_parent(path, field)
    if path.is_dir():
        raise ConfigError(f"{field} {path} is a folder; give the path of a file to write")
    if path.exists() and not overwrite:
        raise ConfigError(f"{field} {path} exists; pass --overwrite to replace it")


def check_output_dir(path: Path, field: str = "out") -> None:
    """A folder to write into: under a folder, not itself a file."""
    check_output_parent(path, field)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{field} {path} is a file; give the path of a folder")


def check_output_folder(path: Path, overwrite: bool, marker: str, what: str, field: str = "out"):
    """A folder to write: not a file; a non-empty one is replaced only when asked and only
    when it is one of ours (it holds `marker`), so --overwrite cannot delete anything else."""
    check_output_dir(path, field)
    if path.exists() and any(path.iterdir()):
        if not overwrite:
            raise ConfigError(f"{field} {path} exists; pass --overwrite to replace it")
        if not (path / marker).exists():
            raise ConfigError(
                f"{field} {path} is not {what} (no {marker}): --overwrite replaces only {what}"
            )
