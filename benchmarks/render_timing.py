"""Milliseconds per rendered video frame (MetaWorld, offscreen EGL), with the fast visual
settings chunkrl's render envs use, against MuJoCo's defaults on the same scene.

    .venv/bin/python benchmarks/render_timing.py [--frames 50] [--size 224]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from chunkrl.envs import make_env, metaworld


def ms_per_frame(frames: int, size: int, fast: bool) -> float:
    original = metaworld._fast_visuals
    if not fast:  # the scene as MetaWorld's model files set it up
        metaworld._fast_visuals = lambda model: None
    try:
        env = make_env("metaworld/reach-v3", render_mode="rgb_array", width=size, height=size)
    finally:
        metaworld._fast_visuals = original
    env.reset(seed=0)
    env.render()  # the first frame builds the GL context
    t0 = time.perf_counter()
    for _ in range(frames):
        env.step(np.zeros(4, np.float32))
        env.render()
    env.close()
    return 1000 * (time.perf_counter() - t0) / frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--size", type=int, default=224)
    args = ap.parse_args()
    default = ms_per_frame(args.frames, args.size, fast=False)
    fast = ms_per_frame(args.frames, args.size, fast=True)
    print(
        f"{args.size}x{args.size}, step + render: default scene {default:.1f} ms/frame, "
        f"chunkrl's render settings {fast:.1f} ms/frame ({default / fast:.1f}x)"
    )


if __name__ == "__main__":
    main()
