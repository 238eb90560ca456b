"""Run folders: refuse to clobber, resume only with the same config, save config.json."""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict
from pathlib import Path

from chunkrl.algos.training_state import latest_state
from chunkrl.core import ConfigError, atomic_write_json, read_json

# Fields that may differ between a run and its resumption.
RUNTIME_FIELDS = {"resume", "overwrite", "halt_at", "progress", "num_workers", "num_threads"}


def start_run(cfg) -> None:
    """Prepare `cfg.run_dir` for a new or resumed run and write `config.json` into it."""
    run_dir: Path = cfg.run_dir
    current = json.loads(json.dumps(asdict(cfg), default=str))
    if cfg.resume:
        if latest_state(run_dir) is None:
            raise ConfigError(f"--resume: {run_dir}/checkpoints/last_state.safetensors not found")
        saved = read_json(run_dir / "config.json") if (run_dir / "config.json").exists() else {}
        changed = sorted(
            k for k in current if k not in RUNTIME_FIELDS and saved.get(k) != current[k]
        )
        if changed:
            raise ConfigError(
                f"--resume with a config that differs from {run_dir}/config.json in: "
                f"{', '.join(changed)}"
            )
    elif run_dir.exists() and any(run_dir.iterdir()):
        if not cfg.overwrite:
            raise ConfigError(f"run_dir {run_dir} exists; pass --resume to continue or --overwrite")
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run_dir / "config.json", current)
