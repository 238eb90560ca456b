"""`make demo`: scripted demos -> chunked BC -> eval table -> a short chunked PPO + self-BC
fine-tune -> eval table, on MetaWorld MT10.

Each step is a `chunkrl` CLI command, printed before it runs, so the demo doubles as a
tutorial. Everything is written under runs/demo/.
"""

from __future__ import annotations

import shlex
import sys
import time

from chunkrl.cli import main

STEPS = [
    "collect --env metaworld/mt10 --episodes-per-task 10 --out runs/demo/demos_mt10_10.h5 --overwrite",
    "train --preset mt10 --dataset runs/demo/demos_mt10_10.h5 --run.run-dir runs/demo/bc "
    "--eval.episodes 20 --eval.video 1 --run.overwrite",
    # the mt10-500k recipe (the defaults) on a 60 k-step budget with half the envs
    "finetune --init runs/demo/bc/policy.safetensors --run.run-dir runs/demo/ppo "
    "--ppo.steps 60000 --env.envs-per-task 2 --env.max-envs-per-task 4 --ppo.rollout-chunks 32 "
    "--ppo.minibatch-size 256 --eval.every 15000 --eval.episodes 5 --eval.final-episodes 20 "
    "--run.overwrite",
    "report runs/demo/bc",
    "report runs/demo/ppo",
]


def run() -> int:
    t0 = time.time()
    for step in STEPS:
        print(f"\n$ chunkrl {step}", flush=True)
        t = time.time()
        rc = main(shlex.split(step))
        if rc:
            return rc
        print(f"[{time.time() - t:.0f} s]", flush=True)
    print(
        f"\ndemo finished in {time.time() - t0:.0f} s. Run folders: runs/demo/bc, runs/demo/ppo "
        "(report.html: open it in a browser; eval/results.md, bc/eval/videos/*.mp4; "
        "TensorBoard: .venv/bin/tensorboard --logdir runs/demo)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(run())
