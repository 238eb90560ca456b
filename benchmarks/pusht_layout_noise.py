"""How much does the evaluation layout alone move a Push-T cell of Table 1?

    .venv/bin/python benchmarks/pusht_layout_noise.py --seed S   # S = 0, 1, 2
    # -> benchmarks/results/pusht_layout_noise_seed<S>.json

A diffusion policy draws its sampling noise for the batch of envs it is queried with, so an
episode's outcome depends on which envs run beside it (not only on its start): the same policy,
starts and settings give other episodes with another number of envs. Table 1 keeps one layout
(50 envs per cell); this script measures the same cells (`benchmarks/pusht_sg_ac.py`'s
`run_cell`, 100 episodes) with 50, 25 and 10 envs, for DP and SG+AC at P = 0 and 1, so a gap
between two methods on one seed can be read against the spread the layout alone makes.
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import date
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import pusht_sg_ac as table  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--layouts", type=int, nargs="+", default=[50, 25, 10])
    ap.add_argument("--methods", nargs="+", default=["DP", "SG+AC"])
    ap.add_argument("--perturb", type=float, nargs="+", default=[0.0, 1.0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--out", type=Path, help="default: results/pusht_layout_noise_seed<S>.json")
    args = ap.parse_args()
    out = args.out or Path(f"benchmarks/results/pusht_layout_noise_seed{args.seed}.json")
    rows = []
    for method in args.methods:
        for p in args.perturb:
            for envs in args.layouts:
                spec = table.METHODS[method]
                cell = table.run_cell(args.seed, method, spec, p, args.episodes, envs)
                rows.append(cell)
                print(
                    f"{method} P={p:g} seed {args.seed}, {envs} envs: score {cell['score']:.3f}, "
                    f"success {cell['success']:.2f} ({cell['eval_seconds']:.0f} s)",
                    flush=True,
                )
    spread = {}
    for method in args.methods:
        for p in args.perturb:
            scores = [r["score"] for r in rows if r["method"] == method and r["perturb"] == p]
            spread[f"{method} P={p:g}"] = max(scores) - min(scores)
    record = {"rows": rows, "score_range_over_layouts": spread, "date": str(date.today())}
    out.write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(spread, indent=2))


if __name__ == "__main__":
    main()
