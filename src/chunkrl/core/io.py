"""Atomic writes: a crash mid-write must never leave a truncated checkpoint or result file.
Tensors go to safetensors files with JSON metadata inside them; never pickle."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import glob
import json
import logging
import math
import os
import shutil
import tempfile
import threading
import weakref
import zlib
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from chunkrl.core.errors import CheckpointError, ConfigError

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

# mkstemp makes 0600 files; written files get the mode open() would give them. os.umask can
# only read the mask by setting it, which could race other threads: Linux shows it in
# /proc; elsewhere the mask at import stands
_UMASK = os.umask(0)
os.umask(_UMASK)


def _umask() -> int:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return _UMASK


def temp_beside(path: str | os.PathLike, folder: bool = False) -> Path:
    """A new, empty file (or `folder`) of its own beside `path`, `.<name>.<pid>.<random>.tmp`
    with the mode open() or mkdir would give, for a writer that renames it over `path` when
    done: two writers of one path never share a temp file, and what a killed writer left is
    recognised by its pid (`remove_stale_temps`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix, where = f".{path.name}.{os.getpid()}.", path.parent
    if folder:
        tmp = tempfile.mkdtemp(dir=where, prefix=prefix, suffix=".tmp")
        os.chmod(tmp, 0o777 & ~_umask())
        return Path(tmp)
    fd, tmp = tempfile.mkstemp(dir=where, prefix=prefix, suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
    except OSError:  # a filesystem without modes: whatever it gives
        pass
    os.close(fd)
    return Path(tmp)


def remove_stale_temps(path: str | os.PathLike) -> None:
    """What writers of `path` that were killed left beside it (`temp_beside`'s names, their
    process gone): removed, except that a folder holding the `dataset` a replace had moved
    aside goes back to `path` when nothing took its place."""
    path = Path(path)
    for tmp in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        pid = tmp.name[len(path.name) + 2 :].partition(".")[0]
        if not pid.isdigit() or _alive(int(pid)):
            continue
        if (tmp / "dataset").is_dir() and not path.exists():
            os.replace(tmp / "dataset", path)
            log.warning("%s: put back the dataset an interrupted replace had moved aside", path)
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


LOCK = ".lock"


def lock_folder(folder: Path, busy: str) -> IO:
    """An exclusive lock on `folder` (its `.lock` file), held until the returned file is
    closed; forked workers share it, so it holds until the last of them is gone. `busy`: the
    one-line error when another process holds it."""
    folder.mkdir(parents=True, exist_ok=True)
    f = open(folder / LOCK, "a")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise ConfigError(busy) from None
    except OSError as e:
        if e.errno not in _NO_LOCKS:
            f.close()
            raise
        log.warning("%s: this filesystem takes no locks (%s); going on unlocked", folder, e)
    return f


# what flock raises on a filesystem without locks (Lustre without -o flock, some FUSE mounts)
_NO_LOCKS = {errno.ENOSYS, errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP}


def fsync_tree(path: str | os.PathLike) -> None:
    """Flush a written file, or every file and folder under a written folder, to disk (before
    the rename that publishes it, so a crash cannot leave a renamed but empty dataset)."""
    path = Path(path)
    for p in [path, *path.rglob("*")] if path.is_dir() else [path]:
        _fsync(p)


def fsync_parent(path: str | os.PathLike) -> None:
    """After the rename that published `path`: the folder entry on disk too (else a power cut
    can bring back the old file, or none)."""
    _fsync(Path(path).parent)


def _fsync(p: Path) -> None:
    fd = os.open(p, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as e:  # some filesystems cannot fsync a folder: its files still are
        if not p.is_dir() or e.errno not in (errno.EINVAL, errno.EBADF, *_NO_LOCKS):
            raise
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` via a temp file in the same folder and `os.replace`."""
    path = Path(path)
    if not path.parent.is_dir():  # a new folder (a run's checkpoints/): its entry on disk too
        path.parent.mkdir(parents=True, exist_ok=True)
        fsync_parent(path.parent)
    # `temp_beside`'s names: a killed writer's temp is known by its pid (remove_stale_temps)
    prefix = f".{path.name}.{os.getpid()}."
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=prefix, suffix=".tmp")
    try:
        try:
            os.fchmod(fd, 0o666 & ~_umask())
        except OSError:  # a filesystem without modes: whatever it gives
            pass
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_parent(path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: str | os.PathLike, obj: Any, writer: WriteBehind | None = None) -> None:
    """An undefined float (nan: a mean over no successful episode) is written as null, since
    NaN is not JSON and other tools (jq, JavaScript) reject it. ±inf stays as Python writes it:
    only a config's "no limit" (an unclipped gradient) holds one, and resuming compares it."""
    text = json.dumps(_nan_to_null(obj), indent=2, sort_keys=True)
    _write(path, (text + "\n").encode(), writer)


def _nan_to_null(obj: Any) -> Any:
    if isinstance(obj, float):
        return None if math.isnan(obj) else obj
    if isinstance(obj, dict):
        return {k: _nan_to_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_nan_to_null(v) for v in obj]
    return obj


def _write(path: str | os.PathLike, data: bytes, writer: WriteBehind | None) -> None:
    """`atomic_write_bytes` now, or by `writer` in the background."""
    if writer is None:
        atomic_write_bytes(path, data)
    else:
        writer.write(path, data)


class WriteBehind:
    """Atomic writes (`atomic_write_bytes`) done in order by a background thread, so that a
    trainer does not wait for the disk (fsync) at every checkpoint. `write` returns once the
    bytes are handed over: the caller serialises first, so later changes to its tensors do
    not reach the file. `flush` waits until everything handed over is on disk. The thread
    lives while writes are pending and is not a daemon: a process that ends, even by an
    exception, first finishes them. An error in the thread comes back from the next `write`
    or `flush` (the writes after it are dropped)."""

    def __init__(self) -> None:
        self._pending: deque[tuple[str | os.PathLike, bytes]] = deque()
        self._done = threading.Condition()
        self._running = False
        self._error: BaseException | None = None
        self._failed: str | os.PathLike = ""
        _writers.add(self)

    def write(self, path: str | os.PathLike, data: bytes) -> None:
        self._raise()
        with self._done:
            self._pending.append((path, data))
            if not self._running:
                self._running = True
                threading.Thread(target=self._drain, name="write-behind").start()

    def flush(self) -> None:
        """Block until every write handed over so far is on disk (or failed: raised here)."""
        self.wait_idle()
        self._raise()

    def wait_idle(self) -> None:
        """Block until no write is pending (errors stay for the next `write` or `flush`)."""
        with self._done:
            self._done.wait_for(lambda: not self._running)

    def _drain(self) -> None:
        while True:
            with self._done:
                if not self._pending:
                    self._running = False
                    self._done.notify_all()
                    return
                path, data = self._pending.popleft()
            try:
                if self._error is None:
                    atomic_write_bytes(path, data)
            except BaseException as e:
                self._error, self._failed = e, path

    def _raise(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise CheckpointError(f"writing {self._failed} failed: {error}") from error


_writers: weakref.WeakSet[WriteBehind] = weakref.WeakSet()


def _finish_writes_before_fork() -> None:
    """A fork (env or collect workers) waits for the pending writes: the process it copies
    then has no writer thread beside the forking one (and the child no half-held lock)."""
    for writer in list(_writers):
        writer.wait_idle()


os.register_at_fork(before=_finish_writes_before_fork)


@contextlib.contextmanager
def reading(what: str, then: str = "") -> Iterator[None]:
    """Reading the fields of a parsed file (`what` names it): one that is missing or of the
    wrong kind (a damaged or hand-edited file) is one line naming the file, and `then`."""
    try:
        yield
    except (KeyError, TypeError, AttributeError, ValueError, IndexError) as e:
        raise CheckpointError(
            f"{what} is incomplete or corrupt ({e!r}){'; ' + then if then else ''}"
        ) from None


def read_json(path: str | os.PathLike) -> Any:
    """A JSON file's contents; a missing, unreadable or garbled file is one line naming it."""
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path} is missing or not valid JSON ({e})") from None


def save_tensors(
    path: str | os.PathLike,
    tensors: dict[str, torch.Tensor],
    meta: dict[str, Any],
    writer: WriteBehind | None = None,
) -> None:
    """Atomically write tensors plus JSON metadata as one safetensors file (by `writer` in
    the background when given: the tensors are serialised before this returns)."""
    # imported here so that importing chunkrl.core (env workers do) does not load torch
    from safetensors.torch import save as st_save

    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    header = {"chunkrl": json.dumps(meta), CRC_KEY: str(tensor_crc32(tensors))}
    _write(path, st_save(tensors, metadata=header), writer)


CRC_KEY = "chunkrl_crc32"
"""The file's own checksum of its tensors (safetensors has none): a flipped byte in the data
is an error on loading, not a silently different policy. Files without one load unchecked."""


def tensor_crc32(tensors: dict[str, torch.Tensor]) -> int:
    """CRC-32 over the names and raw bytes of `tensors`, in name order."""
    import torch

    crc = 0
    for name in sorted(tensors):
        flat = tensors[name].detach().contiguous().cpu().reshape(-1)
        crc = zlib.crc32(name.encode(), crc)
        crc = zlib.crc32(flat.view(torch.uint8).numpy() if flat.numel() else b"", crc)
    return crc


def load_tensors(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The tensors and the JSON metadata of a file written by `save_tensors`."""
    return _read_tensor_file(Path(path), tensors=True)


def read_tensor_meta(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON metadata of a `save_tensors` file, without reading its tensors."""
    return _read_tensor_file(Path(path), tensors=False)[1]


def _read_tensor_file(path: Path, tensors: bool) -> tuple[dict[str, torch.Tensor], dict]:
    from safetensors.torch import load as st_load

    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if path.is_dir():
        hint = path / "policy.safetensors"
        raise CheckpointError(
            f"checkpoint {path} is a folder"
            + (f"; did you mean {hint}?" if hint.exists() else "; give a .safetensors file")
        )
    try:
        # one read of one open file: safetensors' own `safe_open` reads the header and the
        # tensors through two opens of the path, so a run replacing the file in between (its
        # next checkpoint) gave one file's offsets and checksum with the other's data
        with open(path, "rb") as f:
            data = f.read() if tensors else _header_bytes(f)
        header = _safetensors_metadata(data)
        meta = json.loads(header.get("chunkrl", "null"))
        out = st_load(data) if tensors else {}
    except Exception as e:  # truncated or garbled files fail in several ways
        raise CheckpointError(
            f"checkpoint {path} is corrupt or not a safetensors file ({e})"
        ) from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"checkpoint {path} has no chunkrl metadata")
    if tensors and CRC_KEY in header and header[CRC_KEY] != str(tensor_crc32(out)):
        raise CheckpointError(
            f"checkpoint {path} is corrupt: its tensors do not match their checksum"
        )
    return out, meta


# safetensors' layout: an 8-byte little-endian header length, then the JSON header
_MAX_HEADER = 100_000_000


def _header_bytes(f) -> bytes:
    """The length prefix and JSON header of an open safetensors file (no tensor data)."""
    prefix = f.read(8)
    n = int.from_bytes(prefix, "little") if len(prefix) == 8 else 0
    return prefix + f.read(min(n, _MAX_HEADER))


def _safetensors_metadata(data: bytes) -> dict[str, str]:
    """The `__metadata__` of a safetensors file's bytes (or of its `_header_bytes`)."""
    if len(data) < 8:
        raise ValueError(f"{len(data)} bytes, shorter than the header's length")
    n = int.from_bytes(data[:8], "little")
    if not 0 < n <= min(_MAX_HEADER, len(data) - 8):
        raise ValueError(f"header length {n} does not fit the file's {len(data)} bytes")
    header = json.loads(data[8 : 8 + n])
    if not isinstance(header, dict):
        raise ValueError("the header is not a JSON object")
    return header.get("__metadata__") or {}


def require_finite(tensors: dict[str, torch.Tensor], path: str | os.PathLike) -> None:
    """Refuse a file whose floating tensors hold NaN or inf (a run that diverged before it
    was saved), naming the first such tensor."""
    for name, t in tensors.items():
        if t.is_floating_point() and not bool(t.isfinite().all()):
            raise CheckpointError(f"checkpoint {path} has non-finite values in {name}")
