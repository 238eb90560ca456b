"""Independent jobs in forked worker processes, with no helper threads.

`multiprocessing.Pool` runs three threads in the parent (task, result and worker handlers)
beside whatever threads the caller has, and forks replacement workers from one of them. Here
the parent's own thread sends each job over a pipe and waits on the pipes; a worker that
raises stops the whole map with its exception, one that dies with a one-line error, and a
worker whose parent is gone stops.
"""

from __future__ import annotations

import multiprocessing as mp
import pickle
import signal
import traceback
from collections.abc import Callable, Sequence
from multiprocessing.connection import wait as wait_for_replies
from typing import Any

from chunkrl.core.errors import WorkerDiedError


class RemoteTraceback(Exception):
    """The traceback of a job that raised in a worker (the `__cause__` of what it raised)."""

    def __str__(self) -> str:
        return self.args[0]


def exit_status(proc) -> str:
    """How a worker process ended, in words: 'exit code 1', 'SIGKILL', 'its pipe closed'."""
    proc.join(timeout=1)  # its pipe closes a moment before it can be reaped
    code = proc.exitcode
    if code is None:
        return "its pipe closed"
    if code >= 0:
        return f"exit code {code}"
    try:
        return signal.Signals(-code).name
    except ValueError:
        return f"signal {-code}"


def _job_loop(conn, parent_ends: list, fn: Callable, jobs: Sequence[Any]) -> None:
    """A worker: run each job whose index it is sent until it is sent None (or its parent
    is gone). Ctrl-C is the parent's."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for end in parent_ends:  # the parent's ends of every pipe so far, inherited by fork:
        end.close()  # closed, so that this worker sees EOF when the parent dies
    while True:
        try:
            i = conn.recv()
        except EOFError:
            return
        if i is None:
            return
        conn.send_bytes(_run_one(fn, jobs[i]))


def _run_one(fn: Callable, job: Any) -> bytes:
    """("ok", result) or ("error", (exception, traceback text)), pickled and checked to
    unpickle: what cannot be rebuilt in the parent comes back as a RuntimeError naming it."""
    try:
        reply = ("ok", fn(job))
    except Exception as e:
        reply = ("error", (e, traceback.format_exc()))
    except BaseException as e:  # SystemExit, KeyboardInterrupt: not the parent's to re-raise
        error = RuntimeError(f"a job ended its worker: {type(e).__name__}: {e}")
        reply = ("error", (error, traceback.format_exc()))
    try:
        data = pickle.dumps(reply)
        pickle.loads(data)
        return data
    except Exception as e:
        what = repr(reply[1][0]) if reply[0] == "error" else "result"
        error = RuntimeError(f"a job's {what} could not be sent back: {type(e).__name__}: {e}")
        text = reply[1][1] if reply[0] == "error" else traceback.format_exc()
        return pickle.dumps(("error", (error, text)))


def run_jobs(
    fn: Callable[[Any], Any],
    jobs: Sequence[Any],
    num_workers: int,
    on_done: Callable[[], None] | None = None,
) -> list[Any]:
    """`[fn(job) for job in jobs]`, computed in `num_workers` forked processes (here when
    `num_workers` < 1). Fork hands each worker `fn` and the jobs: only the results need to
    pickle. `on_done` is called after each job."""
    if num_workers < 1:
        return [_here(fn, job, on_done) for job in jobs]
    ctx = mp.get_context("fork")
    todo = list(range(len(jobs)))[::-1]  # popped from the end: first job first
    results: list[Any] = [None] * len(jobs)
    busy: dict[Any, int] = {}  # a worker's pipe -> the index of the job it runs
    procs: list = []
    finished = False
    try:
        for _ in range(min(num_workers, len(jobs))):
            conn, child = ctx.Pipe()
            ends = [c for c, _ in procs] + [conn]
            proc = ctx.Process(target=_job_loop, args=(child, ends, fn, jobs), daemon=True)
            proc.start()
            child.close()
            procs.append((conn, proc))
            _send(conn, todo.pop(), busy, procs)
        while busy:
            for conn in wait_for_replies(list(busy)):
                results[busy.pop(conn)] = _reply(conn, procs)
                if on_done is not None:
                    on_done()
                if todo:
                    _send(conn, todo.pop(), busy, procs)
        finished = True
    finally:
        _stop(procs, graceful=finished)
    return results


def _here(fn: Callable, job: Any, on_done: Callable[[], None] | None) -> Any:
    result = fn(job)
    if on_done is not None:
        on_done()
    return result


def _send(conn, i: int, busy: dict, procs: list) -> None:
    """Job `i` to the worker on `conn`; one that died just after its last reply is one line."""
    try:
        conn.send(i)
    except OSError:  # BrokenPipeError / ConnectionResetError
        raise _died(conn, procs) from None
    busy[conn] = i


def _died(conn, procs: list) -> WorkerDiedError:
    proc = next(p for c, p in procs if c is conn)
    return WorkerDiedError(f"job worker (pid {proc.pid}) died ({exit_status(proc)})")


def _reply(conn, procs: list):
    """A worker's result, or what it raised raised here, or a one-line error if it died."""
    try:
        status, payload = pickle.loads(conn.recv_bytes())
    except (EOFError, OSError):
        raise _died(conn, procs) from None
    if status == "error":
        error, text = payload
        raise error from RemoteTraceback(text)
    return payload


def _stop(procs, graceful: bool) -> None:
    """Workers told to finish (all jobs done) or terminated (a job failed, or Ctrl-C)."""
    for conn, proc in procs:
        if graceful:
            try:
                conn.send(None)
            except OSError:
                pass
        else:
            proc.terminate()
    for conn, proc in procs:
        proc.join(timeout=5)
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=5)
        conn.close()
