"""Evaluation wall-clock with envs built per evaluation vs kept (what finetune does now): MT10,
the mt10-500k seed-0 policy, 10 episodes per task, 3 alternating repeats.

    .venv/bin/python benchmarks/eval_reuse_timing.py
"""

import json
import time
from pathlib import Path

import torch

from chunkrl.envs import get_suite
from chunkrl.eval import eval_venv, evaluate
from chunkrl.policies import load_policy

torch.set_num_threads(1)
pol = load_policy(Path("runs/bench/mt10-500k_seed0/policy.safetensors")).eval()
tasks = list(get_suite("metaworld/mt10").tasks)
kw = dict(tasks=tasks, executor_kwargs={"n_exec": 4}, progress=False)
fresh, kept = [], []
t0 = time.perf_counter()
venv = eval_venv(pol, "metaworld/mt10", tasks, 1, 2)
build = time.perf_counter() - t0
for _ in range(3):
    t0 = time.perf_counter()
    a = evaluate(pol, "metaworld/mt10", 10, **kw)
    fresh.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    b = evaluate(pol, "metaworld/mt10", 10, venv=venv, **kw)
    kept.append(time.perf_counter() - t0)
    assert [(r.seed, r.length) for r in a] == [(r.seed, r.length) for r in b]
venv.close()
out = dict(
    first_build_s=build, fresh_s=fresh, kept_s=kept, episodes=len(a), steps=sum(r.length for r in a)
)
print(out)
Path("benchmarks/results/eval_reuse_timing.json").write_text(json.dumps(out, indent=1) + "\n")
