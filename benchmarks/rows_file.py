"""The JSON rows files of benchmarks/results/: one writer for every benchmark script."""

from __future__ import annotations

import fcntl
import json
from pathlib import Path


def upsert_row(path: Path, row: dict, key: tuple[str, ...] = (), nest: str | None = None) -> None:
    """Add `row` to the JSON rows file `path`, replacing a stored row whose `key` fields equal
    its own (no `key`: append). A file lock lets runs side by side share the file. `nest`: the
    rows sit under that key of a JSON object (`{"runs": [...]}`), else the file is a list."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        data = json.loads(path.read_text()) if path.exists() else ({nest: []} if nest else [])
        rows = data[nest] if nest else data
        rows = [r for r in rows if not key or any(r.get(k) != row[k] for k in key)] + [row]
        if nest:
            data[nest] = rows
        else:
            data = rows
        path.write_text(json.dumps(data, indent=1, default=str) + "\n")
