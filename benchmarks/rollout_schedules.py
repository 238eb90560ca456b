"""The collector's two schedules side by side: the workers stepped together (one policy call
and one vector-env call per decision) and one at a time (each worker's next chunks as soon
as its own envs are done), rollout for rollout in one process, on the same envs.

    .venv/bin/python benchmarks/rollout_schedules.py --out benchmarks/results/rollout_schedules.json

Each case is a `finetune` preset's training envs: `mt10-500k` from the SFT10 checkpoint
(reach-v3 with 16 envs, as `wallclock.py`; MT10 as the preset builds it) and, given
`--aloha-init`, `aloha-chunk` and `aloha-action` from that ACT (the ACT-RL rollouts: the frozen
ACT queried once per worker and decision when stepped apart). The schedules alternate rollout by
rollout (`--pairs` of each), so a slow spell of the machine hits both; both give the same
rollouts bit for bit (tests/test_rl_parts.py), so only the clock differs. Printed per
schedule: the median rollout's wall-clock, its busiest worker's simulator time (wall-clock
and CPU); per case, after one rollout, one policy call's time over a decision's simulation
(the busiest worker's), the schedule the collector then picks itself (`picks`), and the
machine's hypervisor steal share (/proc/stat, Linux).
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

# name -> (PPO preset, which checkpoint, one task's envs or the preset's own)
CASES = {
    "reach-v3, 16 envs": ("mt10-500k", "init", {"task": "reach-v3", "envs": 16}),
    "MT10 (mt10-500k's envs)": ("mt10-500k", "init", None),
    "ALOHA Transfer Cube, aloha-chunk (k = 8)": ("aloha-chunk", "aloha_init", None),
    "ALOHA Transfer Cube, aloha-action (k = 1)": ("aloha-action", "aloha_init", None),
}


def build(preset: str, init: Path, one_task: dict | None):
    run_dir = Path("runs/bench/rollout_schedules")
    if one_task:
        cfg = preset_on_one_task(init, run_dir, one_task["task"], one_task["envs"])
    else:
        cfg = copy.deepcopy(PPO_PRESETS[preset])
        cfg = replace(cfg, init=init)
        cfg.run = replace(cfg.run, run_dir=run_dir, overwrite=True)
    inputs = load_inputs(cfg)
    parts = build_parts(cfg, inputs, cfg.ppo.chunk or inputs.ac.chunk_size)
    parts.collector.begin(parts.scheduler.reschedule())
    return cfg, parts


def measure(preset: str, init: Path, one_task: dict | None, pairs: int) -> dict:
    cfg, p = build(preset, init, one_task)
    rows = {"together": [], "apart": []}
    p.collector.collect(p.ac, cfg.ppo.rollout_chunks)  # warm-up (and the first costs)
    picks = "apart" if p.collector._overlap_pays(p.ac) else "together"  # the run's own choice
    policy_s, sim_s = p.collector._last_costs  # a policy call; the busiest worker's decision
    before = steal_ticks()
    for _ in range(pairs):
        for mode in rows:
            p.collector._overlap_pays = lambda ac, apart=(mode == "apart"): apart
            r, _ = p.collector.collect(p.ac, cfg.ppo.rollout_chunks)
            rows[mode].append((r.wall, r.sim_wall, r.sim_cpu, r.env_steps))
    after = steal_ticks()
    p.venv.close()
    out = {
        "active_envs": len(p.collector.active),
        "workers": p.venv.num_workers,
        "picks": picks,
        "policy_call_over_decision_sim": policy_s / sim_s,
    }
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
    ap.add_argument("--aloha-init", help="an aloha-act checkpoint: adds the ACT-RL cases")
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    record = {"pairs": args.pairs, "cases": {}}
    for name, (preset, which, one_task) in CASES.items():
        init = getattr(args, which)
        if init is None:
            continue
        t0 = time.perf_counter()
        record["cases"][name] = got = measure(preset, Path(init), one_task, args.pairs)
        got["seconds"] = time.perf_counter() - t0
        print(name, json.dumps(got, indent=1), flush=True)
    write_record(record, args.out)


if __name__ == "__main__":
    main()
