"""Processes that fork workers start no helper threads: `run_jobs` (what `collect` runs on),
the progress bar and the TensorBoard log. A thread passing the GIL beside the main one is one
more way for a process to hang (CPython's drop_gil waits on a condition variable)."""

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from chunkrl.core import WorkerDiedError
from chunkrl.core.jobs import RemoteTraceback, run_jobs


def _square_with_pid(x):
    return x * x, os.getpid()


def test_results_come_back_in_job_order_from_several_workers():
    done = []
    out = run_jobs(_square_with_pid, list(range(7)), 3, on_done=lambda: done.append(1))
    assert [r for r, _ in out] == [x * x for x in range(7)]
    assert len({pid for _, pid in out}) > 1 and os.getpid() not in {pid for _, pid in out}
    assert len(done) == 7
    assert not mp.active_children()  # every worker joined


def test_no_thread_is_started_in_the_parent():
    before = threading.active_count()
    seen = []
    run_jobs(
        _square_with_pid, list(range(4)), 2, on_done=lambda: seen.append(threading.active_count())
    )
    assert set(seen) == {before}


def _fails_on_three(x):
    if x == 3:
        raise ValueError(f"bad job {x}")
    return x


def test_a_job_that_raises_raises_its_exception_here_and_stops_the_workers():
    with pytest.raises(ValueError, match="bad job 3") as info:
        run_jobs(_fails_on_three, list(range(6)), 2)
    assert isinstance(info.value.__cause__, RemoteTraceback)
    assert "_fails_on_three" in str(info.value.__cause__)
    assert not mp.active_children()


def _killed_on_two(x):
    if x == 2:
        os.kill(os.getpid(), signal.SIGKILL)
    return x


def test_a_worker_that_dies_is_one_line_naming_its_signal():
    with pytest.raises(WorkerDiedError, match=r"job worker \(pid \d+\) died \(SIGKILL\)"):
        run_jobs(_killed_on_two, list(range(5)), 2)
    assert not mp.active_children()


def _unpicklable(x):
    return lambda: x


def test_a_result_that_cannot_be_sent_back_says_so():
    with pytest.raises(RuntimeError, match="a job's result could not be sent back"):
        run_jobs(_unpicklable, [1, 2], 2)


class _TwoArgError(Exception):
    def __init__(self, a, b):  # pickles, but cannot be rebuilt from its args
        super().__init__(f"{a}-{b}")


def _raises_two_arg(x):
    raise _TwoArgError(x, 2)


def _exits(x):
    raise SystemExit(0)


def test_what_the_parent_could_not_rebuild_or_reraise_is_a_runtime_error_naming_it():
    with pytest.raises(RuntimeError, match=r"a job's _TwoArgError\('1-2'\) could not be sent"):
        run_jobs(_raises_two_arg, [1], 1)
    with pytest.raises(RuntimeError, match="a job ended its worker: SystemExit"):
        run_jobs(_exits, [1, 2], 2)


def test_no_workers_runs_the_jobs_here():
    done = []
    out = run_jobs(_square_with_pid, [2, 3], 0, on_done=lambda: done.append(1))
    assert out == [(4, os.getpid()), (9, os.getpid())] and len(done) == 2


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")


_PARENT = """
import os, sys, time
from chunkrl.core.jobs import run_jobs

def job(i):
    path = os.path.join(sys.argv[1], f"pid{i}")
    with open(path + ".tmp", "w") as f:
        f.write(str(os.getpid()))
    os.replace(path + ".tmp", path)
    if i == 1:
        time.sleep(60)
    return i

run_jobs(job, [0, 1], 2, on_done=lambda: print("one done", flush=True))
"""


def test_an_idle_worker_stops_when_its_parent_is_killed(tmp_path):
    """Each worker closes the parent's ends of every pipe, its siblings' too: the idle one
    sees EOF at once, not when the last busy sibling exits."""
    parent = subprocess.Popen(
        [sys.executable, "-c", _PARENT, str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    assert parent.stdout.readline().strip() == "one done"
    deadline = time.monotonic() + 10
    while not (tmp_path / "pid1").exists() and time.monotonic() < deadline:
        time.sleep(0.05)  # the busy worker has started its job
    parent.kill()
    parent.wait()
    idle, busy = (int((tmp_path / f"pid{i}").read_text()) for i in (0, 1))
    deadline = time.monotonic() + 10
    while _alive(idle) and time.monotonic() < deadline:
        time.sleep(0.05)
    try:
        assert not _alive(idle) and _alive(busy)
    finally:
        os.kill(busy, signal.SIGKILL)


def test_a_progress_bar_starts_no_thread():
    from chunkrl.core.progress import ProgressBar

    before = threading.active_count()
    with ProgressBar(total=3, disable=False) as bar:
        bar.update()
        assert threading.active_count() == before


def test_the_tensorboard_log_starts_no_thread_and_tensorboard_reads_it(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from chunkrl.algos.tensorboard_log import TensorBoardLog

    before = threading.active_count()
    log = TensorBoardLog(tmp_path / "tb")
    for step in (1, 2, 3):
        log.add_scalar("a/b", step / 2, step)
    assert threading.active_count() == before
    log.close()
    resumed = TensorBoardLog(tmp_path / "tb", purge_step=3)  # a run resumed after step 2
    resumed.add_scalar("a/b", 9.0, 3)
    resumed.close()
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    assert [(e.step, e.value) for e in acc.Scalars("a/b")] == [(1, 0.5), (2, 1.0), (3, 9.0)]


def test_a_fork_waits_for_the_checkpoint_writes_in_flight(tmp_path, monkeypatch):
    from chunkrl.core import io

    real = io.atomic_write_bytes

    def slow_write(path, data):
        time.sleep(0.5)
        real(path, data)

    monkeypatch.setattr(io, "atomic_write_bytes", slow_write)
    writer, path = io.WriteBehind(), tmp_path / "ckpt.bin"
    writer.write(path, b"weights")
    pid = os.fork()
    if pid == 0:  # the child: the write was done before the fork, by the only other thread
        os._exit(0 if path.exists() and threading.active_count() == 1 else 1)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    writer.flush()
