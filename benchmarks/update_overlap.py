"""Would running PPO's update beside the next rollout buy time on this machine? Measured
before building it (it is not built: see BENCHMARKS.md § Where a run's wall-clock goes).

    .venv/bin/python benchmarks/update_overlap.py --out benchmarks/results/update_overlap.json

`mt10-500k`'s reach-v3 setup with 16 envs from the SFT10 checkpoint, one process:
  after  : each rollout's update runs after it, on every core (as `finetune` does)
  after-1: the same on one thread
  beside : each rollout's update runs on one thread in a Python thread while the next
           rollout is collected (PPO would then learn from a rollout one update old)
The two alternate, `--repeats` blocks of `--iterations` iterations each; printed: the wall-clock
per iteration and the time spent waiting for the update after the rollout.
"""

from __future__ import annotations

import argparse
import copy
import threading
import time
from pathlib import Path

import numpy as np
import torch
from bench_setup import preset_on_one_task, write_record

from chunkrl.algos.advantages import rollout_batch
from chunkrl.algos.lifecycle import usable_cores
from chunkrl.algos.ppo_setup import build_parts, load_inputs
from chunkrl.algos.ppo_update import ppo_update


def parts(init: Path):
    cfg = preset_on_one_task(init, Path("runs/bench/update_overlap"))
    inputs = load_inputs(cfg)
    p = build_parts(cfg, inputs, cfg.ppo.chunk or inputs.ac.chunk_size)
    p.collector.begin(p.scheduler.reschedule())
    return cfg, p


def block(cfg, p, actor, mode: str, iterations: int) -> tuple[float, float]:
    """(seconds per iteration, seconds per iteration waiting for the update)."""

    def update(rollout, threads: int) -> None:
        torch.set_num_threads(threads)
        batch = rollout_batch(p.ac, rollout, cfg.ppo.gamma, cfg.ppo.gae_lambda)
        ppo_update(p.ac, p.opt, batch, cfg.ppo, 1.0, p.aux, p.gens["minibatch"])
        torch.set_num_threads(1)

    rollout, _ = p.collector.collect(actor, cfg.ppo.rollout_chunks)
    t0, waiting = time.perf_counter(), 0.0
    for _ in range(iterations):
        if mode.startswith("after"):
            t = time.perf_counter()
            update(rollout, 1 if mode == "after-1" else usable_cores())
            waiting += time.perf_counter() - t
            rollout, _ = p.collector.collect(actor, cfg.ppo.rollout_chunks)
        else:
            thread = threading.Thread(target=update, args=(rollout, 1))
            thread.start()
            rollout, _ = p.collector.collect(actor, cfg.ppo.rollout_chunks)
            t = time.perf_counter()
            thread.join()
            waiting += time.perf_counter() - t
    return (time.perf_counter() - t0) / iterations, waiting / iterations


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--init", default="runs/bench/sft_mt10_seed0/policy.safetensors")
    ap.add_argument("--iterations", type=int, default=25)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg, p = parts(Path(args.init))
    actor = copy.deepcopy(p.ac)  # the rollouts' policy: an update never changes it mid-rollout
    got: dict[str, list] = {"after": [], "after-1": [], "beside": []}
    for _ in range(args.repeats):
        for mode in got:
            got[mode].append(block(cfg, p, actor, mode, args.iterations))
            per, wait = got[mode][-1]
            print(f"{mode}: {per:.3f} s an iteration, {wait:.3f} s waiting for the update")
    p.venv.close()
    record = {
        mode: {
            "s_per_iteration": [x[0] for x in xs],
            "waiting_s": [x[1] for x in xs],
            "median_s_per_iteration": float(np.median([x[0] for x in xs])),
        }
        for mode, xs in got.items()
    }
    record["iterations"] = args.iterations
    write_record(record, args.out)


if __name__ == "__main__":
    main()
