"""The run lifecycle every trainer shares (BC and PPO), written once.

    run = RunLifecycle(cfg, total, desc="ppo")   # cfg has a `run: RunConfig` group
    run.start()                                  # run folder, config.json, seeding
    state = run.resume(modules, optimizers, generators)   # None for a fresh run
    run.open_logs(step)                          # TensorBoard + progress bar
    ... run.log(scalars, step); run.check_finite(losses, "iteration 3")
    ... if run.checkpoint_due(i): run.save(...); if run.halted(i): return run.halt(i)
    report = run.finish(policy, extra, results, title, meta, curve, step)

Checkpoints are one safetensors training state (modules, optimisers, generators, the global
RNGs, counters, each stateful part's JSON) plus a loadable policy file, both written atomically. A non-finite
loss stops the run before anything is written for that step, so the last checkpoint on disk is
the last good one. `halt_at` (tests) stops after a checkpoint, as if the process were killed.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch

from chunkrl.algos.run_dir import path_fields, start_run
from chunkrl.algos.tensorboard_log import TensorBoardLog
from chunkrl.algos.timing import PhaseClock
from chunkrl.algos.training_state import latest_state, load_training_state, save_training_state
from chunkrl.core import (
    ConfigError,
    NonFiniteError,
    TrainingError,
    WriteBehind,
    atomic_write_json,
    rng_state,
    seed_everything,
    set_rng_state,
)
from chunkrl.core.io import reading
from chunkrl.core.progress import ProgressBar
from chunkrl.eval import write_report
from chunkrl.eval.report import plot_learning_curve, plot_loss_curve
from chunkrl.policies import save_policy

log = logging.getLogger(__name__)


def finite_parameters(module: torch.nn.Module) -> bool:
    """No NaN/inf in any parameter (an update with a finite loss can still diverge them)."""
    return all(bool(torch.isfinite(p).all()) for p in module.parameters())


def input_digests(cfg, inputs: tuple = (), unread: tuple = ()) -> dict[str, str]:
    """SHA-256 of each file a run reads (its config's paths but the run folder and the fields
    named in `unread`, and `inputs`; a folder: its files but hidden ones, such as .git/ and
    .cache/): a resume checks that they still hold what the run started from."""
    named = {
        k: v for k, v in path_fields(cfg).items() if not k.startswith("run.") and k not in unread
    }
    known = {p.resolve() for p in named.values()}  # a file named twice is hashed once
    named.update(
        {f"input {Path(p).resolve()}": Path(p) for p in inputs if Path(p).resolve() not in known}
    )
    return {k: _file_digest(p) for k, p in sorted(named.items()) if p.exists()}


def _file_digest(path: Path) -> str:
    files = [path]
    if path.is_dir():
        files = sorted(
            f
            for f in path.rglob("*")
            if f.is_file() and not any(p.startswith(".") for p in f.relative_to(path).parts)
        )
    h = hashlib.sha256()
    for f in files:
        h.update(str(f.relative_to(path) if path.is_dir() else "").encode())
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def resumed_curve(meta: dict) -> dict:
    """The learning curve a resumed run goes on with (KeyError where it is none)."""
    curve = meta["curve"]
    if not isinstance(curve, dict) or not {"train", "eval"} <= curve.keys():
        raise KeyError("curve")
    return curve


def finite_output(forward, *args) -> bool:
    """`forward(*args)` (a loss or a policy mean on a batch) has no NaN/inf: weights can be
    finite and still overflow. No gradients, and every global RNG it draws from is put back,
    so a run's bits are those of a run without the check."""
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        return bool(torch.isfinite(forward(*args)).all())


class RunLifecycle:
    def __init__(self, cfg, total: int, desc: str, unit: str = "step", halt_at: int | None = None):
        self.cfg, self.rc = cfg, cfg.run
        self.dir: Path = cfg.run.run_dir
        self.total, self.desc, self.unit, self.halt_at = total, desc, unit, halt_at
        self.tb = None
        self.bar = None
        self.lock = None
        """The run folder's lock (run_dir.py `_lock`), held from `start` to `close`."""
        self.writer = WriteBehind()
        """Checkpoints go to disk in the background: the trainer goes on while they are
        fsynced; `close` (every way a run ends) waits for them."""
        self.clock = PhaseClock()
        """Where the wall-clock goes (`with run.clock.phase("update"): ...`); the split is
        logged with every `log_time` and written to timing.json at the end."""

    @property
    def state_path(self) -> Path:
        return self.dir / "checkpoints" / "last_state.safetensors"

    def start(self, inputs: tuple = (), reads: tuple = (), unread: tuple = ()) -> None:
        """Create (or check, on resume) the run folder and seed every generator. `inputs`:
        files beyond its config's paths that --run.overwrite keeps; `reads`: those of them the
        run reads (a resume checks their contents); `unread`: config path fields it does not
        read in this configuration (not checked)."""
        self.lock = start_run(self.cfg, inputs)
        try:
            self.input_digests = input_digests(self.cfg, reads, unread)
        except BaseException:
            self.close()
            raise
        self.unread = unread  # a run started by older code may have hashed them: not compared
        torch.set_num_threads(1)  # policy calls beside the env workers; updates: `updating`
        seed_everything(self.rc.seed)

    def resume(self, modules: dict, optimizers: dict, generators: dict) -> tuple[dict, dict] | None:
        """Restore the parts in place from the last checkpoint; (meta, extra tensors)."""
        if not self.rc.resume:
            return None
        meta, extra = load_training_state(latest_state(self.dir), modules, optimizers, generators)
        with self.reading_state():
            set_rng_state(meta["global_rng"])  # torch, numpy and Python's global generators
        before = meta.get("input_digests") or {}  # older states: none recorded
        changed = sorted(
            k for k in before if k not in self.unread and before[k] != self.input_digests.get(k)
        )
        if changed:
            raise ConfigError(
                f"--run.resume: {', '.join(changed)} changed since {self.dir} started "
                "(its contents differ); resume with the same files, or --run.overwrite"
            )
        with self.reading_state():
            self.clock.restore(meta.get("clock") or {})  # older states: from the resume on
        threads, now = meta.get("threads"), self.update_threads()
        if threads is not None and threads != now:
            log.warning(
                "%s ran its updates on %s threads and resumes on %d: sums may add up in another "
                "order, so the rest of the run can differ from an uninterrupted one in the last "
                "bits (--run.num-threads %s repeats them)",
                self.dir,
                threads,
                now,
                threads,
            )
        log.info("resumed %s from %s", self.dir, self.state_path)
        return meta, extra

    def update_threads(self) -> int:
        return self.rc.num_threads or usable_cores()

    def reading_state(self) -> contextlib.AbstractContextManager:
        """Reading a resumed state's metadata (a context): a field that is missing or of the
        wrong kind is one line naming the file."""
        return reading(f"training state {self.state_path}", "start over with --run.overwrite")

    def open_logs(self, step: int) -> None:
        # a resumed run drops what was logged after its checkpoint at `step`: the scalars of
        # that step itself were logged before the checkpoint and are not logged again
        self.tb = TensorBoardLog(self.dir / "tb", purge_step=step + 1 if step else None)
        self.bar = ProgressBar(
            total=self.total,
            initial=step,
            desc=self.desc,
            unit=self.unit,
            disable=not self.rc.progress,
            log_tenths=True,
        )

    def log(self, scalars: dict[str, float], step: int) -> None:
        for name, value in scalars.items():
            self.tb.add_scalar(name, value, step)
        self.tb.flush()

    @contextmanager
    def updating(self) -> Iterator[None]:
        """The "update" phase, on `run.num_threads` torch threads (0: every usable core); one
        thread again afterwards. For the MLP at minibatches up to 128 the thread count gives the
        same bits (tested; the mt10-500k preset reproduces exactly); larger batches, and the ACT
        transformer at any batch, split their reductions over threads and differ in the last
        bits (a different run of the same seed; `num_threads=1` reproduces one-thread runs)."""
        threads = self.update_threads()
        with self.clock.phase("update"):
            torch.set_num_threads(threads)
            try:
                yield
            finally:
                torch.set_num_threads(1)

    def log_time(self, step: int) -> None:
        self.log(self.clock.scalars(), step)

    def check_finite(self, losses: dict[str, float], where: str, weights=None) -> None:
        """Stop the run on a NaN/inf loss, or in the parameters of the `weights` module (`where`:
        e.g. "iteration 3"); the last checkpoint stays the last good one."""
        bad = [name for name, v in losses.items() if not math.isfinite(v)]
        if weights is not None and not finite_parameters(weights):
            bad.append("weights")
        if bad:
            self.stop_non_finite(", ".join(bad), where)

    @contextmanager
    def stops_on_non_finite(self, where: str) -> Iterator[None]:
        """A `NonFiniteError` inside (a policy's non-finite output) stops the run the same way."""
        try:
            yield
        except NonFiniteError as e:
            self.stop_non_finite(str(e), where)

    def stop_non_finite(self, what: str, where: str) -> None:
        self.writer.flush()  # a checkpoint handed to the writer is one on disk
        kept = self.state_path if self.state_path.exists() else "none yet"
        self.close()
        raise TrainingError(
            f"non-finite {what} at {where} of {self.dir}; stopped "
            f"(last good checkpoint: {kept}) — check the data and the learning rates"
        )

    def checkpoint_due(self, i: int) -> bool:
        return i % self.rc.checkpoint_every == 0

    def save(self, modules, optimizers, generators, meta, extra, policy, policy_extra) -> None:
        with self.clock.phase("checkpoint"):
            self._save(modules, optimizers, generators, meta, extra, policy, policy_extra)

    def _save(self, modules, optimizers, generators, meta, extra, policy, policy_extra) -> None:
        step = meta.get("step", meta.get("iteration"))  # BC updates, PPO iterations
        if not all(finite_parameters(m) for m in modules.values()):
            self.stop_non_finite("weights", f"checkpoint {step}")  # never written
        meta = {
            **meta,
            "global_rng": rng_state(),
            "input_digests": self.input_digests,
            "threads": self.update_threads(),
            "clock": self.clock.split(),
        }
        w = self.writer
        last = self.dir / "checkpoints" / "last.safetensors"
        save_policy(policy, last, extra=policy_extra, writer=w)
        if self.rc.keep_checkpoints and step is not None:
            name = f"policy_{int(step):07d}.safetensors"
            save_policy(policy, self.dir / "checkpoints" / name, extra=policy_extra, writer=w)
        # the state last (the writer keeps the order): a kill before it leaves the previous
        # state, whose resumption writes these policy files again, bit for bit
        save_training_state(self.state_path, modules, optimizers, generators, meta, extra, w)

    def halted(self, i: int) -> bool:
        return self.halt_at is not None and i >= self.halt_at

    def halt(self, i: int) -> dict:
        self.close()
        return {"halted_at": i, "run_dir": str(self.dir)}

    def finish(
        self, policy, policy_extra, results, title, meta: dict, curve: dict, step: int
    ) -> dict:
        """Final policy, evaluation report, learning-curve data and plot."""
        self.bar.close()
        final = self.dir / "policy.safetensors"
        save_policy(policy, final, extra=policy_extra)
        report = None
        if results:
            report = write_report(
                results, self.dir / "eval", {"title": title, "checkpoint": str(final), **meta}
            )
            self.tb.add_scalar("eval/success", report["summary"]["mean"]["success"], step)
        atomic_write_json(self.dir / "learning_curve.json", curve)
        plot_learning_curve(curve, self.dir / "learning_curve.png", title)
        plot_loss_curve(curve.get("loss", []), self.dir / "loss_curve.png", title)  # BC
        split = self.clock.split()
        atomic_write_json(self.dir / "timing.json", split)
        self.log_time(step)
        log.info("wall-clock: %s", PhaseClock.describe(split))
        self.close()
        return {"policy": str(final), "run_dir": str(self.dir), "report": report, "timing": split}

    def close(self) -> None:
        try:
            if self.bar is not None:
                self.bar.close()
            if self.tb is not None:
                self.tb.close()
            self.writer.flush()  # the checkpoints handed over are on disk before it returns
        finally:  # a write that failed still frees the folder
            if self.lock is not None:
                self.lock.close()
                self.lock = None


def usable_cores() -> int:
    """The cores this process may run on (a cpuset, a pinned worker), not the machine's;
    the machine's where the OS cannot say (macOS has no affinity call)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1
