"""Policy checkpoints: one safetensors file holding weights, normaliser and config.

The config JSON is stored in the safetensors metadata (so the file loads alone) and also
written beside it as `<name>.json` for people to read. Writes are atomic. No pickle.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save as st_save

from chunkrl.core.errors import CheckpointError
from chunkrl.core.io import atomic_write_bytes, atomic_write_json
from chunkrl.policies.base import ChunkPolicy
from chunkrl.policies.mlp import MLPChunkPolicy

FAMILIES: dict[str, type[ChunkPolicy]] = {MLPChunkPolicy.family: MLPChunkPolicy}
FORMAT = "chunkrl.policy.v1"


def build_policy(family: str, config: dict[str, Any]) -> ChunkPolicy:
    if family not in FAMILIES:
        raise CheckpointError(f"unknown policy family {family!r}; known: {', '.join(FAMILIES)}")
    cls = FAMILIES[family]
    fields = cls.config_cls.__dataclass_fields__
    unknown = set(config) - set(fields)
    if unknown:
        raise CheckpointError(f"policy config has unknown fields: {', '.join(sorted(unknown))}")
    cfg = {k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}
    return cls(cls.config_cls(**cfg))


def save_tensors(
    path: str | os.PathLike, tensors: dict[str, torch.Tensor], meta: dict[str, Any]
) -> None:
    """Atomically write tensors plus JSON metadata as one safetensors file."""
    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    atomic_write_bytes(path, st_save(tensors, metadata={"chunkrl": json.dumps(meta)}))


def load_tensors(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = json.loads((f.metadata() or {}).get("chunkrl", "null"))
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # safetensors raises several types for truncated/garbled files
        raise CheckpointError(
            f"checkpoint {path} is corrupt or not a safetensors file ({e})"
        ) from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"checkpoint {path} has no chunkrl metadata")
    return tensors, meta


def save_policy(policy: ChunkPolicy, path: str | os.PathLike, extra: dict | None = None) -> None:
    """Write `path` (.safetensors) and a readable `path.with_suffix('.json')`."""
    path = Path(path)
    meta = {
        "format": FORMAT,
        "family": policy.family,
        "config": policy.config.to_dict(),
        "extra": extra or {},
    }
    save_tensors(path, policy.state_dict(), meta)
    atomic_write_json(path.with_suffix(".json"), meta)


def load_policy(path: str | os.PathLike) -> ChunkPolicy:
    """Load a policy from its safetensors file alone."""
    tensors, meta = load_tensors(path)
    if meta.get("format") != FORMAT:
        raise CheckpointError(
            f"checkpoint {path} is not a chunkrl policy (format {meta.get('format')!r})"
        )
    policy = build_policy(meta["family"], meta["config"])
    try:
        policy.load_state_dict(tensors)
    except RuntimeError as e:
        raise CheckpointError(
            f"checkpoint {path} does not match its config: {str(e).splitlines()[0]}"
        ) from None
    policy.eval()
    return policy
