"""Independent jobs in forked worker processes, with no helper threads.

`multiprocessing.Pool` runs three threads in the parent (task, result and worker handlers)
beside whatever threads the caller has, and forks replacement workers from one of them. Here
the parent's own thread sends each job over a pipe and waits on the pipes; a worker that
raises stops the whole map with its exception, one that dies with a one-line error.
"""

from __future__ import annotations

import multiprocessing as mp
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


def _job_loop(conn, parent_end, fn: Callable) -> None:
    """A worker: run each job it is sent until it is sent None. Ctrl-C is the parent's."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent_end.close()
    while (job := conn.recv()) is not None:
        try:
            reply = ("ok", fn(job))
        except BaseException as e:
            reply = ("error", (e, traceback.format_exc()))
        try:
            conn.send(reply)
        except Exception as e:  # the result or the exception does not pickle
            what = "result" if reply[0] == "ok" else "exception"
            error = RuntimeError(f"a job's {what} could not be sent back: {type(e).__name__}: {e}")
            conn.send(("error", (error, traceback.format_exc())))


def run_jobs(
    fn: Callable[[Any], Any],
    jobs: Sequence[Any],
    num_workers: int,
    on_done: Callable[[], None] | None = None,
) -> list[Any]:
    """`[fn(job) for job in jobs]`, computed in `num_workers` forked processes (fork: `fn`
    and the jobs need not pickle, only the results). `on_done` is called after each job."""
    ctx = mp.get_context("fork")
    todo = list(enumerate(jobs))[::-1]  # popped from the end: first job first
    results: list[Any] = [None] * len(jobs)
    busy: dict[Any, int] = {}  # a worker's pipe -> the index of the job it runs
    procs = []
    finished = False
    try:
        for _ in range(min(num_workers, len(jobs))):
            conn, child = ctx.Pipe()
            proc = ctx.Process(target=_job_loop, args=(child, conn, fn), daemon=True)
            proc.start()
            child.close()
            procs.append((conn, proc))
            i, job = todo.pop()
            conn.send(job)
            busy[conn] = i
        while busy:
            for conn in wait_for_replies(list(busy)):
                results[busy.pop(conn)] = _reply(conn, procs)
                if on_done is not None:
                    on_done()
                if todo:
                    i, job = todo.pop()
                    conn.send(job)
                    busy[conn] = i
        finished = True
    finally:
        _stop(procs, graceful=finished)
    return results


def _reply(conn, procs):
    """A worker's result, or what it raised raised here, or a one-line error if it died."""
    try:
        status, payload = conn.recv()
    except (EOFError, OSError):
        proc = next(p for c, p in procs if c is conn)
        raise WorkerDiedError(f"job worker (pid {proc.pid}) died ({exit_status(proc)})") from None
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
