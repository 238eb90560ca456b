"""What one PPO update (an iteration's epochs of minibatch steps, self-BC and KL anchor
included) costs with torch's default AdamW on CPU and with the trainers' multi-tensor one.

    .venv/bin/python benchmarks/update_timing.py --init runs/bench/sft_mt10_seed0/policy.safetensors

The `mt10-500k` preset's update on a batch of its size (40 active envs x 16 chunks; obs and
chunks drawn from the checkpoint's expert demos, advantages and returns random), on every
core as inside a run. The two optimisers alternate, `--repeats` times each, from the same
weights; the script checks that they end on the same weights bit for bit, and lists the torch
ops that take an update's CPU time (profiler, self time). Run it with nothing else on the
machine.
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import time
from dataclasses import replace
from datetime import date
from pathlib import Path

import numpy as np
import torch

from chunkrl.algos import PPO_PRESETS
from chunkrl.algos.demo_buffer import DemoBuffer
from chunkrl.algos.ppo_setup import load_inputs
from chunkrl.algos.ppo_update import KLAnchor, SelfBC, ppo_update
from chunkrl.algos.training_state import adamw
from chunkrl.policies import GaussianChunkHead

PRESET = "mt10-500k"


def make_batch(ac, buffer: DemoBuffer, n: int, k: int, gen: torch.Generator) -> dict:
    """A rollout-sized batch of demo observations with the policy's own chunk samples."""
    obs, _, _ = buffer.sample(n, gen)
    with torch.no_grad():
        dist = ac.distribution(obs, k)
        chunks = dist.sample()
        logp = GaussianChunkHead.log_prob(dist, chunks)
        values = ac.value(obs)
    return {
        "obs": obs,
        "chunks": chunks,
        "logp": logp,
        "values": values,
        "adv": torch.randn(n, generator=gen),
        "ret": values + torch.randn(n, generator=gen),
    }


def time_updates(ac0, optimiser: str, batch, buffer, cfg, iterations: int) -> tuple[float, list]:
    """Seconds per update over `iterations` updates from `ac0`'s weights, and the weights."""
    ac = copy.deepcopy(ac0).train()
    groups = [
        {"params": ac.actor_parameters(), "lr": cfg.ppo.actor_lr},
        {"params": ac.critic_parameters(), "lr": cfg.ppo.critic_lr},
    ]
    if optimiser == "default":
        opt = torch.optim.AdamW(groups, weight_decay=0.0)
    else:
        opt = adamw(groups, weight_decay=0.0)
    prior = copy.deepcopy(ac0).eval().requires_grad_(False)
    aux = [
        SelfBC(buffer, cfg.bc.coef, cfg.bc.batch_size, torch.Generator().manual_seed(2)),
        KLAnchor(prior, cfg.ppo.kl_coef, cfg.ppo.kl_decay),
    ]
    gen = torch.Generator().manual_seed(1)
    t0 = time.perf_counter()
    for _ in range(iterations):
        ppo_update(ac, opt, batch, cfg.ppo, 1.0, aux, gen)
    seconds = (time.perf_counter() - t0) / iterations
    return seconds, [p.detach().clone() for p in ac.parameters()]


def op_shares(ac0, batch, buffer, cfg, iterations: int = 3, top: int = 8) -> dict[str, float]:
    """Where an update's CPU time goes: the `top` torch ops by self time, as shares."""
    with torch.profiler.profile() as prof:
        time_updates(ac0, "foreach", batch, buffer, cfg, iterations)
    ops = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    total = sum(e.self_cpu_time_total for e in ops)
    return {e.key: round(e.self_cpu_time_total / total, 3) for e in ops[:top]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--init", default="runs/bench/sft_mt10_seed0/policy.safetensors")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=10, help="updates per timing")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/update_timing.json"))
    args = ap.parse_args()
    cfg = copy.deepcopy(PPO_PRESETS[PRESET])
    cfg = replace(cfg, init=Path(args.init))
    inputs = load_inputs(cfg)
    ac, k = inputs.ac, inputs.ac.chunk_size
    buffer = DemoBuffer(ac.config.obs_dim, k, ac.config.action_dim, cfg.bc.capacity)
    buffer.add_expert(inputs.expert)
    n = len(inputs.tasks) * cfg.env.envs_per_task * cfg.ppo.rollout_chunks
    batch = make_batch(ac, buffer, n, k, torch.Generator().manual_seed(0))
    times: dict[str, list[float]] = {"default": [], "foreach": []}
    weights = {}
    for _ in range(args.repeats):
        for optimiser in times:
            secs, weights[optimiser] = time_updates(
                ac, optimiser, batch, buffer, cfg, args.iterations
            )
            times[optimiser].append(secs)
    same = all(torch.equal(a, b) for a, b in zip(weights["default"], weights["foreach"]))
    result = {
        "date": date.today().isoformat(),
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads",
        "preset": PRESET,
        "batch": n,
        "minibatch": cfg.ppo.minibatch_size,
        "epochs": cfg.ppo.epochs,
        "seconds_per_update": times,
        "median": {o: float(np.median(t)) for o, t in times.items()},
        "same_weights": same,
        "op_shares": op_shares(ac, batch, buffer, cfg),
    }
    result["speedup"] = result["median"]["default"] / result["median"]["foreach"]
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: result[k] for k in ("median", "speedup", "same_weights", "op_shares")}))
    if not same:
        raise SystemExit("the two optimisers ended on different weights")


if __name__ == "__main__":
    main()
