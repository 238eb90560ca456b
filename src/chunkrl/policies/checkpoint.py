"""Policy checkpoints: one safetensors file holding weights, normaliser and config.

A file holds either a plain `ChunkPolicy` (what BC writes) or an `ActorCritic` (what PPO
writes: the policy plus its Gaussian and value heads, and the wrapper's settings). The
metadata (format, family, config, `actor_critic` settings or null, extra) is stored inside
the safetensors file, so it loads alone, and also written beside it as `<name>.json` for
people to read. Writes are atomic. No pickle.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, TypeVar

import torch

from chunkrl.core.errors import CheckpointError, ChunkRLError
from chunkrl.core.io import (
    WriteBehind,
    atomic_write_json,
    load_tensors,
    require_finite,
    save_tensors,
)
from chunkrl.core.plugins import plugin_hint
from chunkrl.policies.actor_critic import ActorCritic
from chunkrl.policies.base import ChunkPolicy

FORMAT = "chunkrl.policy.v2"
FAMILIES: dict[str, type[ChunkPolicy]] = {}
"""Family name -> policy class; filled by `register_family`."""

P = TypeVar("P", bound=type[ChunkPolicy])


def register_family(cls: P) -> P:
    """Class decorator: make a `ChunkPolicy` subclass loadable by its `family` name."""
    known = FAMILIES.get(cls.family)
    if not cls.family or (known is not None and known is not cls):
        raise ValueError(f"policy family name {cls.family!r} is empty or already registered")
    FAMILIES[cls.family] = cls
    return cls


def build_policy(family: str, config: dict[str, Any]) -> ChunkPolicy:
    """A fresh policy of a registered family from its config as saved (JSON lists -> tuples)."""
    if family not in FAMILIES:
        raise CheckpointError(
            f"unknown policy family {family!r}; known: {', '.join(FAMILIES)}{plugin_hint()}"
        )
    cls = FAMILIES[family]
    unknown = set(config) - set(cls.config_cls.__dataclass_fields__)
    if unknown:
        raise CheckpointError(f"policy config has unknown fields: {', '.join(sorted(unknown))}")
    cfg = {k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}
    return cls(cls.config_cls(**cfg))


def save_policy(
    module: ChunkPolicy | ActorCritic,
    path: str | os.PathLike,
    extra: dict | None = None,
    writer: WriteBehind | None = None,
) -> None:
    """Write `path` (.safetensors) and a readable `path.with_suffix('.json')` (`writer`: in
    the background, see `WriteBehind`)."""
    path = Path(path)
    policy = module.policy if isinstance(module, ActorCritic) else module
    meta = {
        "format": FORMAT,
        "family": policy.family,
        "config": policy.config.to_dict(),
        "actor_critic": module.settings() if isinstance(module, ActorCritic) else None,
        "extra": extra or {},
    }
    save_tensors(path, module.state_dict(), meta, writer)
    atomic_write_json(path.with_suffix(".json"), meta, writer)


def load_policy(path: str | os.PathLike) -> ChunkPolicy | ActorCritic:
    """What `save_policy` wrote, from its safetensors file alone, in eval mode: an
    `ActorCritic` when the file has heads, else the plain `ChunkPolicy`."""
    tensors, meta = _read(path)
    module = _build(path, meta)
    if meta.get("actor_critic") is not None:
        module = _wrap(path, module, meta["actor_critic"])
    return _restore(module, tensors, path)


def load_actor_critic(path: str | os.PathLike, **settings) -> ActorCritic:
    """An `ActorCritic` from either kind of file, in eval mode. A plain policy gets fresh
    heads built with `settings` (`ActorCritic`'s keyword arguments); a file with heads keeps
    its own, and `settings` may change only `trainable` (asking for other heads is an
    error rather than silently ignored)."""
    tensors, meta = _read(path)
    stored = meta.get("actor_critic")
    if stored is None:
        return ActorCritic(_restore(_build(path, meta), tensors, path), **settings).eval()
    clash = [
        f"{k}={stored[k]!r} (asked for {v!r})"
        for k, v in settings.items()
        if k in stored and k != "trainable" and _canonical(v) != _canonical(stored[k])
    ]
    if clash:
        raise CheckpointError(
            f"checkpoint {path} already has RL heads with {', '.join(clash)} — start from the "
            "plain policy it was fine-tuned from to get other heads"
        )
    return _restore(_wrap(path, _build(path, meta), {**stored, **settings}), tensors, path)


def _read(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors, meta = load_tensors(path)
    fmt = meta.get("format")
    if fmt == "chunkrl.policy.v1":
        raise CheckpointError(
            f"checkpoint {path} was written by an older chunkrl ({fmt}); retrain the policy"
        )
    if fmt != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not a chunkrl policy (format {fmt!r})")
    require_finite(tensors, path)
    return tensors, meta


def _build(path, meta: dict[str, Any]) -> ChunkPolicy:
    """The file's policy, freshly initialised (weights not loaded yet)."""
    try:
        return build_policy(meta.get("family", ""), meta.get("config") or {})
    # TypeError, ValueError, AttributeError: a config field of the wrong kind or shape
    except (ChunkRLError, TypeError, ValueError, AttributeError) as e:
        raise CheckpointError(f"checkpoint {path}: {e}") from None


def _wrap(path, policy: ChunkPolicy, settings: dict[str, Any]) -> ActorCritic:
    """`policy` inside the RL heads a file's `actor_critic` settings describe."""
    try:
        return ActorCritic(policy, **{k: _canonical(v) for k, v in settings.items()})
    # AttributeError: not an object; ValueError: a number that is text
    except (ChunkRLError, TypeError, ValueError, AttributeError) as e:
        raise CheckpointError(f"checkpoint {path}: bad actor_critic settings ({e})") from None


def _restore(module: torch.nn.Module, tensors: dict[str, torch.Tensor], path):
    try:
        module.load_state_dict(tensors)
    except RuntimeError as e:
        raise CheckpointError(
            f"checkpoint {path} does not match its config: {' '.join(str(e).split())[:400]}"
        ) from None
    for name, value in module.named_buffers():  # a std of 0 gives inf, a negative one flips
        if name.split(".")[-1] in ("obs_std", "act_std") and not (value > 0).all():
            raise CheckpointError(f"checkpoint {path}: {name} has values <= 0")
    return module.eval()


def _canonical(value: Any) -> Any:
    """JSON gives lists where the settings hold tuples."""
    return tuple(value) if isinstance(value, list) else value
