"""Which sampler, and which steering settings under it: evaluation-only screens on the
`pusht-dp` policies that benchmarks/pusht_sg_ac.py trained (runs/bench/pusht/dp_seed*).

    .venv/bin/python benchmarks/pusht_sampler_screen.py --screen sampler --seeds 0 1
    .venv/bin/python benchmarks/pusht_sampler_screen.py --screen steering --seeds 0 1
    .venv/bin/python benchmarks/pusht_sampler_screen.py --screen updates --seeds 0 1
    .venv/bin/python benchmarks/pusht_sampler_screen.py --screen updates --updates 240000 \
        --train-threads 1 --seeds S        # S = 0 and 1, side by side
    .venv/bin/python benchmarks/pusht_sampler_screen.py --screen retune --seeds 0 1
    .venv/bin/python benchmarks/pusht_sampler_screen.py --screen ac-motion --updates 240000 \
        --seeds 0 1
    .venv/bin/python benchmarks/pusht_sampler_screen.py --screen ddim30 --updates 240000 --seeds S
    .venv/bin/python benchmarks/pusht_sampler_screen.py --screen sg-past --updates 240000 --seeds 0 1
    .venv/bin/python benchmarks/pusht_sampler_screen.py --screen sg-weight --weights 0.3 0.5 1 2.23 \
        --seeds S                                                   # S = 0 and 2, side by side
    .venv/bin/python benchmarks/pusht_sampler_screen.py --screen sg-weight --weights 0.1 0.3 --seeds 1
    .venv/bin/python benchmarks/pusht_sampler_screen.py --screen sg-weight --weights 0.3 \
        --taus 0.995 0.999 --seeds S                                # S = 0 and 2, side by side
    .venv/bin/python benchmarks/pusht_sampler_screen.py --screen bid-parts --seeds S  # S = 0 and 2
        (run as two halves side by side: --methods "BID, keep half (7 of 15)" "BID, pick by
        contrast alone", then --methods "BID, whole-chunk norm" "BID, decay 0.9")

sampler:  vanilla DP and SG+AC (w 0.25, tau 0.97: the DDIM-10 table's settings), closed
          loop, P = 0, with DDIM (eta 0) or DDPM (eta 1) over 10 / 30 / 100 of the 100 steps
steering: under DDPM-30, closed loop, P = 0: AC alone, SG alone and both, at the
          settings listed in STEERING
updates:  DP and SG+AC (w 0.1, tau 0.99) at P = 0 and 1 under DDPM-30, and BID (as in the
          table) at P = 0, on policies trained `--updates` long (`chunkrl train --preset
          pusht-dp --optim.steps N`, into runs/bench/pusht/dp<N/1000>k_seed*): 120 000 against
          the 60 000-update table, 240 000 against the 120 000-update one
retune:   under DDPM-30, closed loop, P = 0, on the 120 000-update `pusht-dp` policies: SG+AC
          around the table's w 0.1 of then / tau 0.99 (RETUNE), into pusht_retune_120k.json
ac-motion: under DDPM-30 on the `--updates` policies, SG 0.1 with adaptive chunking that
          compares the two first actions as motions from the agent's position (`MotionAC`,
          this script only): tau 0.9 / 0.97 / 0.99 at P = 0, 0.99 at P = 1; and the library's
          AC (tau 0.99) counted: how often it replaces the queue, by the queued action's size
          in normalised units (Push-T's actions are target positions, so the library's cosine
          compares points of the arena, not motions)
ddim30:   the paper's sampler (DDIM-30, eta 0) on the `--updates` policies: DP, SG+AC at the
          table's w 0.1 / tau 0.99 of then and at w 0.25 / tau 0.97, and BID (weak policy sampled
          the same way), at P = 0, then the three cheap methods at P = 1
sg-past:  SG+AC (w 0.1, tau 0.99, DDPM-30) at P = 0 and 1 on the `--updates` policies again,
          once self-guidance's past condition c_{t-1} is normalised with c_t's slot statistics
          (it had its own slots'), and DP at P = 0 on the first seed (what the change leaves
          alone: it must repeat the updates screen's cell)
sg-weight: SG+AC (tau 0.99, DDPM-30) at w 0.1 / 0.3 / 0.5 / 1 / 2.23 (So et al.'s stochastic
          Push-T weight), or `--weights` (and `--taus`), at P = 0, 1, 2 on the table's policies
          (runs/bench/pusht/dp_seed*): w 0.1 was chosen while the past condition had its own
          slots' statistics (see sg-past); seed 1, trained again after the screen of seeds 0
          and 2, checks the choice on a seed that did not make it
bid-parts: BID as in the table (the reference sampler's rule) with one of the four choices in
          which chunkrl's first BID departed from it put back (`BID_PARTS`, this script only):
          keep half the samples (7 of 15, not 15 // 3 = 5); pick by forward contrast alone (no
          coherence cost); distance as one norm over the whole chunk (not the mean of per-step
          ones: about sqrt(h) times larger, so the coherence cost, still per step, weighs less
          in the pick); coherence weights 0.9^t (not 0.5^t); P = 1, on the table's policies,
          50 episodes a cell (the reference's 50-episode cells of 2026-12-21 are its baseline:
          the same evaluation), into pusht_bid_parts.json; `--methods` picks some of them.
          The fifth departure (an arbitrary half dropped at an episode's first step) is not
          screened
Policies missing under runs/bench/pusht/ are trained first (pusht_sg_ac.py's `train`).
100 episodes a cell (evaluation seeds 1 000 000 + j), 50 envs; cells already in the output
are skipped. Rows: benchmarks/results/pusht_sampler_screen.json (retune and sg-weight: their
own files, pusht_retune_120k.json and pusht_sg_weight.json).
"""

from __future__ import annotations

import argparse
import json
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch
from bench_setup import machine
from pusht_sg_ac import WEAK_STEP, train  # the table's policies (benchmarks/ is on the path)
from rows_file import upsert_row

from chunkrl.envs.pusht import OBS_SLICES
from chunkrl.eval import evaluate
from chunkrl.eval.report import summarize_results
from chunkrl.policies import load_policy
from chunkrl.steering import BIDSource
from chunkrl.steering.executors import EXECUTORS, AdaptiveChunking

OUT = Path("benchmarks/results/pusht_sampler_screen.json")
RETUNE_OUT = Path("benchmarks/results/pusht_retune_120k.json")
SG_WEIGHT_OUT = Path("benchmarks/results/pusht_sg_weight.json")
BID_PARTS_OUT = Path("benchmarks/results/pusht_bid_parts.json")
METHODS = {  # name -> (self-guidance weight, executor, executor kwargs)
    "DP": (0.0, "closed_loop", {}),
    "SG 0.25+AC 0.97": (0.25, "adaptive", {"tau": 0.97}),
    "AC 0.97": (0.0, "adaptive", {"tau": 0.97}),
    "SG 0.1": (0.1, "closed_loop", {}),
    "SG 0.1+AC 0.97": (0.1, "adaptive", {"tau": 0.97}),
    "SG 0.1+AC 0.99": (0.1, "adaptive", {"tau": 0.99}),
    "SG 0.1+AC 0.995": (0.1, "adaptive", {"tau": 0.995}),
    "SG 0.1+AC 0.98": (0.1, "adaptive", {"tau": 0.98}),
    "SG 0.05+AC 0.99": (0.05, "adaptive", {"tau": 0.99}),
    "BID": (0.0, "replan", {}),  # the table's BID: 15 strong + 15 weak samples
    "SG 0.1+AC 0.99 counted": (0.1, "adaptive_counted", {"tau": 0.99}),
    "SG 0.1+AC-motion 0.9": (0.1, "adaptive_motion", {"tau": 0.9}),
    "SG 0.1+AC-motion 0.97": (0.1, "adaptive_motion", {"tau": 0.97}),
    "SG 0.1+AC-motion 0.99": (0.1, "adaptive_motion", {"tau": 0.99}),
    # the sg-past screen: the same settings, measured again after a change of the code
    "DP, rerun": (0.0, "closed_loop", {}),
    "SG 0.1+AC 0.99, c_t-1 in c_t's units": (0.1, "adaptive", {"tau": 0.99}),
}
SG_WEIGHTS = (0.1, 0.3, 0.5, 1.0, 2.23)
"""The sg-weight screen's default weights (larger ones now that the past condition is right);
its cells are named "SG <w>+AC <tau>" and added to METHODS as they are asked for."""
SAMPLERS = [("ddim", 10), ("ddim", 30), ("ddpm", 10), ("ddpm", 30), ("ddpm", 100)]
STEERING = ["AC 0.97", "SG 0.1", "SG 0.1+AC 0.97", "SG 0.1+AC 0.99"]
RETUNE = ["SG 0.1+AC 0.995", "SG 0.1+AC 0.98", "SG 0.05+AC 0.99"]
AC_MOTION = [(m, 0.0) for m in METHODS if "counted" in m or "motion" in m]
AC_MOTION.append(("SG 0.1+AC-motion 0.99", 1.0))
NORM_BINS = (0.0, 0.5, 1.0, 2.0, np.inf)


class CountedAC(AdaptiveChunking):
    """The library's adaptive chunking, recording each merge: the queued first action's
    norm in normalised units and whether the queue was replaced."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.agent = np.zeros((self.num_envs, 2), np.float32)
        self.merges: list[tuple[float, bool]] = []

    def replaces(self, i, chunk) -> bool:
        """The library's rule: cosine of the two first actions in normalised units."""
        return self.similarity(self.queue[i, 0], chunk[0]) < self.tau

    def merge(self, i, chunk) -> None:
        replace = self.replaces(i, chunk)
        self.merges.append(
            (float(np.linalg.norm((self.queue[i, 0] - self.mean) / self.std)), replace)
        )
        if replace:
            self.queue[i], self.remaining[i] = chunk, self.chunk_size

    def replaced_share(self) -> dict:
        """Share of merges that replaced the queue, overall and by the norm bins."""
        norms, replaced = (np.array(v) for v in zip(*self.merges))
        out = {"all": float(replaced.mean())}
        for lo, hi in zip(NORM_BINS[:-1], NORM_BINS[1:]):
            m = (norms >= lo) & (norms < hi)
            out[f"{lo}-{hi}"] = [int(m.sum()), float(replaced[m].mean()) if m.any() else None]
        return out


class MotionAC(CountedAC):
    """The lever: cosine of the two first actions as motions from the agent's position."""

    def replaces(self, i, chunk) -> bool:
        """Cosine of the two moves the first actions ask for, scaled by the action std."""
        a = (self.queue[i, 0] - self.agent[i]) / self.std
        b = (chunk[0] - self.agent[i]) / self.std
        return float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-8)) < self.tau


EXECUTORS.update(adaptive_counted=CountedAC, adaptive_motion=MotionAC)  # this process only


class _ContrastOnlyBID(BIDSource):
    """The pick by forward contrast alone: the kept samples' coherence costs are dropped."""

    def most_coherent(self, samples, prior, valid):
        kept, cost = super().most_coherent(samples, prior, valid)
        return kept, torch.zeros_like(cost)


class _WholeChunkNormBID(BIDSource):
    """Forward contrast with a chunk distance of one norm over the flattened chunk."""

    @staticmethod
    def forward_contrast(strong, weak):
        flat_s, flat_w = strong.flatten(2), weak.flatten(2)
        k = max(1, strong.shape[1] // 2)
        d_pos = torch.cdist(flat_s, flat_s).sort(-1).values[..., 1 : k + 1]  # not itself
        d_neg = torch.cdist(flat_s, flat_w).sort(-1).values[..., :k]
        return d_pos.mean(-1) - d_neg.mean(-1)


# BID costs 30x: 50 episodes, compared with the reference's own 50-episode cells of 2026-12-21
BID_PARTS_EPISODES = 50
BID_PARTS = {  # name -> (BIDSource class, its kwargs): the reference with one choice put back
    "BID, keep half (7 of 15)": (BIDSource, {"modes": 2}),
    "BID, pick by contrast alone": (_ContrastOnlyBID, {}),
    "BID, whole-chunk norm": (_WholeChunkNormBID, {}),
    "BID, decay 0.9": (BIDSource, {"rho": 0.9}),
}
for _name in BID_PARTS:
    METHODS[_name] = (0.0, "replan", {})


def cells(screen, seeds, updates=120_000, weights=(), taus=(0.99,)) -> list[tuple]:
    if screen == "sampler":
        return [
            (s, m, sampler, n)
            for s in seeds
            for m in ("DP", "SG 0.25+AC 0.97")
            for sampler, n in SAMPLERS
        ]
    if screen == "ddim30":
        run, sg_ac = f"dp{updates // 1000}k", ("DP", "SG 0.1+AC 0.99", "SG 0.25+AC 0.97")
        first = [(s, m, "ddim", 30, run, 0.0) for s in seeds for m in (*sg_ac, "BID")]
        return first + [(s, m, "ddim", 30, run, 1.0) for s in seeds for m in sg_ac]
    if screen == "sg-past":
        run, sg = f"dp{updates // 1000}k", "SG 0.1+AC 0.99, c_t-1 in c_t's units"
        cells = [(s, sg, "ddpm", 30, run, p) for s in seeds for p in (0.0, 1.0)]
        return [(seeds[0], "DP, rerun", "ddpm", 30, run, 0.0), *cells]
    if screen == "sg-weight":
        grid = [(w, tau) for w in weights or SG_WEIGHTS for tau in taus]
        for w, tau in grid:
            METHODS.setdefault(f"SG {w:g}+AC {tau:g}", (w, "adaptive", {"tau": tau}))
        return [
            (s, f"SG {w:g}+AC {tau:g}", "ddpm", 30, "dp", p)
            for p in (0.0, 1.0, 2.0)
            for w, tau in grid
            for s in seeds
        ]
    if screen == "bid-parts":
        return [(s, m, "ddpm", 30, "dp", 1.0) for m in BID_PARTS for s in seeds]
    if screen == "ac-motion":
        run = f"dp{updates // 1000}k"
        return [(s, m, "ddpm", 30, run, p) for s in seeds for m, p in AC_MOTION]
    if screen in ("steering", "retune"):
        methods = STEERING if screen == "steering" else RETUNE
        return [(s, m, "ddpm", 30) for m in methods for s in seeds]
    run = f"dp{updates // 1000}k"
    bid = [(s, "BID", "ddpm", 30, run, 0.0) for s in seeds] if updates > 120_000 else []
    return [
        (s, m, "ddpm", 30, run, p)
        for s in seeds
        for p in (0.0, 1.0)
        for m in ("DP", "SG 0.1+AC 0.99")
    ] + bid


def run_cell(seed, method, sampler, steps, run="dp", perturb=0.0, threads=0, episodes=100) -> dict:
    """One cell; `threads`: torch threads for a policy it trains (0: every core; 1 for seeds
    trained side by side, which on 2 threads each ran 7x slower)."""
    w, executor, kwargs = METHODS[method]
    kwargs = dict(kwargs)
    updates = None if run == "dp" else int(run[2:-1]) * 1000
    run_dir = train(seed, run, updates, threads)
    policy = load_policy(run_dir / "policy.safetensors").eval()
    policy.set_sampling(sg_weight=w, sampler=sampler, sample_steps=steps)
    source = None
    if method == "BID" or method in BID_PARTS:
        weak = load_policy(run_dir / "checkpoints" / f"policy_{WEAK_STEP:07d}.safetensors").eval()
        weak.set_sampling(sampler=sampler, sample_steps=steps)
        cls, bid_kwargs = BID_PARTS.get(method, (BIDSource, {}))
        source = cls(policy, weak, samples=15, **bid_kwargs)
    if executor in ("adaptive_counted", "adaptive_motion"):
        kwargs.update(
            action_mean=policy.normalizer.act_mean.numpy(),
            action_std=policy.normalizer.act_std.numpy(),
        )
        source = _agent_telling_source(policy)
    t0 = time.perf_counter()
    results = evaluate(
        policy,
        "pusht/pusht",
        episodes,
        executor=executor,
        executor_kwargs=dict(kwargs),
        envs_per_task=50,
        perturb=perturb,
        chunk_source=source,
        progress=False,
    )
    m = summarize_results(results)["mean"]
    extra = {} if run == "dp" and perturb == 0 else {"policy": run, "perturb": perturb}
    if source is not None and hasattr(source, "executor"):
        extra["replaced_share"] = source.executor.replaced_share()
    return {
        **extra,
        "seed": seed,
        "method": method,
        "episodes": episodes,
        "sampler": sampler,
        "steps": steps,
        "score": m["score"],
        "success": m["success"],
        "seconds": time.perf_counter() - t0,
    }


def _agent_telling_source(policy):
    """Chunks from `policy`, telling the executor each queried env's agent position (the
    first two values of the newest stacked frame: frames are stacked oldest first)."""
    lo, hi = OBS_SLICES["agent"]
    newest = (policy.config.obs_frames - 1) * policy.config.raw_obs_dim

    def source(obs, ids, ex):
        ex.agent[ids] = obs[:, newest + lo : newest + hi]
        source.executor = ex
        return policy.predict(obs, deterministic=True)

    return source


def _key(seed, method, sampler, steps, run="dp", perturb=0.0) -> tuple:
    return seed, method, sampler, steps, run, float(perturb)


def main() -> None:
    torch.set_num_threads(1)
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--screen",
        choices=[
            "sampler",
            "steering",
            "updates",
            "retune",
            "ac-motion",
            "ddim30",
            "sg-past",
            "sg-weight",
            "bid-parts",
        ],
        required=True,
    )
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1])
    ap.add_argument(
        "--updates", type=int, default=120_000, help="the updates and ac-motion screens' policies"
    )
    ap.add_argument("--train-threads", type=int, default=0)
    ap.add_argument(
        "--weights", nargs="*", type=float, default=[], help="sg-weight: these (default: all)"
    )
    ap.add_argument("--taus", nargs="*", type=float, default=[0.99], help="sg-weight: AC's tau")
    ap.add_argument("--methods", nargs="*", default=[], help="only these cells' methods")
    args = ap.parse_args()
    out = {"retune": RETUNE_OUT, "sg-weight": SG_WEIGHT_OUT, "bid-parts": BID_PARTS_OUT}
    out = out.get(args.screen, OUT)
    rows = json.loads(out.read_text()) if out.exists() else []
    done = {
        _key(
            r["seed"],
            r["method"],
            r["sampler"],
            r["steps"],
            r.get("policy", "dp"),
            r.get("perturb", 0.0),
        )
        for r in rows
    }
    for cell in cells(args.screen, args.seeds, args.updates, args.weights, args.taus):
        if _key(*cell) in done or (args.methods and cell[1] not in args.methods):
            continue
        episodes = BID_PARTS_EPISODES if args.screen == "bid-parts" else 100
        row = run_cell(*cell, threads=args.train_threads, episodes=episodes)
        if args.screen in ("sg-weight", "bid-parts"):
            row = {"policy": "dp", "perturb": cell[5], **row, "date": str(date.today())}
            row["machine"] = machine()
        print(json.dumps(row), flush=True)
        upsert_row(out, row)  # seeds may run as parallel processes on the same file


if __name__ == "__main__":
    main()
