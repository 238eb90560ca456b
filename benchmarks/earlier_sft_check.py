"""Does the preset reproduce the earlier MT10 runs when it starts from the same SFT policy?

The earlier runs (benchmarks/results/ppo_mt10.json, row id R1 = today's `mt10-500k`) started
from SFT10 checkpoints written by chunkrl before its policy format had separate RL heads
(format v1, commit 55140f1). Train those again with that commit, then let this script convert
each (the same tensors minus the untrained Gaussian and value heads; the log-std it held is
the preset's `init_log_std`, -1) and fine-tune it with the preset and the same seed:

    git worktree add /tmp/chunkrl-55140f1 55140f1
    for s in 0 1 2; do PYTHONPATH=/tmp/chunkrl-55140f1/src .venv/bin/python -m chunkrl.cli train \\
        --dataset runs/bench/demos_mt10_10.h5 --run-dir runs/bench/v1sft_seed$s \\
        --obs-features metaworld_relative --seed $s --eval-episodes 50 --no-progress; done
    .venv/bin/python benchmarks/earlier_sft_check.py --seeds 0 1 2

Results are appended to benchmarks/results/mt10_presets.json as row "mt10-500k:v1-sft".
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from dataclasses import replace
from pathlib import Path

from mt10_table import DEMOS, ROOT, store  # benchmarks/ is on sys.path
from safetensors import safe_open

from chunkrl.algos import PPO_PRESETS, finetune
from chunkrl.envs import get_suite
from chunkrl.policies import MLPChunkPolicy, MLPPolicyConfig, save_policy

EARLIER = Path("benchmarks/results/ppo_mt10.json")


def convert(v1: Path, out: Path) -> Path:
    """A v1 MLP policy file as a v2 plain policy (same network and normaliser tensors)."""
    with safe_open(str(v1), "pt") as f:
        meta = json.loads(f.metadata()["chunkrl"])
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    assert (tensors["gaussian.log_std"] == -1.0).all(), "MSE BC never moves the log-std"
    kept = {k: v for k, v in tensors.items() if not k.startswith(("gaussian.", "value_head."))}
    cfg = {
        k: tuple(v) if isinstance(v, list) else v
        for k, v in meta["config"].items()
        if k not in ("init_log_std", "value_hidden", "value_task_heads")
    }
    cfg["obs_feature_spec"] = get_suite(cfg["env"]).feature_spec(cfg["obs_features"])
    policy = MLPChunkPolicy(MLPPolicyConfig(**cfg))
    policy.load_state_dict(kept)
    save_policy(policy, out, extra={**meta["extra"], "dataset": str(DEMOS)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args()
    earlier = {
        r["seed"]: r["mean"]["success"]
        for r in json.loads(EARLIER.read_text())["rows"]["ppo_selfbc:v7_gr03"]["runs"]
    }
    for seed in args.seeds:
        sft_dir = ROOT / f"v1sft_seed{seed}"
        init = convert(sft_dir / "policy.safetensors", sft_dir / "policy_v2.safetensors")
        cfg = replace(copy.deepcopy(PPO_PRESETS["mt10-500k"]), init=init)
        run_dir = ROOT / f"mt10-500k_v1-sft_seed{seed}"
        cfg.run = replace(cfg.run, run_dir=run_dir, seed=seed, overwrite=True, progress=False)
        t0 = time.time()
        r = finetune(cfg)
        m = r["report"]["summary"]["mean"]
        sft = json.loads((sft_dir / "eval/results.json").read_text())["summary"]["mean"]
        print(f"seed {seed}: {m['success']:.3f} (earlier run from this SFT: {earlier[seed]:.3f})")
        store(
            {
                "row": "mt10-500k:v1-sft",
                "seed": seed,
                "run_dir": str(run_dir),
                "seconds": time.time() - t0,
                "env_steps": r["env_steps"],
                "rollout_over_sim_time_median": r["rollout_over_sim_time"],
                "sft_success": sft["success"],
                "earlier_success": earlier[seed],
                "mean": m,
                "tasks": {t: v["success"] for t, v in r["report"]["summary"]["tasks"].items()},
                "history": r["history"],
            }
        )


if __name__ == "__main__":
    main()
