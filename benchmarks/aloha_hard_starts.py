"""Which Insertion starts the fine-tuned ACTs fail, and whether the scripted expert solves them.

    .venv/bin/python benchmarks/aloha_lever_screen.py --name preset_2M --seeds 0 1 2 --reeval 200
    .venv/bin/python benchmarks/aloha_hard_starts.py --runs preset_2M goal_replay0.3_2M clip0.2_2M

Reads the per-episode successes that `aloha_lever_screen.py --reeval` stored in
benchmarks/results/aloha_pilots.json (every run's policy on the same held-out starts), counts
per start how many policies fail it, relates that to where the objects lie (a start is an
"edge" start when the peg's or the socket's y is within `--margin` of the end of its sampling
range, 0.4-0.6 m; the starts of the demos, `--demos`, the 50 by default, are counted the
same way), and runs the scripted expert on the starts every policy fails. Writes
benchmarks/results/aloha_hard_starts.json (`--out`).
"""

from __future__ import annotations

import argparse
import json
from datetime import date
from pathlib import Path

import h5py
import numpy as np

from chunkrl.core import EVAL_SEED_BASE
from chunkrl.envs import make_env
from chunkrl.envs.aloha import sample_object_pose
from chunkrl.experts.aloha import AlohaExpert

PILOTS = Path("benchmarks/results/aloha_pilots.json")
OUT = Path("benchmarks/results/aloha_hard_starts.json")
DEMOS = Path("runs/bench/aloha/demos_insertion_50.h5")  # benchmarks/aloha_act_rl.py's
Y_RANGE = (0.4, 0.6)  # gym-aloha's y range for both the peg and the socket


def stored_successes(runs: list[str]) -> tuple[list[str], np.ndarray]:
    """(`run seed` labels, successes `(policies, episodes)`) of the stored re-evaluations; a
    run measured again (another date or machine) counts once, by its latest row."""
    latest = {
        (r["run"].removeprefix("screen_"), r["reeval_of_seed"]): r
        for r in json.loads(PILOTS.read_text())["runs"]
        if "reeval_of_seed" in r and r["run"].removeprefix("screen_") in runs
    }
    rows = list(latest.values())
    if not rows:
        raise SystemExit(f"no --reeval rows for {runs} in {PILOTS}")
    n = min(len(r["episode_success"]) for r in rows)
    labels = [f"{r['run'].removeprefix('screen_')} seed {r['reeval_of_seed']}" for r in rows]
    return labels, np.array([[c == "1" for c in r["episode_success"][:n]] for r in rows])


def is_edge(seeds, margin: float) -> np.ndarray:
    """Whether the peg's or the socket's y of each start lies within `margin` of a range end."""
    ys = np.stack([sample_object_pose("insertion", int(s)) for s in seeds])[:, [1, 8]]
    return ((ys - Y_RANGE[0] <= margin) | (Y_RANGE[1] - ys <= margin)).any(1)


def demo_seeds(path: Path) -> list[int]:
    with h5py.File(path) as f:
        return [int(ep.attrs["seed"]) for ep in f["data"].values()]


def expert_success(env, seed: int) -> bool:
    """The scripted expert's strict success from the held-out start `seed`."""
    expert = AlohaExpert("insertion")
    obs, _ = env.reset(seed=seed)
    for _ in range(400):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            return bool(info["success"])
    return False


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs="+", required=True, help="lever names of the screen")
    ap.add_argument("--margin", type=float, default=0.02, help="edge band in metres")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--demos", type=Path, default=DEMOS, help="whose edge starts to count")
    args = ap.parse_args()
    labels, success = stored_successes(args.runs)
    episodes = success.shape[1]
    edge = is_edge(EVAL_SEED_BASE + np.arange(episodes), args.margin)
    env = make_env("aloha/insertion")
    failed_by = (~success).sum(0)
    all_fail = np.flatnonzero(failed_by == len(labels))
    out = {
        "policies": labels,
        "episodes": episodes,
        "margin_m": args.margin,
        "edge_fraction": float(edge.mean()),
        "demos": str(args.demos),
        "demo_edge_starts": int(is_edge(demo_seeds(args.demos), args.margin).sum()),
        "success_edge": float(success[:, edge].mean()),
        "success_inner": float(success[:, ~edge].mean()),
        "per_policy_edge_inner": {
            label: [float(row[edge].mean()), float(row[~edge].mean())]
            for label, row in zip(labels, success)
        },
        "starts_by_policies_failing": np.bincount(failed_by, minlength=len(labels) + 1).tolist(),
        "edge_fraction_by_policies_failing": [
            float(edge[failed_by == k].mean()) if (failed_by == k).any() else None
            for k in range(len(labels) + 1)
        ],
        "failed_by_all": all_fail.tolist(),
        "expert_on_failed_by_all": [expert_success(env, EVAL_SEED_BASE + int(j)) for j in all_fail],
        "command": f"benchmarks/aloha_hard_starts.py --runs {' '.join(args.runs)} --out {args.out}"
        + (f" --demos {args.demos}" if args.demos != DEMOS else ""),
        "date": date.today().isoformat(),
    }
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps({k: v for k, v in out.items() if k != "policies"}, indent=1))


if __name__ == "__main__":
    main()
