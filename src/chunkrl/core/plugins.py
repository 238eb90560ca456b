"""Suites, experts and policy families from outside the package (docs/adding.md): the modules
named in the CHUNKRL_PLUGINS environment variable (comma-separated) and the entry points of
the group `chunkrl.plugins` are imported once, after chunkrl's own suites or families are
registered (`chunkrl.envs` and `chunkrl.policies` call `load_plugins` last). Env workers
inherit what the parent imported (fork) or import it again (spawn: the variable is inherited).

A plugin that fails to import does not stop chunkrl from loading: the failure is logged, and
an unknown env or family error names it (`plugin_hint`)."""

from __future__ import annotations

import importlib
import importlib.metadata
import logging
import os

log = logging.getLogger(__name__)

ENV_VAR = "CHUNKRL_PLUGINS"
ENTRY_POINT_GROUP = "chunkrl.plugins"
_state = {"started": False, "failed": {}}


def load_plugins() -> None:
    """Import every plugin once (a plugin that imports chunkrl again finds it started)."""
    if _state["started"]:
        return
    _state["started"] = True
    names = [n.strip() for n in os.environ.get(ENV_VAR, "").split(",") if n.strip()]
    points = importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)
    targets = [(n, lambda n=n: importlib.import_module(n)) for n in names]
    targets += [(f"{p.name} ({p.value})", p.load) for p in points]
    for name, load in targets:
        try:
            load()
        except Exception as e:  # a broken plugin must not break chunkrl itself
            _state["failed"][name] = f"{type(e).__name__}: {e}"
            log.warning("chunkrl plugin %s failed to import: %s", name, _state["failed"][name])


def plugin_hint() -> str:
    """For an unknown env or family error: how a plugin is loaded, and which failed."""
    failed = "; ".join(f"{n} failed to import ({why})" for n, why in _state["failed"].items())
    return (
        f" (plugins: {failed})" if failed else f" (one from elsewhere: set {ENV_VAR}=your_module)"
    )
