"""Refactor-invariance fixture: a short fixed-seed MT10 `finetune` with goal replay and demo
starts on. `record(run_dir)` runs it and returns what must not change when the code is
reshaped: the losses and buffer scalars per iteration, every goal the envs were reset on (the throughput probe's aside), and
the final weights (a hash and per-tensor sums), with the CPU it was recorded on: float
results are bit-exact only on one CPU kind. `python tests/invariance.py` re-records tests/data/."""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

DATA = Path(__file__).parent / "data"
DEMOS = DATA / "mt10_2.h5"
BC = DATA / "bc_tiny.safetensors"
EXPECTED = DATA / "ppo_invariance.json"
SCALARS = (
    "loss/policy",
    "loss/value",
    "loss/bc",
    "buffer/size",
    "buffer/admitted",
    "goal_replay/replayed",
    "demo_starts/started",
)


def weights_hash(path: Path) -> str:
    """Hash of the tensors' bytes, independent of their names (a rename is no change)."""
    from chunkrl.core.io import load_tensors

    tensors, _ = load_tensors(path)
    digests = sorted(
        hashlib.sha256(t.contiguous().numpy().tobytes()).hexdigest() for t in tensors.values()
    )
    return hashlib.sha256("".join(digests).encode()).hexdigest()


def weights_sums(path: Path) -> dict[str, list[float]]:
    """Per tensor name (size, sum, sum of squares): comparable within a tolerance on a CPU
    whose float kernels round otherwise than the recording one's."""
    from chunkrl.core.io import load_tensors

    tensors, _ = load_tensors(path)
    return {
        name: [t.numel(), t.double().sum().item(), t.double().square().sum().item()]
        for name, t in sorted(tensors.items())
    }


def cpu_kind() -> str:
    """What the float bits depend on: the ISA torch dispatches to and the CPU model."""
    import platform

    import torch

    model = platform.processor()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        names = [line for line in cpuinfo.read_text().splitlines() if line.startswith("model name")]
        model = names[0].split(":", 1)[1].strip() if names else model
    return f"{platform.machine()} {torch.backends.cpu.get_cpu_capability()} {model}"


def tb_scalars(run_dir: Path) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir / "tb"))
    acc.Reload()
    return {t: [[e.step, e.value] for e in acc.Scalars(t)] for t in SCALARS}


def record(run_dir: Path, finetune_kwargs) -> dict:
    """Run the fixture's finetune (built by `finetune_kwargs(init, demos, run_dir)`) with
    every MetaWorld reset recorded."""
    from chunkrl.algos import ppo
    from chunkrl.envs import metaworld

    goals, probing = [], [False]
    original, original_probe = metaworld.MetaWorldEnv.reset, ppo.throughput_probe

    def reset(self, *, seed=None, options=None):
        prefix = (options or {}).get("replay_actions")
        if not probing[0]:  # the throughput probe's resets are no training goals
            goals.append([self.task, seed, 0 if prefix is None else len(prefix)])
        return original(self, seed=seed, options=options)

    def probe(*args, **kwargs):
        probing[0] = True
        try:
            return original_probe(*args, **kwargs)
        finally:
            probing[0] = False

    metaworld.MetaWorldEnv.reset, ppo.throughput_probe = reset, probe
    try:
        out = finetune_kwargs(BC, DEMOS, run_dir)
    finally:
        metaworld.MetaWorldEnv.reset, ppo.throughput_probe = original, original_probe
    return {
        "env_steps": out["env_steps"],
        "scalars": tb_scalars(run_dir),
        "goals": goals,
        "weights": weights_hash(Path(out["policy"])),
        "weights_sums": weights_sums(Path(out["policy"])),
        "cpu": cpu_kind(),
    }


def make_inputs() -> None:
    from chunkrl.algos import BCConfig, RunConfig, train_bc
    from chunkrl.algos.bc import BCEvalConfig, BCOptimConfig, BCPolicyConfig
    from chunkrl.data.collect import CollectConfig, collect_demos

    collect_demos(
        CollectConfig(env="metaworld/mt10", out=DEMOS, episodes_per_task=2, num_workers=0)
    )
    tmp = DATA / "_bc_run"
    train_bc(
        BCConfig(
            dataset=DEMOS,
            run=RunConfig(run_dir=tmp, progress=False, overwrite=True),
            policy=BCPolicyConfig(hidden=(32, 32), obs_features="metaworld_relative"),
            optim=BCOptimConfig(steps=100, batch_size=64),
            eval=BCEvalConfig(episodes=0),
        )
    )
    (tmp / "policy.safetensors").rename(BC)
    import shutil

    shutil.rmtree(tmp)


if __name__ == "__main__":
    import tempfile

    from test_invariance import run_fixture

    if "--inputs" in sys.argv:
        make_inputs()
    with tempfile.TemporaryDirectory() as d:
        EXPECTED.write_text(json.dumps(record(Path(d) / "run", run_fixture), indent=0))
    print("recorded", EXPECTED)
