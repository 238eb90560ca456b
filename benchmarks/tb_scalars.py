"""Summaries of TensorBoard scalars of finished runs, for the claims BENCHMARKS.md makes about
training curves (clip fraction, approx-KL, training success, rollout/raw-simulator ratio).

    .venv/bin/python benchmarks/tb_scalars.py runs/bench/mt10-500k_seed0 \
        --tags perf/rollout_over_sim_time ppo/clipfrac ppo/approx_kl train/success

Per run and tag: the mean of the first and last 5 points, the median, the mean over the run,
and the mean of each fifth of the run.
"""

from __future__ import annotations

import argparse

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+", help="run folders (each with a tb/ subfolder)")
    ap.add_argument("--tags", nargs="+", default=["train/success", "ppo/clipfrac"])
    args = ap.parse_args()
    for run in args.runs:
        acc = EventAccumulator(f"{run}/tb", size_guidance={"scalars": 0})
        acc.Reload()
        for tag in args.tags:
            if tag not in acc.Tags()["scalars"]:
                print(f"{run} {tag}: not logged")
                continue
            v = np.array([e.value for e in acc.Scalars(tag)])
            parts = np.array_split(v, min(5, len(v)))  # fewer points than 5: one per point
            fifths = " ".join(f"{part.mean():.3f}" for part in parts)
            print(
                f"{run} {tag}: first {v[:5].mean():.3f} last {v[-5:].mean():.3f} "
                f"median {np.median(v):.3f} mean {v.mean():.3f} | by fifth {fifths}"
            )


if __name__ == "__main__":
    main()
