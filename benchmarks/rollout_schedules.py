"""The collector's two schedules side by side: the workers stepped together (one policy call
and one vector-env call per decision) and one at a time (each worker's next chunks as soon
as its own envs are done), rollout for rollout in one process, on the same envs.

    .venv/bin/python benchmarks/rollout_schedules.py --out benchmarks/results/rollout_schedules.json

Each case is a `finetune` preset's training envs from the SFT10 checkpoint (reach-v3 with 16
envs, as `wallclock.py`; MT10 as the preset builds it). The schedules alternate rollout by
rollout (`--pairs` of each), so a slow spell of the machine hits both; both give the same
rollouts bit for bit (tests/test_rl_parts.py), so only the clock differs. Printed per
schedule: the median rollout's wall-clock, its busiest worker's simulator time (wall-clock
and CPU) and the machine's hypervisor steal share over the case (/proc/stat, Linux).
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from bench_setup import preset_on_one_task, steal_share, steal_ticks, write_record

from chunkrl.algos import PPO_PRESETS
from chunkrl.algos.ppo_setup import build_parts, load_inputs

CASES = {
    "reach-v3, 16 envs": {"task": "reach-v3", "envs": 16},
    "MT10 (mt10-500k's envs)": {},
}


def build(init: Path, case: dict):
    run_dir = Path("runs/bench/rollout_schedules")
    if case:
        cfg = preset_on_one_task(init, run_dir, case["task"], case["envs"])
    else:
        cfg = copy.deepcopy(PPO_PRESETS["mt10-500k"])
        cfg = replace(cfg, init=init)
        cfg.run = replace(cfg.run, run_dir=run_dir, overwrite=True)
    inputs = load_inputs(cfg)
    parts = build_parts(cfg, inputs, cfg.ppo.chunk or inputs.ac.chunk_size)
    parts.collector.begin(parts.scheduler.reschedule())
    return cfg, parts


def measure(init: Path, case: dict, pairs: int) -> dict:
    cfg, p = build(init, case)
    rows = {"together": [], "apart": []}
    p.collector.collect(p.ac, cfg.ppo.rollout_chunks)  # warm-up (and the first costs)
    before = steal_ticks()
    for _ in range(pairs):
        for mode in rows:
            p.collector._overlap_pays = lambda ac, apart=(mode == "apart"): apart
            r, _ = p.collector.collect(p.ac, cfg.ppo.rollout_chunks)
            rows[mode].append((r.wall, r.sim_wall, r.sim_cpu, r.env_steps))
    after = steal_ticks()
    p.venv.close()
    out = {"active_envs": int(len(p.collector.active)), "workers": p.venv.num_workers}
    for mode, xs in rows.items():
        wall, sim, cpu, steps = (np.array(x) for x in zip(*xs))
        out[mode] = {
            "rollout_s_median": float(np.median(wall)),
            "env_steps_per_s": float(steps.sum() / wall.sum()),
            "busiest_sim_wall_s_median": float(np.median(sim)),
            "busiest_sim_cpu_s_median": float(np.median(cpu)),
            "rollout_over_sim_cpu": float(cpu.sum() / wall.sum()),
        }
    out["apart_speedup"] = out["apart"]["env_steps_per_s"] / out["together"]["env_steps_per_s"]
    out["steal_share"] = steal_share(before, after)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--init", default="runs/bench/sft_mt10_seed0/policy.safetensors")
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    record = {"pairs": args.pairs, "cases": {}}
    for name, case in CASES.items():
        t0 = time.perf_counter()
        record["cases"][name] = got = measure(Path(args.init), case, args.pairs)
        got["seconds"] = time.perf_counter() - t0
        print(name, json.dumps(got, indent=1), flush=True)
    write_record(record, args.out)


if __name__ == "__main__":
    main()
