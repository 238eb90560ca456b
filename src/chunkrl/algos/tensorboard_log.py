"""TensorBoard scalars, written by the thread that logs them.

torch's `SummaryWriter` hands every event to a writer thread. A trainer logs a few scalars per
iteration, so writing them itself costs nothing, and a process that forks env workers and
passes the GIL is better off with no thread it does not need.
"""

from __future__ import annotations

import itertools
import os
import socket
import time
from pathlib import Path

from tensorboard.compat.proto.event_pb2 import Event, SessionLog
from tensorboard.compat.proto.summary_pb2 import Summary
from tensorboard.summary.writer.record_writer import RecordWriter

_files = itertools.count()


class TensorBoardLog:
    """An event file in `folder` that TensorBoard reads as `SummaryWriter`'s. `purge_step`
    (a resumed run): TensorBoard hides the events an earlier file logged from that step on."""

    def __init__(self, folder: Path, purge_step: int | None = None):
        folder.mkdir(parents=True, exist_ok=True)
        name = f"events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}"
        self.path = folder / f"{name}.{os.getpid()}.{next(_files)}"
        self._records = RecordWriter(open(self.path, "wb"))
        self._write(file_version="brain.Event:2", step=purge_step or 0)
        if purge_step is not None:
            self._write(step=purge_step, session_log=SessionLog(status=SessionLog.START))
        self.flush()

    def add_scalar(self, tag: str, value: float, step: int) -> None:
        value = Summary.Value(tag=tag, simple_value=float(value))
        self._write(step=int(step), summary=Summary(value=[value]))

    def _write(self, **fields) -> None:
        event = Event(wall_time=time.time(), **fields)
        self._records.write(event.SerializeToString())

    def flush(self) -> None:
        self._records.flush()

    def close(self) -> None:
        if not self._records.closed:
            self._records.close()
