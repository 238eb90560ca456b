"""Importing LeRobot 0.4.4 beside chunkrl without the heavy packages it never calls here.

LeRobot pins torch<2.11, so `make` installs it with `--no-deps` into a folder of its own
(.venv/lerobot) and the ACT comparison into runs/lerobot_pkg. Its modules import packages at
module level (torchvision, av, accelerate, ...) that its state-only dataset loader and a
state-only ACT never call; `StubFinder` answers those imports with inert modules, so neither
the tests nor the benchmark need them installed.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import sys
import types
from collections.abc import Iterable


class _StubMeta(type):
    def __getattr__(cls, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return _StubMeta(name, (_Stub,), {})

    def __or__(cls, other):  # `av.VideoFrame | None` in annotations evaluated at import
        return cls

    __ror__ = __or__


class _Stub(metaclass=_StubMeta):
    """Any attribute, call or subclass of a stubbed module: inert."""

    def __init__(self, *args, **kwargs):
        pass

    def __call__(self, *args, **kwargs):
        return _Stub()

    def __getattr__(self, name):
        if name.startswith("__"):  # as the module and class stubs: no protocol faked
            raise AttributeError(name)
        return _Stub()


class StubModule(types.ModuleType):
    # older than any release: a library that probes the version (pyarrow probes pandas)
    # takes the package as absent
    __version__ = "0.0.0"

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return _StubMeta(name, (_Stub,), {})


class StubFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """A `sys.meta_path` finder that makes every module under `roots` a `StubModule`."""

    def __init__(self, roots: Iterable[str]):
        self.roots = set(roots)

    def find_spec(self, fullname, path, target=None):
        if fullname.split(".")[0] in self.roots:
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True)
        return None

    def create_module(self, spec):
        return StubModule(spec.name)

    def exec_module(self, module):
        module.__path__ = []


def missing_stub_finder(names: Iterable[str]) -> StubFinder:
    """A finder for those of `names` that are not installed (real packages stay real)."""
    return StubFinder(n for n in names if importlib.util.find_spec(n) is None)


def drop_stub_modules() -> None:
    """Forget the stub modules imported so far, so they cannot stand in for real ones later."""
    for name in [n for n, m in sys.modules.items() if isinstance(m, StubModule)]:
        del sys.modules[name]
