"""How many eval envs per task: wall-clock and identical episodes, MT10 final evaluation of the
mt10-500k seed-0 policy (50 episodes per task, then 10).

    .venv/bin/python benchmarks/eval_envs_screen.py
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
ref, rows = None, []


def timed_eval(episodes: int, venv) -> tuple[list, float]:
    t0 = time.perf_counter()
    res = evaluate(
        pol,
        "metaworld/mt10",
        episodes,
        tasks=tasks,
        executor_kwargs={"n_exec": 4},
        progress=False,
        venv=venv,
    )
    return res, time.perf_counter() - t0


for per in (1, 2, 5):
    t0 = time.perf_counter()
    venv = eval_venv(pol, "metaworld/mt10", tasks, per, 2)
    build_s = time.perf_counter() - t0
    res, eval50_s = timed_eval(50, venv)
    _, eval10_s = timed_eval(10, venv)
    venv.close()
    key = [(r.task, r.seed, r.length, r.success) for r in res]
    ref = ref or key
    steps = sum(r.length for r in res)
    rows.append(
        dict(
            envs_per_task=per,
            build_s=build_s,
            eval50_s=eval50_s,
            eval10_s=eval10_s,
            steps=steps,
            sps=steps / eval50_s,
            same_as_1=key == ref,
            success=sum(r.success for r in res) / len(res),
        )
    )
    print(rows[-1], flush=True)
Path("benchmarks/results/eval_envs_screen.json").write_text(json.dumps(rows, indent=1))
