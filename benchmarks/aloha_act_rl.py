"""The ACT-RL table on ALOHA: ACT by BC, then chunk- vs action-level PPO on the frozen ACT.

    .venv/bin/python benchmarks/aloha_act_rl.py --rows bc --seeds 0
    .venv/bin/python benchmarks/aloha_act_rl.py --rows cross in-task --trainable residual --seeds 0
    .venv/bin/python benchmarks/aloha_act_rl.py --rows in-task --trainable residual \
        --actor-lr 1e-4 --chunk 20 --seeds 0 1
    .venv/bin/python benchmarks/aloha_act_rl.py --rows in-task --trainable residual \
        --actor-lr 1e-4 --chunk 20 --steps 2000000 --seeds 0 1 2
    .venv/bin/python benchmarks/aloha_act_rl.py --rows in-task --levels action \
        --trainable residual --actor-lr 1e-4 --seeds 0
    .venv/bin/python benchmarks/aloha_act_rl.py --rows in-task --levels chunk action \
        --trainable residual --actor-lr 1e-4 --chunk 20 --seeds 1 2
    .venv/bin/python benchmarks/aloha_act_rl.py --rows bc-insertion --seeds 1 0
    .venv/bin/python benchmarks/aloha_act_rl.py --rows bc-insertion --demos 200 --seeds 0 1
    .venv/bin/python benchmarks/aloha_act_rl.py --rows in-task --trainable residual \
        --actor-lr 1e-4 --chunk 20 --steps 2000000 --act-preset aloha-act-18k --seeds 0 1 2
    .venv/bin/python benchmarks/aloha_act_rl.py --table

Rows (strict and gym-aloha success, mean max stage and return over 50 evaluation episodes,
held-out seeds; one MP4 each):
  bc:       ACT (cube) on cube; ACT (cube) zero-shot on insertion; ACT (insertion) on insertion
  bc-insertion: the last of those only
  cross:    ACT (cube) + chunk-PPO / action-PPO on insertion, each back on cube (retention)
  in-task:  ACT (insertion) + chunk-PPO on insertion
The RL rows first train and evaluate the ACT they start from when its rows are not stored.
Demos: 50 scripted episodes per task (`chunkrl collect`, into runs/bench/aloha/; `--demos`
for more). ACT: `chunkrl train --preset aloha-act` (`--act-preset aloha-act-18k`: 3x the
updates) per task and seed. PPO: `chunkrl finetune --preset
aloha-chunk | aloha-action --ppo.trainable <mode>` with the run's seed. Each row appends to
benchmarks/results/aloha_act_rl.json; `--table` prints the stored rows (mean ± std over
seeds, a bootstrap 95 % interval over the pooled episodes) and plots the learning curves.
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import time
from dataclasses import dataclass, replace
from datetime import date
from pathlib import Path

import numpy as np
from rows_file import upsert_row

from chunkrl.algos import BC_PRESETS, PPO_PRESETS, finetune, train_bc
from chunkrl.data.collect import collect_if_missing
from chunkrl.eval import evaluate
from chunkrl.eval.metrics import pooled_success_ci
from chunkrl.eval.report import write_report
from chunkrl.policies import load_policy

ROOT = Path("runs/bench/aloha")
RESULTS = Path("benchmarks/results/aloha_act_rl.json")
CURVES = Path("benchmarks/results/aloha_act_rl_curves.png")
TASKS = ("transfer_cube", "insertion")
EPISODES = 50
DEMOS = 50
"""Scripted demos per task an ACT learns from; rows from another count name theirs."""
DEFAULT_STEPS = 1_000_000
"""PPO env steps of a run; rows run for another budget name theirs."""
BC_K = (20, 8)
"""The ACT rows run each 20-action chunk whole (k = 20, open loop) and, as the RL rows do,
its first 8 actions (k = 8)."""


def demos(task: str, n: int = DEMOS) -> Path:
    """`chunkrl collect --env aloha/<task> --episodes-per-task n` (seeds 0, 1, ...: a larger
    set contains the 50-demo set)."""
    return collect_if_missing(
        ROOT / f"demos_{task}_{n}.h5", env=f"aloha/{task}", episodes_per_task=n
    )


@dataclass(frozen=True)
class ActRecipe:
    """How an ACT is trained: BC preset `preset` on `demos` scripted demos per task. Rows
    from another recipe than `aloha-act` on 50 demos say which in their names."""

    demos: int = DEMOS
    preset: str = "aloha-act"
    action_patch: int | None = None
    """Actions per ACT token instead of the preset's (1: as LeRobot's and the published ACT)."""

    def label(self, src: str) -> str:
        """The ACT's name in a row: ACT (insertion), ACT (insertion, 200 demos), ..."""
        tags = [f"{self.demos} demos"] if self.demos != DEMOS else []
        if self.preset != "aloha-act":
            tags.append(f"{BC_PRESETS[self.preset].optim.steps // 1000} k updates")
        if self.action_patch is not None:
            tags.append(f"{self.action_patch} action(s) per token")
        return f"ACT ({', '.join([src, *tags])})"

    def run_dir(self, task: str, seed: int) -> Path:
        tags = f"_{self.demos}demos" if self.demos != DEMOS else ""
        tags += f"_{self.preset}" if self.preset != "aloha-act" else ""
        tags += f"_patch{self.action_patch}" if self.action_patch is not None else ""
        return ROOT / f"act_{task}{tags}_seed{seed}"


def act(task: str, seed: int, recipe: ActRecipe = ActRecipe()) -> Path:
    """`chunkrl train --preset <recipe's> --dataset <task demos>` (reused if it exists)."""
    run_dir = recipe.run_dir(task, seed)
    if not (run_dir / "policy.safetensors").exists():
        cfg = copy.deepcopy(BC_PRESETS[recipe.preset])
        cfg = replace(cfg, dataset=demos(task, recipe.demos))
        if recipe.action_patch is not None:
            cfg.policy.act = replace(cfg.policy.act, action_patch=recipe.action_patch)
        cfg.run = replace(cfg.run, run_dir=run_dir, seed=seed, overwrite=True, progress=False)
        cfg.eval = replace(cfg.eval, episodes=0)  # the rows below evaluate it
        t0 = time.time()
        train_bc(cfg)
        (run_dir / "train_seconds.txt").write_text(f"{time.time() - t0:.0f}\n")
    return run_dir / "policy.safetensors"


def eval_row(row: str, seed: int, policy_path: Path, task: str, extra: dict) -> dict:
    """50 episodes of `policy_path` on `task` (deterministic), one video; stored."""
    policy = load_policy(policy_path)
    t0 = time.time()
    results = evaluate(
        policy,
        f"aloha/{task}",
        EPISODES,
        executor_kwargs={"n_exec": extra["k"]},
        video_episodes=1,
        progress=False,
    )
    out_dir = ROOT / _slug(f"{row}_seed{seed}")
    report = write_report(results, out_dir / "eval", {"title": f"{row}, seed {seed}"}, fps=50)
    m = report["summary"]["mean"]
    result = {
        "row": row,
        "seed": seed,
        "task": task,
        "policy": str(policy_path),
        "eval_dir": str(out_dir / "eval"),
        "eval_seconds": time.time() - t0,
        "episodes": EPISODES,
        "strict_success": m["success"],
        "gym_success": m.get("stage4", 0.0),
        "max_stage": m.get("max_stage", 0.0),
        "return": m["return"],
        "length_success": m["length_success"],
        "video": report["videos"][0] if report["videos"] else None,
        **extra,
    }
    print(
        f"{row} seed {seed}: strict {m['success']:.2f}, gym-aloha {result['gym_success']:.2f}, "
        f"max stage {result['max_stage']:.2f}",
        flush=True,
    )
    store(result)
    return result


def recipe_info(recipe: ActRecipe) -> dict:
    """What a row stores of its ACT's recipe."""
    return {"act_demos": recipe.demos, "act_preset": recipe.preset}


def bc_rows(
    seed: int, which=("cube", "cube zero-shot", "insertion"), missing_only=False, recipe=ActRecipe()
) -> None:
    """The ACT rows of `seed` (`missing_only`: those not stored yet)."""
    rows = {
        "cube": ("transfer_cube", "transfer_cube", "cube", "on cube"),
        "cube zero-shot": ("transfer_cube", "insertion", "cube", "zero-shot on insertion"),
        "insertion": ("insertion", "insertion", "insertion", "on insertion"),
    }
    done = {(r["row"], r["seed"]) for r in stored_runs()} if missing_only else set()
    for trained_on, task, src, where in (rows[w] for w in which):
        row = f"{recipe.label(src)} {where}"
        path = act(trained_on, seed, recipe)
        secs = float((path.parent / "train_seconds.txt").read_text())
        for k in BC_K:
            if (f"{row}, k={k}", seed) not in done:
                eval_row(
                    f"{row}, k={k}",
                    seed,
                    path,
                    task,
                    {"train_seconds": secs, "k": k, **recipe_info(recipe)},
                )


def ppo(
    init: Path, preset: str, trainable: str, seed: int, steps: int, name: str, actor_lr, chunk
) -> dict:
    """`chunkrl finetune --preset <preset> --env.name aloha/insertion` from `init`; `chunk`
    (k, chunk-PPO only) keeps the preset's ~2048 env steps an iteration."""
    cfg = copy.deepcopy(PPO_PRESETS[preset])
    run_dir = ROOT / f"{name}_seed{seed}"
    cfg = replace(cfg, init=init)
    cfg.env = replace(cfg.env, name="aloha/insertion")
    cfg.ppo = replace(cfg.ppo, trainable=trainable, steps=steps)
    if actor_lr is not None:
        cfg.ppo = replace(cfg.ppo, actor_lr=actor_lr)
    if chunk is not None and cfg.ppo.chunk != 1:
        per_iter = cfg.ppo.chunk * cfg.ppo.rollout_chunks
        cfg.ppo = replace(cfg.ppo, chunk=chunk, rollout_chunks=round(per_iter / chunk))
    cfg.eval = replace(cfg.eval, final_episodes=0)  # eval_row runs the 50 episodes
    cfg.run = replace(cfg.run, run_dir=run_dir, seed=seed, overwrite=True, progress=False)
    t0 = time.time()
    r = finetune(cfg)
    return {
        "policy": run_dir / "policy.safetensors",
        "k": cfg.ppo.chunk,
        "trainable": trainable,
        "env_steps": r["env_steps"],
        "seconds": time.time() - t0,
        "raw_sps": r["raw_sps"],
        "rollout_over_sim_time": r["rollout_over_sim_time"],
        "curve": r["history"],
    }


def start_success(policy_path: Path, task: str) -> float:
    """Strict success of an RL row's starting ACT on `task` (k = 20, the rows' 50 episodes)."""
    results = evaluate(
        load_policy(policy_path),
        f"aloha/{task}",
        EPISODES,
        executor_kwargs={"n_exec": BC_K[0]},
        progress=False,
    )
    return float(np.mean([r.success for r in results]))


LEVELS = {"chunk": ("chunk-PPO", "aloha-chunk"), "action": ("action-PPO", "aloha-action")}


def rl_rows(which, seed, trainable, steps, actor_lr, chunk, levels, recipe=ActRecipe()) -> None:
    cross = which == "cross"
    which_bc = ("cube", "cube zero-shot") if cross else ("insertion",)
    bc_rows(seed, which_bc, missing_only=True, recipe=recipe)
    init = act("transfer_cube" if cross else "insertion", seed, recipe)
    # the start as it is now: an ACT retrained by later code or on another CPU can differ
    # from the one the stored ACT rows measured
    start = start_success(init, "insertion")
    for label, preset in (LEVELS[level] for level in levels):
        src = recipe.label("cube" if cross else "insertion")
        mode = trainable + (f", lr {actor_lr:g}" if actor_lr is not None else "")
        if chunk is not None and label == "chunk-PPO":
            mode += f", k={chunk}"
        if steps != DEFAULT_STEPS:
            mode += f", {steps // 1000} k steps"
        name = f"{label} [{mode}] from {src}"
        r = ppo(init, preset, trainable, seed, steps, _slug(name), actor_lr, chunk)
        info = {k: v for k, v in r.items() if k != "policy"}
        info |= {"init_strict_success": start, **recipe_info(recipe)}
        eval_row(
            f"{src} + {label} [{mode}] on insertion",
            seed,
            r["policy"],
            "insertion",
            info,
        )
        if cross:
            eval_row(
                f"{src} + {label} [{mode}] back on cube",
                seed,
                r["policy"],
                "transfer_cube",
                {"k": r["k"], "trainable": trainable, "env_steps": r["env_steps"]},
            )


def _slug(name: str) -> str:
    """A folder name for a row: letters, digits, `.-_` only."""
    return "".join(c if c.isalnum() or c in ".-_" else "_" for c in name).strip("_")


def stored_runs() -> list[dict]:
    return json.loads(RESULTS.read_text())["runs"] if RESULTS.exists() else []


def store(result: dict) -> None:
    row = {**result, "date": str(date.today()), "machine": platform.node()}
    upsert_row(RESULTS, row, key=("row", "seed"), nest="runs")


def converged_at(curve: list[dict], final: float) -> int | None:
    """Env steps of the first periodic evaluation within 0.05 of the run's final success
    (10 episodes each; a run that never succeeds has none)."""
    for point in curve:
        if point["success"] >= final - 0.05:
            return int(point["env_steps"])
    return None


def pooled_ci(rows: list[dict]) -> tuple[float, float]:
    """Bootstrap 95 % interval of the strict success over the rows' episodes pooled, from the
    stored rates and episode counts (the repo's JSON is enough to print it)."""
    n = [r.get("episodes", EPISODES) for r in rows]
    return pooled_success_ci([r["strict_success"] for r in rows], n)


def _starts(rows: list[dict]) -> str:
    """The RL rows' starting ACTs as measured with them (— where a row did not measure it)."""
    got = [r.get("init_strict_success") for r in rows]
    return "—" if all(g is None for g in got) else " / ".join(_f2(g) for g in got)


def _f2(x) -> str:
    return "—" if x is None else f"{x:.2f}"


def table() -> str:
    runs = json.loads(RESULTS.read_text())["runs"]
    lines = [
        "| row | seeds | strict success | per seed | starting ACT, per seed | pooled 95 % CI "
        "| gym-aloha success | max stage | return | env steps | converged at | minutes |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in dict.fromkeys(r["row"] for r in runs):
        rs = sorted((r for r in runs if r["row"] == row), key=lambda r: r["seed"])
        s = np.array([r["strict_success"] for r in rs])
        lo, hi = pooled_ci(rs)
        steps = [r.get("env_steps") for r in rs if r.get("env_steps")]
        conv = [
            converged_at(r["curve"], r["strict_success"])
            for r in rs
            if r.get("curve") and r["strict_success"] > 0
        ]
        secs = [x for x in (r.get("seconds") or r.get("train_seconds") for r in rs) if x]
        lines.append(
            f"| {row} | {', '.join(str(r['seed']) for r in rs)} | {s.mean():.2f} ± {s.std():.2f} "
            f"| {' / '.join(f'{x:.2f}' for x in s)} | {_starts(rs)} | [{lo:.2f}, {hi:.2f}] "
            f"| {np.mean([r['gym_success'] for r in rs]):.2f} "
            f"| {np.mean([r['max_stage'] for r in rs]):.2f} "
            f"| {np.mean([r['return'] for r in rs]):.1f} "
            f"| {int(np.mean(steps)) if steps else '—'} "
            f"| {', '.join(str(c) if c else '—' for c in conv) if conv else '—'} "
            f"| {f'{np.mean(secs) / 60:.1f}' if secs else '—'} |"
        )
    return "\n".join(lines)


def plot_curves() -> None:
    """One colour per row, one line style per seed (the legend names each row once)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [r for r in json.loads(RESULTS.read_text())["runs"] if r.get("curve")]
    if not runs:
        return
    rows = list(dict.fromkeys(r["row"] for r in runs))
    colours = plt.get_cmap("tab20")
    styles = ("-", "--", ":", "-.")
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5 + 0.15 * len(rows)))
    for r in runs:
        x = [p["env_steps"] for p in r["curve"]]
        i = rows.index(r["row"])
        style = {"color": colours(i % 20), "ls": styles[r["seed"] % 4], "marker": "o", "ms": 3}
        a1.plot(x, [p["success"] for p in r["curve"]], **style)
        a2.plot(x, [p.get("max_stage", 0) for p in r["curve"]], **style)
    a1.set(xlabel="env steps", ylabel="strict success (insertion, 10 ep.)", ylim=(-0.02, 1.02))
    a2.set(xlabel="env steps", ylabel="mean max stage (0-4)", ylim=(0, 4.1))
    handles = [plt.Line2D([], [], color=colours(i % 20), lw=3) for i in range(len(rows))]
    handles += [plt.Line2D([], [], color="k", ls=ls) for ls in styles[:3]]
    labels = [row.replace(" on insertion", "") for row in rows] + ["seed 0", "seed 1", "seed 2"]
    fig.tight_layout(rect=(0, 0.09 * (len(rows) + 3) / 4, 1, 1))
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=7, frameon=False)
    fig.savefig(CURVES, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--rows", nargs="+", choices=("bc", "bc-insertion", "cross", "in-task"), default=["bc"]
    )
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument(
        "--trainable", default="heads", choices=("heads", "action_head", "residual", "all")
    )
    ap.add_argument("--steps", type=int, default=DEFAULT_STEPS, help="PPO env steps per run")
    ap.add_argument(
        "--actor-lr", type=float, help="PPO actor learning rate (default: the preset's)"
    )
    ap.add_argument(
        "--chunk", type=int, help="k of chunk-PPO (default: the preset's 8; same steps/iter)"
    )
    ap.add_argument(
        "--levels", nargs="+", choices=list(LEVELS), help="default: cross both, in-task chunk"
    )
    ap.add_argument(
        "--demos", type=int, default=DEMOS, help="scripted demos per task the ACTs learn from"
    )
    ap.add_argument(
        "--act-preset", default="aloha-act", choices=[p for p in BC_PRESETS if "act" in p]
    )
    ap.add_argument("--table", action="store_true", help="print the stored rows, plot curves")
    args = ap.parse_args()
    if args.table:
        print(table())
        plot_curves()
        return
    recipe = ActRecipe(args.demos, args.act_preset)
    for seed in args.seeds:
        for which in args.rows:
            if which == "bc":
                bc_rows(seed, recipe=recipe)
            elif which == "bc-insertion":
                bc_rows(seed, ("insertion",), recipe=recipe)
            else:
                levels = args.levels or (("chunk", "action") if which == "cross" else ("chunk",))
                rl_rows(
                    which,
                    seed,
                    args.trainable,
                    args.steps,
                    args.actor_lr,
                    args.chunk,
                    levels,
                    recipe,
                )


if __name__ == "__main__":
    main()
