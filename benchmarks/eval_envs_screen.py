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
for per in (1, 2, 5):
    t0 = time.perf_counter()
    venv = eval_venv(pol, "metaworld/mt10", tasks, per, 2)
    t1 = time.perf_counter()
    res = evaluate(
        pol,
        "metaworld/mt10",
        50,
        tasks=tasks,
        executor_kwargs={"n_exec": 4},
        progress=False,
        venv=venv,
    )
    t2 = time.perf_counter()
    res2 = evaluate(
        pol,
        "metaworld/mt10",
        10,
        tasks=tasks,
        executor_kwargs={"n_exec": 4},
        progress=False,
        venv=venv,
    )
    t3 = time.perf_counter()
    venv.close()
    key = [(r.task, r.seed, r.length, r.success) for r in res]
    ref = ref or key
    steps = sum(r.length for r in res)
    rows.append(
        dict(
            envs_per_task=per,
            build_s=t1 - t0,
            eval50_s=t2 - t1,
            eval10_s=t3 - t2,
            steps=steps,
            sps=steps / (t2 - t1),
            same_as_1=key == ref,
            success=sum(r.success for r in res) / len(res),
        )
    )
    print(rows[-1], flush=True)
Path("benchmarks/results/eval_envs_screen.json").write_text(json.dumps(rows, indent=1))
