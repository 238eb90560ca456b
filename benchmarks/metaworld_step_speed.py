"""MetaWorld's step with chunkrl's fast paths against MetaWorld's own code, task by task: the
same trajectories (checked bit for bit) and the time a step takes each way.

    .venv/bin/python benchmarks/metaworld_step_speed.py --suite metaworld/mt50 \
        --out benchmarks/results/metaworld_step_speed.json

Per task: the scripted expert with noise for `--check-steps` steps (grasps, contacts, a reset
every 60 steps), run on both codes and compared (observation, reward and its type); then
`--repeats` alternating blocks of `--steps` steps of the same actions, and of `--resets`
resets, each way on one core, timed (the median).
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time
from pathlib import Path

import numpy as np
from bench_setup import write_record

from chunkrl.envs import get_suite, make_env
from chunkrl.envs.metaworld_speed import as_shipped
from chunkrl.experts.metaworld import MetaWorldExpert


def trajectory(task: str, shipped: bool, steps: int) -> list:
    env, expert = make_env("metaworld/mt50", task=task), MetaWorldExpert(task)
    rng, out = np.random.default_rng(0), []
    with as_shipped(env.unwrapped._env) if shipped else contextlib.nullcontext():
        obs, _ = env.reset(seed=7)
        for i in range(steps):
            noise = rng.normal(0.0, 0.3, 4) if i % 60 < 45 else rng.uniform(-1, 1, 4)
            obs, reward, term, trunc, _ = env.step(expert.act(obs) + noise)
            out.append((obs, reward, type(reward)))
            if term or trunc or i % 60 == 59:
                obs, _ = env.reset(seed=8 + i)
                out.append((obs, 0.0, float))
    return out


def same(a: list, b: list) -> bool:
    def raw(step) -> tuple:  # bytes: -0.0 is not 0.0, and NaN equals NaN
        return step[0].tobytes(), np.float64(step[1]).tobytes(), step[2]

    return len(a) == len(b) and all(raw(x) == raw(y) for x, y in zip(a, b))


def ms_per_step(env, actions: np.ndarray, shipped: bool) -> float:
    with as_shipped(env.unwrapped._env) if shipped else contextlib.nullcontext():
        env.reset(seed=0)
        t0 = time.perf_counter()
        for i, a in enumerate(actions):
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset(seed=i)
        return 1000 * (time.perf_counter() - t0) / len(actions)


def ms_per_reset(env, resets: int, shipped: bool) -> float:
    with as_shipped(env.unwrapped._env) if shipped else contextlib.nullcontext():
        t0 = time.perf_counter()
        for i in range(resets):
            env.reset(seed=i)
        return 1000 * (time.perf_counter() - t0) / resets


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="metaworld/mt10")
    ap.add_argument("--check-steps", type=int, default=240)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--resets", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    actions = np.random.default_rng(1).uniform(-1, 1, (args.steps, 4)).astype(np.float32)
    rows = []
    for task in get_suite(args.suite).tasks:
        identical = same(
            trajectory(task, False, args.check_steps), trajectory(task, True, args.check_steps)
        )
        env = make_env("metaworld/mt50", task=task, terminate_on_success=False)
        times = {k: [] for k in ("shipped_ms", "fast_ms", "shipped_reset_ms", "fast_reset_ms")}
        for _ in range(args.repeats):  # alternating: a slow stretch of the VM hits both
            times["shipped_ms"].append(ms_per_step(env, actions, shipped=True))
            times["fast_ms"].append(ms_per_step(env, actions, shipped=False))
            times["shipped_reset_ms"].append(ms_per_reset(env, args.resets, shipped=True))
            times["fast_reset_ms"].append(ms_per_reset(env, args.resets, shipped=False))
        row = {"task": task, "identical": identical}
        row |= {k: statistics.median(v) for k, v in times.items()}
        row["speedup"] = row["shipped_ms"] / row["fast_ms"]
        row["reset_speedup"] = row["shipped_reset_ms"] / row["fast_reset_ms"]
        rows.append(row)
        print(
            f"{task:32s} identical={identical} step {row['shipped_ms']:.3f} -> "
            f"{row['fast_ms']:.3f} ms ({row['speedup']:.2f}x), reset "
            f"{row['shipped_reset_ms']:.1f} -> {row['fast_reset_ms']:.1f} ms",
            flush=True,
        )
    total = {k: sum(r[k] for r in rows) / len(rows) for k in times}
    print(
        f"all identical: {all(r['identical'] for r in rows)}; each task in turn: a step "
        f"{total['shipped_ms']:.3f} -> {total['fast_ms']:.3f} ms "
        f"({total['shipped_ms'] / total['fast_ms']:.2f}x), a reset "
        f"{total['shipped_reset_ms']:.1f} -> {total['fast_reset_ms']:.1f} ms "
        f"({total['shipped_reset_ms'] / total['fast_reset_ms']:.2f}x)"
    )
    write_record({"args": {k: str(v) for k, v in vars(args).items()}, "tasks": rows}, args.out)


if __name__ == "__main__":
    main()
