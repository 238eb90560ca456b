"""Training-state checkpoints for resume: modules, optimisers, RNGs and counters in one
safetensors file (+ JSON metadata inside it). Written atomically; never pickled."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from chunkrl.core.errors import CheckpointError
from chunkrl.core.io import WriteBehind, load_tensors, require_finite, save_tensors
from chunkrl.policies.heads import GaussianChunkHead


def adamw(params, **kwargs) -> torch.optim.AdamW:
    """AdamW with its multi-tensor (foreach) kernels. On CPU torch defaults to one tensor at
    a time; foreach gives the same bits (tests/test_rl_parts.py: weight decay, two learning
    rates, clipped gradients) in fewer, larger kernels. The fused kernel is faster still but rounds
    differently, so it would move every stored result."""
    return torch.optim.AdamW(params, foreach=True, **kwargs)


def clipped_step(
    module: nn.Module,
    opt: torch.optim.Optimizer,
    loss: torch.Tensor,
    max_norm: float,
    loss_name: str = "loss/total",
) -> tuple[str, float] | None:
    """One optimiser step on `loss` with the gradient norm clipped to `max_norm`. A non-finite
    loss or gradient norm takes no step and comes back as (`loss_name` or "grad_norm", value),
    so the caller can stop the run while the weights (and the last checkpoint) are good."""
    opt.zero_grad(set_to_none=True)
    if not torch.isfinite(loss):
        return loss_name, loss.item()
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(module.parameters(), max_norm)
    if not torch.isfinite(norm):
        return "grad_norm", norm.item()
    try:
        opt.step()
    except RuntimeError as e:  # AdamW's step overflowed float32 (a learning rate near 1e38)
        if "overflow" not in str(e):
            raise
        return "optimizer step", math.inf
    for part in module.modules():
        if isinstance(part, GaussianChunkHead):
            part.keep_in_range()
    return None


def save_training_state(
    path: str | os.PathLike,
    modules: dict[str, nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    generators: dict[str, torch.Generator],
    meta: dict[str, Any],
    extra_tensors: dict[str, torch.Tensor] | None = None,
    writer: WriteBehind | None = None,
) -> None:
    """One safetensors file; `writer`: write it in the background (see `WriteBehind`)."""
    tensors: dict[str, torch.Tensor] = {}
    opt_meta = {}
    for name, m in modules.items():
        tensors.update({f"module.{name}.{k}": v for k, v in m.state_dict().items()})
    for name, opt in optimizers.items():
        sd = opt.state_dict()
        for pid, st in sd["state"].items():
            for k, v in st.items():
                tensors[f"optim.{name}.{pid}.{k}"] = torch.as_tensor(v)
        opt_meta[name] = sd["param_groups"]
    for name, g in generators.items():
        tensors[f"generator.{name}"] = g.get_state()
    for k, v in (extra_tensors or {}).items():
        tensors[f"extra.{k}"] = v
    counts = {name: sum(k.startswith(f"optim.{name}.") for k in tensors) for name in optimizers}
    meta = {"format": "chunkrl.train_state.v1", "optim": opt_meta, "optim_tensors": counts, **meta}
    save_tensors(path, tensors, meta, writer)


def load_training_state(
    path: str | os.PathLike,
    modules: dict[str, nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    generators: dict[str, torch.Generator],
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Restore in place; returns the metadata and the extra tensors."""
    tensors, meta = load_tensors(path)
    if meta.get("format") != "chunkrl.train_state.v1":
        raise CheckpointError(f"{path} is not a chunkrl training state")
    require_finite({k: v for k, v in tensors.items() if k.startswith(("module.", "optim."))}, path)
    for name, want in (meta.get("optim_tensors") or {}).items():  # older states: no count
        got = sum(k.startswith(f"optim.{name}.") for k in tensors)
        if got != want:
            raise CheckpointError(
                f"training state {path} holds {got} of its {want} optimiser tensors of {name!r}"
            )
    try:
        for name, m in modules.items():
            p = f"module.{name}."
            m.load_state_dict({k[len(p) :]: v for k, v in tensors.items() if k.startswith(p)})
        for name, opt in optimizers.items():
            p = f"optim.{name}."
            state: dict[int, dict[str, torch.Tensor]] = {}
            for k, v in tensors.items():
                if k.startswith(p):
                    pid, key = k[len(p) :].split(".", 1)
                    state.setdefault(int(pid), {})[key] = v
            _check_optimizer_shapes(opt, state, name)
            opt.load_state_dict({"state": state, "param_groups": meta["optim"][name]})
        for name, g in generators.items():
            g.set_state(tensors[f"generator.{name}"])
    except (KeyError, RuntimeError, ValueError) as e:
        raise CheckpointError(
            f"training state {path} does not match this run: {' '.join(str(e).split())[:300]}"
        ) from None
    extra = {k[6:]: v for k, v in tensors.items() if k.startswith("extra.")}
    return meta, extra


def _check_optimizer_shapes(opt, state: dict[int, dict[str, torch.Tensor]], name: str) -> None:
    """Each stored moment has its parameter's shape (torch would fail at the next step)."""
    params = [p for group in opt.param_groups for p in group["params"]]
    for pid, moments in state.items():
        if not 0 <= pid < len(params):
            raise ValueError(f"optim.{name}.{pid}: the optimiser has {len(params)} parameters")
        for key, v in moments.items():
            if v.dim() > 0 and v.shape != params[pid].shape:
                raise ValueError(
                    f"optim.{name}.{pid}.{key} has shape {tuple(v.shape)}, its parameter "
                    f"{tuple(params[pid].shape)}"
                )


def latest_state(run_dir: str | os.PathLike) -> Path | None:
    p = Path(run_dir) / "checkpoints" / "last_state.safetensors"
    return p if p.exists() else None
