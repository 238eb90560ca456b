"""BC training throughput (samples/s) of chunkrl's ACT vs LeRobot 0.4.4's ACT, same size, same data.

    .venv/bin/python benchmarks/lerobot_act_compare.py

LeRobot is not a project dependency (it pins torch<2.11 and pulls datasets/pyarrow/...); install
it beside the venv without touching its pins:

    .venv/bin/pip install --no-deps --target runs/lerobot_pkg lerobot==0.4.4 draccus==0.10.0 \
        "einops<0.9" "huggingface-hub<0.36" "accelerate<2" "deepdiff<9" orderly-set pyserial \
        mergedeep pyyaml pyyaml-include toml typing-inspect mypy-extensions "termcolor<4"

Its heavy imports that a state-only ACT never calls (datasets, pandas, pyarrow, torchvision,
diffusers, av) are replaced by inert stub modules when they are not installed (`_stub_missing`,
chunkrl.data.lerobot_import).

All are state-only ACT with a CVAE: d_model 128, 4 heads, 2 encoder layers (and 2 CVAE
encoder layers), 1 decoder layer, ff 512, latent 32, dropout 0.1, kl_weight 10, chunk 20, trained
on the same pre-sampled batches of 64 windows from the 50 scripted ALOHA transfer-cube demos,
with the same observation tokens (joints; scene): chunkrl as `train --preset aloha-act` builds
it (4 actions per CVAE input token and per decoder query), chunkrl with one action per token
(ACT as published, `--policy.act.action-patch 1`), and LeRobot.
One update is what each library's training loop does per step: chunkrl's `train_bc` (normalise
inside `policy.loss`, backward, clip 1.0, AdamW) and LeRobot's `lerobot_train` (its preprocessor
pipeline normalises the batch, `policy.forward`, backward, clip 1.0, AdamW). Batch sampling is
outside the timed loop. The sides alternate A B C A B C; run it with nothing else on the
machine (other torch processes oversubscribe the 2 cores and distort every number).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import types
from collections.abc import Callable
from datetime import date
from pathlib import Path

import torch

from chunkrl.algos import BC_PRESETS
from chunkrl.data import make_chunk_windows, read_episodes
from chunkrl.data.lerobot_import import missing_stub_finder
from chunkrl.envs import get_suite
from chunkrl.policies.act import ACTPolicy, ACTPolicyConfig

ROOT = Path(__file__).resolve().parents[1]
LEROBOT_DIR = ROOT / "runs" / "lerobot_pkg"
LEROBOT_VERSION = "0.4.4"
HEAVY = ("datasets", "pandas", "pyarrow", "torchvision", "diffusers", "av")
BATCH, CHUNK, LR, WD, CLIP = 64, 20, 3e-4, 1e-4, 1.0
PRESET = BC_PRESETS["aloha-act"].policy.act  # chunkrl's ACT as `train --preset aloha-act`
SIZES = {k: getattr(PRESET, k) for k in ("d_model", "heads", "enc_layers", "dec_layers", "ff_dim")}
TOKENS = {k: list(v) for k, v in get_suite("aloha/transfer_cube").obs_groups.items()}
# LeRobot's inputs: observation.state = joints (qpos, qvel); the rest is environment_state
TIMING_SPLIT = {"observation.state": (0, 28), "observation.environment_state": (28, None)}


def _stub_missing() -> list[str]:
    """Stub the heavy packages LeRobot imports at module level but ACT never calls."""
    finder = missing_stub_finder(HEAVY)
    if finder.roots:
        sys.meta_path.insert(0, finder)
    return sorted(finder.roots)


def import_lerobot():
    sys.path.insert(0, str(LEROBOT_DIR))
    stubbed = _stub_missing()
    try:
        from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
        from lerobot.policies.act.configuration_act import ACTConfig
        from lerobot.policies.act.modeling_act import ACTPolicy as LeACTPolicy
        from lerobot.policies.act.processor_act import make_act_pre_post_processors
    except ImportError as e:
        sys.exit(
            f"cannot import lerobot ({e}); install it with: .venv/bin/pip install --no-deps "
            f"--target {LEROBOT_DIR.relative_to(ROOT)} lerobot=={LEROBOT_VERSION} (and its small "
            "pure-Python deps, see this script's docstring)"
        )
    api = types.SimpleNamespace(
        FeatureType=FeatureType,
        NormalizationMode=NormalizationMode,
        PolicyFeature=PolicyFeature,
        ACTConfig=ACTConfig,
        ACTPolicy=LeACTPolicy,
        make_processors=make_act_pre_post_processors,
    )
    return api, stubbed


# --- the two update steps -------------------------------------------------------------------
def _n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def make_chunkrl(windows, action_patch: int) -> tuple[torch.nn.Module, Callable]:
    torch.manual_seed(0)
    cfg = ACTPolicyConfig(
        obs_dim=windows.obs.shape[1],
        action_dim=windows.actions.shape[2],
        chunk_size=CHUNK,
        **SIZES,
        latent_dim=32,
        cvae=True,
        token_slices=TOKENS,
        action_patch=action_patch,
    )
    policy = ACTPolicy(cfg)
    policy.normalizer.fit(windows.obs, windows.actions[windows.mask])
    opt = torch.optim.AdamW(policy.parameters(), lr=LR, weight_decay=WD)
    policy.train()

    def step(batch: tuple[torch.Tensor, ...]) -> float:
        obs, actions, mask = batch
        loss = policy.loss({"obs": obs, "actions": actions, "mask": mask})
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), CLIP)
        opt.step()
        return loss.item()

    return policy, step


def _dims(split: dict, obs_dim: int) -> dict[str, int]:
    return {k: len(range(obs_dim)[slice(lo, hi)]) for k, (lo, hi) in split.items()}


def _lerobot_config(api, obs_dim: int, action_dim: int, split: dict):
    """LeRobot's ACT of chunkrl's size; `split`: its input features' `[lo, hi)` in chunkrl's
    observation (observation.state, observation.environment_state)."""
    feat, dims = api.PolicyFeature, _dims(split, obs_dim)
    kinds = {"observation.state": api.FeatureType.STATE}
    return api.ACTConfig(
        input_features={
            k: feat(type=kinds.get(k, api.FeatureType.ENV), shape=(n,)) for k, n in dims.items()
        },
        output_features={"action": feat(type=api.FeatureType.ACTION, shape=(action_dim,))},
        # ACT's default mapping leaves ENV features raw; chunkrl z-scores all 51 dims
        normalization_mapping={
            k: api.NormalizationMode.MEAN_STD for k in ("STATE", "ENV", "ACTION")
        },
        device="cpu",
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        dim_model=SIZES["d_model"],
        n_heads=SIZES["heads"],
        n_encoder_layers=SIZES["enc_layers"],
        n_vae_encoder_layers=SIZES["enc_layers"],  # chunkrl's CVAE encoder has enc_layers
        n_decoder_layers=SIZES["dec_layers"],
        dim_feedforward=SIZES["ff_dim"],
        latent_dim=32,
        use_vae=True,
        dropout=0.1,
        kl_weight=10.0,
        optimizer_lr=LR,
        optimizer_weight_decay=WD,
        push_to_hub=False,
    )


def _lerobot_stats(ref: ACTPolicy, split: dict) -> dict[str, dict[str, torch.Tensor]]:
    """The same mean/std as chunkrl's fitted normaliser (constant dims get std 1)."""
    n = ref.normalizer
    stats = {
        k: {"mean": n.obs_mean[lo:hi], "std": n.obs_std[lo:hi]} for k, (lo, hi) in split.items()
    }
    return stats | {"action": {"mean": n.act_mean, "std": n.act_std}}


def make_lerobot(
    api,
    windows,
    ref: ACTPolicy,
    split: dict = TIMING_SPLIT,
    lr_at: Callable | None = None,
    seed: int = 0,
) -> tuple[torch.nn.Module, Callable, tuple]:
    """LeRobot's ACT (weights from `seed`), its update step (`lr_at(step)`: a learning-rate
    schedule) and its pre- and postprocessor."""
    torch.manual_seed(seed)
    cfg = _lerobot_config(api, windows.obs.shape[1], windows.actions.shape[2], split)
    policy = api.ACTPolicy(cfg)
    processors = api.make_processors(cfg, dataset_stats=_lerobot_stats(ref, split))
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=LR, weight_decay=WD)
    params = [p for p in policy.parameters() if p.requires_grad]
    policy.train()
    updates = 0

    def step(batch: dict[str, torch.Tensor]) -> float:
        nonlocal updates
        if lr_at is not None:
            for g in opt.param_groups:
                g["lr"] = lr_at(updates)
        loss, _ = policy.forward(processors[0](batch))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, CLIP)
        opt.step()
        opt.zero_grad()
        updates += 1
        return loss.item()

    return policy, step, processors


def lerobot_obs(obs: torch.Tensor, split: dict = TIMING_SPLIT) -> dict[str, torch.Tensor]:
    return {k: obs[:, lo:hi] for k, (lo, hi) in split.items()}


def to_lerobot_batch(batch: tuple[torch.Tensor, ...]) -> dict[str, torch.Tensor]:
    obs, actions, mask = batch
    return lerobot_obs(obs) | {"action": actions, "action_is_pad": ~mask}


# --- timing -----------------------------------------------------------------------------------
def time_updates(step: Callable, batches: list, warmup: int) -> dict:
    for b in batches[:warmup]:
        step(b)
    timed, marks = batches[warmup:], [time.perf_counter()]
    for b in timed:
        loss = step(b)
        marks.append(time.perf_counter())
    wall = marks[-1] - marks[0]
    per_update = sorted(b - a for a, b in zip(marks, marks[1:]))
    ups = len(timed) / wall
    return {
        "updates": len(timed),
        "wall_s": wall,
        "updates_per_s": ups,
        "samples_per_s": ups * BATCH,
        "median_update_ms": 1e3 * per_update[len(per_update) // 2],  # robust to load spikes
        "last_loss": loss,
    }


def summarise(runs: list[dict], n_params: int) -> dict:
    sps = [r["samples_per_s"] for r in runs]
    return {
        "params": n_params,
        "runs": runs,
        "samples_per_s_mean": sum(sps) / len(sps),
        "updates_per_s_mean": sum(sps) / len(sps) / BATCH,
        "median_update_ms_mean": sum(r["median_update_ms"] for r in runs) / len(runs),
    }


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="runs/demos/aloha_transfer_cube_50.h5")
    ap.add_argument("--out", default="benchmarks/results/lerobot_act_compare.json")
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--updates", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    return ap.parse_args()


def main() -> None:
    args = parse_args()
    api, stubbed = import_lerobot()
    torch.set_num_threads(args.threads)
    episodes, _ = read_episodes(args.dataset)
    windows = make_chunk_windows(episodes, CHUNK)
    gen = torch.Generator().manual_seed(0)
    batches = [windows.sample(BATCH, gen) for _ in range(args.warmup + args.updates)]
    le_batches = [to_lerobot_batch(b) for b in batches]
    results: dict[str, list[dict]] = {"chunkrl": [], "chunkrl_patch1": [], "lerobot": []}
    for r in range(args.rounds):  # A B C A B C: fresh models each round, same batches
        ours, ours_step = make_chunkrl(windows, PRESET.action_patch)
        results["chunkrl"].append(time_updates(ours_step, batches, args.warmup))
        plain, plain_step = make_chunkrl(windows, 1)
        results["chunkrl_patch1"].append(time_updates(plain_step, batches, args.warmup))
        theirs, theirs_step, _ = make_lerobot(api, windows, ours)
        results["lerobot"].append(time_updates(theirs_step, le_batches, args.warmup))
        print(
            f"round {r}: "
            + ", ".join(f"{k} {v[-1]['samples_per_s']:.0f}" for k, v in results.items())
        )
    n_params = (_n_params(ours), _n_params(theirs), _n_params(plain))
    out = report(args, results, n_params, stubbed, len(windows))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps({k: out[k] for k in ("ratio", "ratio_per_round")}), "->", args.out)


def report(args, results: dict, n_params: tuple, stubbed: list, n_windows: int) -> dict:
    ours_s = summarise(results["chunkrl"], n_params[0])
    theirs_s = summarise(results["lerobot"], n_params[1])
    plain_s = summarise(results["chunkrl_patch1"], n_params[2])
    per_round = [
        a["samples_per_s"] / b["samples_per_s"]
        for a, b in zip(results["chunkrl"], results["lerobot"])
    ]
    return {
        "date": date.today().isoformat(),
        "machine": platform.node(),
        "torch": torch.__version__,
        "lerobot_version": LEROBOT_VERSION,  # "lerobot" holds its measurements
        "stubbed_imports": stubbed,
        "config": {
            **SIZES,
            "latent_dim": 32,
            "cvae_enc_layers": SIZES["enc_layers"],
            "dropout": 0.1,
            "kl_weight": 10.0,
            "chunk_size": CHUNK,
            "chunkrl_tokens": TOKENS,
            "chunkrl_action_patch": PRESET.action_patch,
            "batch_size": BATCH,
            "lr": LR,
            "weight_decay": WD,
            "grad_clip": CLIP,
            "threads": args.threads,
            "warmup_updates": args.warmup,
            "timed_updates": args.updates,
            "dataset": args.dataset,
            "windows": n_windows,
        },
        "chunkrl": ours_s,
        "chunkrl_patch1": plain_s,  # ACT as published: one action per token
        "lerobot": theirs_s,
        "ratio": ours_s["samples_per_s_mean"] / theirs_s["samples_per_s_mean"],
        "ratio_per_round": per_round,
        # the same from each side's median update time: less sensitive to other jobs' spikes
        "ratio_from_median_update": theirs_s["median_update_ms_mean"]
        / ours_s["median_update_ms_mean"],
        "ratio_patch1_from_median_update": theirs_s["median_update_ms_mean"]
        / plain_s["median_update_ms_mean"],
    }


if __name__ == "__main__":
    main()
