"""What OpenMP's wait policy does to a training update, on idle cores and on shared ones.

    .venv/bin/python benchmarks/omp_wait_policy.py --out benchmarks/results/omp_wait_policy.json

Each measurement is a fresh process (OpenMP reads `OMP_WAIT_POLICY` when torch loads it) that
times `--steps` BC updates of the `mt10` preset's MLP (3 x 256, batch 256) on every core, as
`chunkrl train` runs them, from the demos `--demos`. "shared": as many busy-looping processes
as there are cores run beside it (another run, env workers). ACTIVE is OpenMP's default
(idle threads spin); PASSIVE (they sleep) is what the `chunkrl` command sets (entry.py).
Run it with nothing else on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from bench_setup import write_record

TIMED = """
import sys, time
from dataclasses import replace
from pathlib import Path
from chunkrl.algos import BC_PRESETS, train_bc
cfg = BC_PRESETS["mt10"]
cfg = replace(cfg, dataset=Path(sys.argv[1]))
cfg.optim = replace(cfg.optim, steps=int(sys.argv[2]))
cfg.run = replace(cfg.run, run_dir=Path(sys.argv[3]), overwrite=True, progress=False, num_threads=0)
cfg.eval = replace(cfg.eval, episodes=0, every=0)
t0 = time.perf_counter()
train_bc(cfg)
print(time.perf_counter() - t0)
"""


def timed_run(policy: str, demos: Path, steps: int, run_dir: Path) -> float:
    env = {**os.environ, "OMP_WAIT_POLICY": policy}
    args = [sys.executable, "-c", TIMED, str(demos), str(steps), str(run_dir)]
    out = subprocess.run(args, env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def measure(policy: str, shared: bool, args) -> float:
    busy = []
    if shared:
        loop = [sys.executable, "-c", "while True: pass"]
        busy = [subprocess.Popen(loop) for _ in range(os.cpu_count() or 1)]
    try:
        return timed_run(policy, args.demos, args.steps, args.run_dir)
    finally:
        for p in busy:
            p.kill()
            p.wait()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demos", type=Path, default=Path("runs/bench/demos_mt10_10.h5"))
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--run-dir", type=Path, default=Path("runs/bench/omp_wait_policy"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/omp_wait_policy.json"))
    args = ap.parse_args()
    seconds: dict[str, list[float]] = {}
    for _ in range(args.repeats):
        for shared in (False, True):
            for policy in ("ACTIVE", "PASSIVE"):
                key = f"{'shared' if shared else 'idle'} {policy}"
                seconds.setdefault(key, []).append(measure(policy, shared, args))
                print(key, f"{seconds[key][-1]:.2f} s", flush=True)
    record = {"steps": args.steps, "cores": os.cpu_count(), "seconds": seconds}
    record["median"] = {k: sorted(v)[len(v) // 2] for k, v in seconds.items()}
    write_record(record, args.out)
    print(json.dumps(record["median"]))


if __name__ == "__main__":
    main()
