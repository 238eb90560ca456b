"""The Ray backend of ChunkVecEnv: each Ray actor owns one env group and runs whole chunks,
exactly as a worker process does, on this machine or anywhere in a Ray cluster.

Ray is an optional extra (`pip install -e '.[ray]'`); nothing imports it until a vector env
asks for `backend="ray"`. Without an address Ray starts on this machine and the actors
reserve no CPU (they share the cores like the process pool's workers); with one (`"auto"`,
`"ray://head:10001"`, `"head:6379"`) it joins that cluster, where every actor asks for one
CPU so Ray spreads them over the nodes.
"""

from __future__ import annotations

import os
import socket

from chunkrl.core.errors import EnvError, WorkerDiedError


def _ray():
    try:
        import ray
    except ImportError:
        raise EnvError(
            "backend 'ray' needs Ray: pip install -e '.[ray]' (or pip install ray)"
        ) from None
    return ray


READY_TIMEOUT_S = 300.0
"""How long an actor may take to be placed and build its envs before the run gives up."""

REPLY_TIMEOUT_S = 600.0
"""How long a chunk call may run before its actor counts as dead: a hung env, or a node
that stopped answering, is replaced like a killed actor instead of stalling the run."""


def _check_reachable(address: str) -> None:
    """A `host:port` (or `ray://host:port`) address answers a TCP connect within a few
    seconds; Ray itself retries an absent head for over a minute, printing C++ warnings."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if address == "auto" or not host or not port.isdigit():
        return  # "auto" and other forms: Ray's own lookup
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as e:
        raise EnvError(f"ray_address {address!r}: no Ray cluster reachable there ({e})") from None


def ensure_ray(address: str | None) -> None:
    """Connect to (or start) Ray once per process."""
    ray = _ray()
    if ray.is_initialized():
        return
    kwargs = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
    if address:
        _check_reachable(address)
        try:
            ray.init(address=address, **kwargs)
        except (ConnectionError, TimeoutError) as e:
            raise EnvError(
                f"ray_address {address!r}: no Ray cluster reachable there ({e})"
            ) from None
    else:
        # the object store is for chunk replies (kilobytes): keep it small on a laptop
        ray.init(object_store_memory=256 * 2**20, **kwargs)


class _EnvGroupActor:
    """The Ray actor around one `_EnvGroup` (the same code a worker process runs)."""

    def __init__(self, env_fns, gamma: float, autoreset: bool):
        from chunkrl.envs.vector import _EnvGroup

        self.group = _EnvGroup(env_fns, gamma, autoreset)

    def call(self, cmd: str, args: tuple):
        return getattr(self.group, cmd)(*args)

    def pid(self) -> int:
        return os.getpid()


class RayGroups:
    """Env groups on Ray actors; `restart(g)` replaces a dead actor with a fresh one."""

    restartable = True

    def __init__(self, fn_groups, gamma: float, autoreset: bool, address: str | None):
        ensure_ray(address)
        ray = _ray()
        self._cpus = 1 if address else 0
        self._actor_cls = ray.remote(max_restarts=0)(_EnvGroupActor)
        self._fn_groups, self._gamma, self._autoreset = fn_groups, gamma, autoreset
        self._refs: dict[int, object] = {}
        self._actors = [self._spawn(g) for g in range(len(fn_groups))]
        try:
            for g in range(len(fn_groups)):
                self._ready(g)
        except BaseException:  # the caller gets no groups to close: the actors would stay
            self.close()
            raise

    def _spawn(self, g: int):
        actor = self._actor_cls.options(num_cpus=self._cpus)
        return actor.remote(self._fn_groups[g], self._gamma, self._autoreset)

    def _ready(self, g: int) -> None:
        """Wait until actor g has built its envs; a construction error surfaces here, and
        an actor the cluster cannot place ends the run instead of hanging it."""
        ray = _ray()
        ref = self._actors[g].call.remote("spaces", ())
        ready, _ = ray.wait([ref], timeout=READY_TIMEOUT_S)
        if not ready:
            raise EnvError(
                f"Ray actor {g} not ready after {READY_TIMEOUT_S:.0f} s: the cluster has no "
                f"room for it (each actor asks for {self._cpus} CPU); check `ray status`"
            )
        self._refs[g] = ref
        self.result(g)

    def submit(self, g: int, cmd: str, args: tuple) -> None:
        self._refs[g] = self._actors[g].call.remote(cmd, args)

    def result(self, g: int):
        ray = _ray()
        try:
            return ray.get(self._refs.pop(g), timeout=REPLY_TIMEOUT_S)
        except ray.exceptions.GetTimeoutError:
            raise WorkerDiedError(
                f"vector env worker {g} (Ray actor) sent no reply in {REPLY_TIMEOUT_S:.0f} s"
            ) from None
        except ray.exceptions.RayActorError as e:
            lines = [x.strip() for x in str(e).strip().splitlines() if x.strip()]
            if getattr(e, "actor_init_failed", False):  # e.g. chunkrl missing on a node
                raise EnvError(
                    f"vector env worker {g} (Ray actor) could not start: {lines[-1][:300]}"
                ) from None
            raise WorkerDiedError(
                f"vector env worker {g} (Ray actor) died ({lines[0][:200]})"
            ) from None
        except ray.exceptions.RayTaskError as e:
            cause = e.cause if e.cause is not None else e
            raise EnvError(f"vector env worker failed: {type(cause).__name__}: {cause}") from None

    def restart(self, g: int) -> None:
        ray = _ray()
        try:
            ray.kill(self._actors[g], no_restart=True)
        except Exception:  # already gone
            pass
        self._actors[g] = self._spawn(g)
        self._ready(g)

    def pid(self, g: int) -> int:
        return _ray().get(self._actors[g].pid.remote())

    def close(self) -> None:
        ray = _ray()
        for actor in self._actors:
            try:
                ray.kill(actor, no_restart=True)
            except Exception:
                pass
