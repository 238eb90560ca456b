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
    "train --dataset runs/demo/demos_mt10_10.h5 --run-dir runs/demo/bc --chunk-size 4 --steps 20000 "
    "--eval-episodes 20 --video 1 --overwrite",
    "finetune --init runs/demo/bc/policy.safetensors --run-dir runs/demo/ppo --steps 60000 "
    "--envs-per-task 2 --rollout-chunks 32 --minibatch-size 256 --train-episode-steps 200 "
    "--eval-every 0 "
    "--final-eval-episodes 20 --overwrite",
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
        "(eval/results.md, eval/success.png, bc/eval/videos/*.mp4, ppo/learning_curve.png; "
        "TensorBoard: .venv/bin/tensorboard --logdir runs/demo)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(run())
