"""Run folders: the settings every run shares, refuse to clobber, resume only with the same
config, save config.json."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass, fields, is_dataclass
from pathlib import Path
from typing import IO, Literal

from chunkrl.algos.training_state import latest_state
from chunkrl.core import ConfigError, atomic_write_json, read_json
from chunkrl.core.io import LOCK, lock_folder
from chunkrl.core.validation import as_paths, check_output_dir, require_at_least


@dataclass
class RunConfig:
    """Where the run lives and how it runs (none of it changes what is learned, except seed)."""

    run_dir: Path = Path("runs/run")
    """Output folder: config.json, checkpoints/, tb/, eval/, policy.safetensors."""
    seed: int = 0
    checkpoint_every: int = 10
    """Iterations (PPO) or updates (BC) between checkpoints."""
    keep_checkpoints: bool = False
    """Also keep the policy of every checkpoint as checkpoints/policy_<step>.safetensors
    (e.g. an early one as BID's weak policy); otherwise only the last is kept."""
    num_workers: int = 2
    """Env workers (rollouts and evaluation): processes, or Ray actors with `backend` ray."""
    backend: Literal["process", "ray"] = "process"
    """Where the env workers run: worker processes on this machine, or Ray actors (this
    machine, or the cluster at `ray_address`; a dead actor is replaced and the run goes on).
    Needs `pip install -e '.[ray]'`."""
    ray_address: str | None = None
    """An existing Ray cluster to run the actors on ("auto", "head:6379", "ray://head:10001");
    None starts Ray on this machine."""
    num_threads: int = 0
    """torch threads for the gradient updates (0: every core — the env workers are idle
    then). The policy calls inside rollouts and evaluations run on one thread, beside the
    workers that use the cores. Several runs sharing a machine: give each 1 (threads of two
    runs on the same cores slow both several times over). Batches above 128 give other bits
    on another thread count: 1 reproduces a number measured on one thread."""
    resume: bool = False
    """Continue from run_dir/checkpoints/last_state.safetensors. BC resumes bit for bit, and
    so does PPO from a checkpoint at a task re-division (`env.reschedule_every`, adaptive task
    sampling only); from one in between, and always under uniform task sampling (the ALOHA
    presets), the episodes running at the checkpoint start again on the same goals."""
    overwrite: bool = False
    """Delete an existing run_dir first."""
    progress: bool = True

    def validate(self) -> None:
        as_paths(self, ("run_dir",))
        require_at_least(self, ("checkpoint_every",), "run")
        require_at_least(self, ("num_threads",), "run", minimum=0)
        require_at_least(self, ("num_workers",), "run", minimum=0)
        if self.backend not in ("process", "ray"):
            raise ConfigError(f"run.backend must be 'process' or 'ray', got {self.backend!r}")
        if self.backend == "ray" and self.num_workers < 1:
            raise ConfigError("run.backend ray needs run.num_workers >= 1 (one Ray actor each)")
        if self.resume and self.overwrite:
            raise ConfigError("run.resume and run.overwrite: pick one (continue, or start again)")
        if not 0 <= self.seed < 2**63:  # what torch, numpy and Python's generators all take
            raise ConfigError(f"run.seed must be in [0, 2**63), got {self.seed}")


# config.json's record of the folder a run started in: its relative paths are relative to it
WORKING_DIR = "working_dir"

# Fields that may differ between a run and its resumption (dotted paths into config.json):
# none of them changes what is learned (run_dir: a run folder may move).
RUNTIME_FIELDS = {
    f"run.{name}"
    for name in (
        "run_dir",
        "resume",
        "overwrite",
        "progress",
        "num_workers",
        "backend",
        "ray_address",
        "num_threads",
        "checkpoint_every",
        "keep_checkpoints",
    )
}


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def path_fields(cfg, prefix: str = "") -> dict[str, Path]:
    """The config's fields that hold paths, by dotted name."""
    out = {}
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        if is_dataclass(value):
            out |= path_fields(value, f"{prefix}{f.name}.")
        elif isinstance(value, Path):
            out[f"{prefix}{f.name}"] = value
    return out


def _same(before, now, is_path: bool, base: Path) -> bool:
    """Equal, or for paths the same file however spelled: relative (`before` to the folder
    the run started in, `base`; `now` to this one) or absolute."""
    if before == now:
        return True
    return is_path and isinstance(before, str) and (base / before).resolve() == Path(now).resolve()


def _is_run_folder(folder: Path) -> bool:
    """Its config.json is one a chunkrl run wrote (other tools write config.json files too)."""
    try:
        saved = json.loads((folder / "config.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(saved, dict) and "run_dir" in (saved.get("run") or {})


def check_deletable(run_dir: Path, config: dict, inputs: tuple = ()) -> None:
    """`--run.overwrite` deletes only a run folder (its config.json is a run's) that holds
    none of the run's inputs (its config's paths and `inputs`) and not the working
    directory."""
    if not _is_run_folder(run_dir):
        raise ConfigError(
            f"run_dir {run_dir} is not a chunkrl run folder (no config.json with a run "
            "section): --run.overwrite deletes only run folders; pick another --run.run-dir"
        )
    root = run_dir.resolve()
    held = [("the working directory", Path.cwd())]
    held += [
        (f"{key} ({value})", Path(value))
        for key, value in _flatten(config).items()
        if key != "run.run_dir" and isinstance(value, str) and value and Path(value).exists()
    ]
    held += [(f"an input ({path})", Path(path)) for path in inputs]
    held += [(f"another run ({folder})", folder) for folder in _nested_runs(run_dir)]
    for what, path in held:
        if path.resolve().is_relative_to(root):
            raise ConfigError(
                f"--run.overwrite would delete {run_dir}, which holds {what}; "
                "pick another --run.run-dir"
            )


def _nested_runs(run_dir: Path) -> list[Path]:
    """Run folders (a run's config.json: a run writes it as it starts) below `run_dir`."""
    found = []
    for folder, subfolders, _ in os.walk(run_dir):  # does not follow symlinks
        here = Path(folder)
        if here != run_dir and _is_run_folder(here):
            found.append(here)
            subfolders.clear()
    return found


def _lock(run_dir: Path) -> IO:
    """The run folder's lock, held until the returned file is closed (the run's end): a second
    run into the folder (a --run.resume or --run.overwrite while it runs) stops before it
    touches anything."""
    return lock_folder(
        run_dir,
        f"another chunkrl run is writing into {run_dir}; wait for it to end, or pick another "
        "--run.run-dir",
    )


def start_run(cfg, inputs: tuple = ()) -> IO:
    """Prepare `cfg.run.run_dir` for a new or resumed run and write `config.json` into it;
    the folder's lock (close it when the run ends)."""
    run_dir: Path = cfg.run.run_dir
    # fields the config class lets a resume change: the final evaluation's, which nothing
    # learned depends on
    may_change = tuple(getattr(cfg, "RESUME_MAY_CHANGE", ()))
    current = json.loads(json.dumps(asdict(cfg), default=str))
    check_output_dir(run_dir, "run_dir")
    if cfg.run.resume:
        if latest_state(run_dir) is None:
            raise ConfigError(
                f"--run.resume: {run_dir}/checkpoints/last_state.safetensors not found"
                + (
                    "; the run stopped before its first checkpoint: rerun with --run.overwrite "
                    "instead of --run.resume"
                    if _is_run_folder(run_dir)
                    else ""
                )
            )
        if not (run_dir / "config.json").exists():
            raise ConfigError(f"--run.resume: {run_dir}/config.json not found")
        saved = read_json(run_dir / "config.json")
        if not isinstance(saved, dict):
            raise ConfigError(f"--run.resume: {run_dir}/config.json is not a JSON object")
        now, before = _flatten(current), _flatten(saved)
        paths, base = path_fields(cfg), Path(saved.get(WORKING_DIR, Path.cwd()))
        changed = sorted(
            k
            for k in now
            if k not in RUNTIME_FIELDS | set(may_change)
            and not _same(before.get(k), now[k], k in paths, base)
        )
        if changed:
            raise ConfigError(
                f"--run.resume with a config that differs from {run_dir}/config.json in: "
                f"{', '.join(changed)} (a resume may change the run.* runtime settings"
                + "".join(f", {k}" for k in may_change)
                + ")"
            )
        lock = _lock(run_dir)
        for folder in (run_dir, run_dir / "checkpoints"):  # writes a kill cut short
            for tmp in folder.glob(".*.tmp"):
                shutil.rmtree(tmp) if tmp.is_dir() else tmp.unlink()
    elif run_dir.exists() and any(p.name != LOCK for p in run_dir.iterdir()):
        if not cfg.run.overwrite:
            if not _is_run_folder(run_dir):
                raise ConfigError(
                    f"run_dir {run_dir} exists and is not a chunkrl run folder; pick another "
                    "--run.run-dir"
                )
            if latest_state(run_dir) is None:
                raise ConfigError(
                    f"run_dir {run_dir} exists, without a checkpoint to resume from; pass "
                    "--run.overwrite to start it again (or pick another --run.run-dir)"
                )
            raise ConfigError(
                f"run_dir {run_dir} exists; pass --run.resume to continue or --run.overwrite"
            )
        check_deletable(run_dir, current, inputs)
        lock = _lock(run_dir)
        # all but the lock this run now holds, config.json last: a killed overwrite leaves
        # a folder that is still a run's, which the next --run.overwrite takes
        for old in sorted(run_dir.iterdir(), key=lambda p: p.name == "config.json"):
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old)
            elif old.name != LOCK:
                old.unlink()
    else:
        lock = _lock(run_dir)
    try:
        atomic_write_json(run_dir / "config.json", {**current, WORKING_DIR: str(Path.cwd())})
    except BaseException:
        lock.close()
        raise
    return lock
