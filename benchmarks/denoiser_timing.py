"""What the diffusion family's denoisers cost on this CPU, at Push-T's sizes: a training update
(batch 256) and one sampled chunk at batch 1 (DDPM-30, the table's sampler), on one thread.

    .venv/bin/python benchmarks/denoiser_timing.py --out benchmarks/results/denoiser_timing.json

The `pusht-dp` preset's policy with its MLP denoiser swapped for the UNet at three sizes. An
update is BC's step (the trainers' AdamW with the preset's weight decay, the loss, the clipped
step, the EMA update) on a random batch: drawing the batch from the dataset is not timed.
Median of `--repeats` timed calls after two warm-up calls. Parameters: the denoiser's own (its
EMA copy not counted).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict, replace
from datetime import date
from pathlib import Path

import numpy as np
import torch

from chunkrl.algos import BC_PRESETS
from chunkrl.algos.training_state import adamw, clipped_step
from chunkrl.envs import space_sizes
from chunkrl.policies.diffusion import DiffusionPolicy, DiffusionPolicyConfig

DENOISERS = {
    "mlp 3 x 512 (pusht-dp)": {"denoiser": "mlp"},
    "unet 64/128/256 (the family's UNet sizes)": {"denoiser": "unet", "unet_dims": (64, 128, 256)},
    "unet 32/64/128": {"denoiser": "unet", "unet_dims": (32, 64, 128)},
    "unet 32/64": {"denoiser": "unet", "unet_dims": (32, 64)},
}


def median_ms(fn, repeats: int) -> float:
    for _ in range(2):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return round(1000 * float(np.median(times)), 2)


def time_denoiser(fields: dict, repeats: int) -> dict:
    preset = BC_PRESETS["pusht-dp"]
    settings = replace(preset.policy.diffusion, **fields)
    sizes = space_sizes("pusht/pusht")
    frames = settings.obs_history + 1
    cfg = DiffusionPolicyConfig(
        obs_dim=frames * sizes["obs"],
        action_dim=sizes["actions"],
        chunk_size=preset.policy.chunk_size,
        obs_frames=frames,
        raw_obs_dim=sizes["obs"],
        **asdict(settings),
    )
    policy = DiffusionPolicy(cfg)
    opt = adamw(policy.parameters(), lr=preset.optim.lr, weight_decay=preset.optim.weight_decay)
    batch = {
        "obs": torch.randn(preset.optim.batch_size, cfg.obs_dim),
        "actions": torch.randn(preset.optim.batch_size, cfg.chunk_size, cfg.action_dim),
        "mask": torch.ones(preset.optim.batch_size, cfg.chunk_size),
    }

    def update():
        clipped_step(policy, opt, policy.loss(batch), preset.optim.grad_clip)
        policy.after_update()

    obs = torch.randn(1, cfg.obs_dim)
    with torch.no_grad():
        chunk_ms = median_ms(lambda: policy.mean(obs), repeats)
    return {
        "parameters": sum(p.numel() for p in policy.net.parameters()),
        "update_ms": median_ms(update, repeats),
        "chunk_ms": chunk_ms,
        "sampler": f"{settings.sampler}-{settings.sample_steps}",
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    rows = {}
    for name, fields in DENOISERS.items():
        rows[name] = time_denoiser(fields, args.repeats)
        print(f"{name:40s} {json.dumps(rows[name])}")
    mlp = rows["mlp 3 x 512 (pusht-dp)"]["update_ms"]
    updates = BC_PRESETS["pusht-dp"].optim.steps
    for row in rows.values():
        row["update_over_mlp"] = round(row["update_ms"] / mlp, 2)
        row["hours_for_the_presets_updates"] = round(updates * row["update_ms"] / 3.6e6, 2)
    record = {
        "rows": rows,
        "threads": 1,
        "cores": os.cpu_count(),
        "date": date.today().isoformat(),
    }
    if args.out:
        args.out.write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    main()
