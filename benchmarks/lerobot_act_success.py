"""Success of LeRobot 0.4.4's ACT against chunkrl's `aloha-act`, same demos, size and training.

    .venv/bin/python benchmarks/lerobot_act_success.py --task insertion --seeds 0 1 2
    .venv/bin/python benchmarks/lerobot_act_success.py --task insertion --patch 1 --seeds S
    .venv/bin/python benchmarks/lerobot_act_success.py --task insertion --table

LeRobot installed as in benchmarks/lerobot_act_compare.py (its docstring). Trains LeRobot's
`ACTPolicy` of chunkrl's preset size (d 128, 4 heads, 2 encoder + 2 CVAE-encoder layers, 1
decoder layer, ff 512, latent 32, h 20, dropout 0.1, KL weight 10) with `aloha-act`'s
optimisation: 6 000 updates of 64 windows drawn from the same 50 scripted demos
(benchmarks/aloha_act_rl.py's `demos_<task>_50.h5`) by the run's seed, AdamW 3e-4 with a
cosine decay, weight decay 1e-4, clip 1.0, one torch thread. Its inputs are what chunkrl's
tokens read: observation.state = the joint positions, observation.environment_state = the
scene (object poses, task one-hot), z-scored with the statistics chunkrl's normaliser fits.
Then the ACT-RL table's evaluation: 50 held-out episodes, each 20-action chunk run whole
(k = 20), strict success, through chunkrl's `evaluate` (LeRobot's preprocessor,
`predict_action_chunk`, its postprocessor). Beside it, on the same machine and episodes,
chunkrl's `aloha-act` ACT of the task and seed (benchmarks/aloha_act_rl.py's, trained when
missing), and with `--patch 1` chunkrl's ACT with one action per token instead of the
preset's 4 (otherwise `aloha-act`). Rows go to benchmarks/results/lerobot_act_success.json; a stored LeRobot side of the
same task, seed and updates is reused (only chunkrl's side is measured again).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
import types
from datetime import date
from pathlib import Path

import aloha_act_rl as act_rl
import lerobot_act_compare as cmp
import numpy as np
import torch
from rows_file import upsert_row

from chunkrl.algos import BC_PRESETS
from chunkrl.algos.bc import lr_at  # chunkrl's BC schedule: the same for both sides
from chunkrl.data import make_chunk_windows, read_episodes
from chunkrl.envs import get_suite
from chunkrl.eval import evaluate
from chunkrl.eval.metrics import pooled_success_ci

OUT = Path("benchmarks/results/lerobot_act_success.json")
OPTIM = BC_PRESETS["aloha-act"].optim


class LeRobotChunks:
    """LeRobot's ACT behind what chunkrl's `evaluate` uses of a chunk policy."""

    def __init__(self, policy, processors, split: dict, obs_dim: int, action_dim: int, env: str):
        self.policy, (self.pre, self.post), self.split = policy, processors, split
        self.chunk_size = cmp.CHUNK
        self.config = types.SimpleNamespace(
            obs_dim=obs_dim, action_dim=action_dim, env=env, chunk_size=cmp.CHUNK, obs_frames=1
        )

    def eval(self):
        self.policy.eval()
        return self

    @torch.no_grad()
    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        batch = cmp.lerobot_obs(torch.as_tensor(obs, dtype=torch.float32), self.split)
        return self.post(self.policy.predict_action_chunk(self.pre(batch))).numpy()


def lerobot_side(api, task: str, seed: int, updates: int = OPTIM.steps) -> dict:
    env = f"aloha/{task}"
    groups = get_suite(env).obs_groups
    split = {
        "observation.state": groups["joints"],
        "observation.environment_state": groups["scene"],
    }
    episodes, _ = read_episodes(act_rl.demos(task))
    windows = make_chunk_windows(episodes, cmp.CHUNK)
    ref, _ = cmp.make_chunkrl(windows, cmp.PRESET.action_patch)  # its fitted normaliser
    policy, step, processors = cmp.make_lerobot(
        api, windows, ref, split, lambda step: lr_at(step, OPTIM), seed
    )
    gen = torch.Generator().manual_seed(seed)
    t0 = time.time()
    for _ in range(updates):
        obs, actions, mask = windows.sample(OPTIM.batch_size, gen)
        loss = step(cmp.lerobot_obs(obs, split) | {"action": actions, "action_is_pad": ~mask})
    train_s = time.time() - t0
    dims = windows.obs.shape[1], windows.actions.shape[2]
    wrapped = LeRobotChunks(policy, processors, split, *dims, env)
    results = evaluate(wrapped, env, act_rl.EPISODES, executor_kwargs={"n_exec": cmp.CHUNK})
    return {
        "task": task,
        "seed": seed,
        "updates": updates,
        "lerobot_strict_success": float(np.mean([r.success for r in results])),
        "lerobot_max_stage": float(np.mean([r.max_stage for r in results])),
        "lerobot_train_seconds": round(train_s, 1),
        "lerobot_last_loss": loss,
        "lerobot_date": date.today().isoformat(),
    }


def chunkrl_side(task: str, seed: int) -> dict:
    """chunkrl's `aloha-act` ACT of the seed on the same 50 episodes, k = 20, measured now."""
    path = act_rl.act(task, seed)
    return {
        "chunkrl_policy": str(path),
        "chunkrl_strict_success": act_rl.start_success(path, task),
        "chunkrl_train_seconds": float((path.parent / "train_seconds.txt").read_text()),
    }


def chunkrl_patch_side(task: str, seed: int, patch: int) -> dict:
    """`aloha-act` with `--policy.act.action-patch <patch>` (1: one action per token, as
    LeRobot's and the published ACT), the same seed and demos: how much of the difference to
    LeRobot the action patches make. Trained when missing, one thread."""
    path = act_rl.act(task, seed, act_rl.ActRecipe(action_patch=patch))
    return {
        f"chunkrl_patch{patch}_policy": str(path),
        f"chunkrl_patch{patch}_strict_success": act_rl.start_success(path, task),
        f"chunkrl_patch{patch}_train_seconds": float(
            (path.parent / "train_seconds.txt").read_text()
        ),
    }


def table(out: Path, task: str) -> None:
    """Per column: the seeds' strict success, their mean and the pooled bootstrap interval
    over every episode (`success_ci` of the counts)."""
    rows = sorted(
        (r for r in json.loads(out.read_text())["runs"] if r["task"] == task),
        key=lambda r: r["seed"],
    )
    for col in ("lerobot", "chunkrl", "chunkrl_patch1"):
        rates = [r[f"{col}_strict_success"] for r in rows if f"{col}_strict_success" in r]
        lo, hi = pooled_success_ci(rates, [act_rl.EPISODES] * len(rates))
        print(
            f"{col}: {' / '.join(f'{x:.2f}' for x in rates)}, mean {np.mean(rates):.3f}, "
            f"pooled [{lo:.2f}, {hi:.2f}]"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="insertion", choices=act_rl.TASKS)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--updates", type=int, default=OPTIM.steps, help="a quick check: fewer")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument(
        "--patch", type=int, help="also chunkrl's ACT with this many actions per token (1)"
    )
    ap.add_argument("--table", action="store_true", help="print the stored rows and stop")
    args = ap.parse_args()
    if args.table:
        return table(args.out, args.task)
    api, _ = cmp.import_lerobot()
    torch.set_num_threads(1)  # as `aloha-act` trains
    for seed in args.seeds:
        rows = json.loads(args.out.read_text())["runs"] if args.out.exists() else []
        key = (args.task, seed, args.updates)
        stored = [r for r in rows if (r["task"], r["seed"], r["updates"]) == key]
        row = stored[0] if stored else lerobot_side(api, args.task, seed, args.updates)
        if args.patch is not None:
            row = row | chunkrl_patch_side(args.task, seed, args.patch)
        row = (
            row
            | chunkrl_side(args.task, seed)
            | {
                "episodes": act_rl.EPISODES,
                "k": cmp.CHUNK,
                "command": f"benchmarks/lerobot_act_success.py --task {args.task} --seeds {seed}"
                + (f" --patch {args.patch}" if args.patch is not None else ""),
                "date": date.today().isoformat(),
                "machine": platform.node(),
            }
        )
        upsert_row(args.out, row, key=("task", "seed"), nest="runs")  # seeds side by side
        print(
            f"{args.task} seed {seed}: LeRobot ACT strict {row['lerobot_strict_success']:.2f} "
            f"({row['lerobot_train_seconds']:.0f} s), chunkrl {row['chunkrl_strict_success']}"
        )


if __name__ == "__main__":
    main()
