"""One lever on top of `aloha-residual` (in-task: the Insertion ACT, fine-tuned on Insertion)
against the preset itself, on the same ACTs, seeds and machine.

    .venv/bin/python benchmarks/aloha_lever_screen.py --name preset --seeds 0 1
    .venv/bin/python benchmarks/aloha_lever_screen.py --name envs8 --env '{"envs_per_task": 8}' --seeds 0 1
    .venv/bin/python benchmarks/aloha_lever_screen.py --name preset --seeds 0 1 --reeval 200
    .venv/bin/python benchmarks/aloha_lever_screen.py --name act200_2M --demos 200 --steps 2000000 --seeds 0
    .venv/bin/python benchmarks/aloha_lever_screen.py --seeds 0 1 2 --reeval 200 \
        --name chunk-PPO__residual__lr_0.0001__k_20__2000_k_steps__from_ACT__insertion__500_demos

Each run is `chunkrl finetune --preset aloha-residual --env.name aloha/insertion
--ppo.steps <steps>` with the lever's fields replaced (JSON per config group: `--env`,
`--ppo`, `--bc`, `--starts`), from benchmarks/aloha_act_rl.py's Insertion ACT of the seed
on `--demos` demos (trained first when missing), then the strict success of 50 held-out
episodes executing whole chunks (the ACT-RL table's evaluation). A row per run is appended to
benchmarks/results/aloha_pilots.json; run folders in runs/bench/aloha/screen/. `--reeval`
also takes an ACT-RL table run (its folder's name under runs/bench/aloha/, less `_seed<N>`).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import sys
import time
from dataclasses import replace
from datetime import date
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import aloha_act_rl as act_rl  # noqa: E402

from chunkrl.algos import PPO_PRESETS, finetune  # noqa: E402
from chunkrl.eval import evaluate  # noqa: E402
from chunkrl.policies import load_policy  # noqa: E402

PILOTS = Path("benchmarks/results/aloha_pilots.json")
PRESET = "aloha-residual"


def lever_config(init: Path, seed: int, steps: int, name: str, groups: dict):
    """The preset with `groups` ({"env": {...}, "ppo": {...}, ...}) replaced."""
    cfg = copy.deepcopy(PPO_PRESETS[PRESET])
    for group, fields in groups.items():
        setattr(cfg, group, replace(getattr(cfg, group), **fields))
    cfg = replace(cfg, init=init)
    cfg.env = replace(cfg.env, name="aloha/insertion")
    cfg.ppo = replace(cfg.ppo, steps=steps)
    cfg.eval = replace(cfg.eval, final_episodes=0)  # the 50 episodes below
    run_dir = act_rl.ROOT / "screen" / f"{name}_seed{seed}"
    cfg.run = replace(cfg.run, run_dir=run_dir, seed=seed, overwrite=True, progress=False)
    return cfg


def command(seed: int, steps: int, groups: dict, init: Path) -> str:
    flags = "".join(
        f" --{g}.{k.replace('_', '-')} {v}"
        for g, fields in groups.items()
        for k, v in fields.items()
    )
    return (
        f"chunkrl finetune --preset {PRESET} --init {init} --env.name aloha/insertion "
        f"--ppo.steps {steps}{flags} "
        f"--run.seed {seed}; 50 episodes at k = 20 (benchmarks/aloha_lever_screen.py)"
    )


def screen_seed(name: str, seed: int, steps: int, groups: dict, demos: int) -> dict:
    init = act_rl.act("insertion", seed, act_rl.ActRecipe(demos))
    start = act_rl.start_success(init, "insertion")
    t0 = time.time()
    cfg = lever_config(init, seed, steps, name, groups)
    r = finetune(cfg)
    seconds = time.time() - t0
    results = evaluate(
        load_policy(cfg.run.run_dir / "policy.safetensors"),
        "aloha/insertion",
        act_rl.EPISODES,
        executor_kwargs={"n_exec": cfg.ppo.chunk},
        progress=False,
    )
    return {
        "run": f"screen_{name}",
        "lever": groups,
        "init": str(init),
        "init_strict_success": start,
        "init_demos": demos,
        "preset": PRESET,
        "seed": seed,
        "steps": steps,
        "eval_curve_10ep": [[p["env_steps"], p["success"]] for p in r["history"]],
        "final_episodes": act_rl.EPISODES,
        "final_strict_success": float(np.mean([x.success for x in results])),
        "train_seconds": round(seconds, 1),
        "command": command(seed, steps, groups, init),
        "date": date.today().isoformat(),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
    }


def run_folder(name: str, seed: int) -> Path:
    """Screen run `name`'s folder of `seed`, or else an ACT-RL table run's (`name`: its folder
    under runs/bench/aloha/ without `_seed<N>`)."""
    for parent in (act_rl.ROOT / "screen", act_rl.ROOT):
        if (parent / f"{name}_seed{seed}" / "policy.safetensors").exists():
            return parent / f"{name}_seed{seed}"
    raise SystemExit(f"no finished run {name!r} of seed {seed} in {act_rl.ROOT}[/screen]")


def reeval_seed(name: str, seed: int, episodes: int, demos: int = act_rl.DEMOS) -> dict:
    """The strict success of run `name`'s final policy of `seed` (a screen's or a table run's:
    `run_folder`) on more held-out episodes (the first 50 are the screen's own; the same starts
    for every run: paired comparisons).
    `name` "act": the Insertion ACT the seed's runs start from (on `demos` demos; trained
    when missing), whole chunks."""
    cli_name, run = name, f"screen_{name}"
    if name == "act":
        policy_path = act_rl.act("insertion", seed, act_rl.ActRecipe(demos))
        run, k = "screen_act" + (f"_{demos}demos" if demos != act_rl.DEMOS else ""), act_rl.BC_K[0]
    else:
        run_dir = run_folder(name, seed)
        run = run if run_dir.parent.name == "screen" else name
        policy_path = run_dir / "policy.safetensors"
        k = json.loads((run_dir / "config.json").read_text())["ppo"]["chunk"]
    t0 = time.time()
    results = evaluate(
        load_policy(policy_path),
        "aloha/insertion",
        episodes,
        executor_kwargs={"n_exec": k},
        progress=False,
    )
    success = [bool(x.success) for x in results]
    return {
        "run": run,
        "reeval_of_seed": seed,
        "final_episodes": episodes,
        "final_strict_success": float(np.mean(success)),
        "first_50_strict_success": float(np.mean(success[:50])),
        "episode_success": "".join("1" if x else "0" for x in success),  # seed order
        "episode_max_stage": "".join(str(x.max_stage) for x in results),  # 0-4, the same order
        "eval_seconds": round(time.time() - t0, 1),
        "command": f"benchmarks/aloha_lever_screen.py --name {cli_name} --seeds {seed} "
        f"--reeval {episodes}" + (f" --demos {demos}" if demos != act_rl.DEMOS else ""),
        "date": date.today().isoformat(),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--name", required=True, help="the lever's name in the rows")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--steps", type=int, default=1_000_000)
    for group in ("env", "ppo", "bc", "starts"):
        ap.add_argument(f"--{group}", type=json.loads, default={}, help="JSON fields")
    ap.add_argument(
        "--reeval", type=int, metavar="N", help="re-evaluate the runs of --name on N episodes"
    )
    ap.add_argument("--demos", type=int, default=act_rl.DEMOS, help="the ACT's demos")
    args = ap.parse_args()
    groups = {g: getattr(args, g) for g in ("env", "ppo", "bc", "starts") if getattr(args, g)}
    for seed in args.seeds:
        if args.reeval:
            row = reeval_seed(args.name, seed, args.reeval, args.demos)
            what = f"{args.reeval} (first 50: {row['first_50_strict_success']:.2f})"
        else:
            row = screen_seed(args.name, seed, args.steps, groups, args.demos)
            what = f"50 from {row['init_strict_success']:.2f}, {row['train_seconds'] / 60:.1f} min"
        pilots = json.loads(PILOTS.read_text())
        pilots["runs"].append(row)
        PILOTS.write_text(json.dumps(pilots, indent=1) + "\n")
        print(f"{args.name} seed {seed}: strict {row['final_strict_success']:.3f} on {what}")


if __name__ == "__main__":
    main()
