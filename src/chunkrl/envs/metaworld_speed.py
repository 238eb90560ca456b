"""MetaWorld 3.1.1's step and reset, faster and bit for bit the same.

Of a MetaWorld step (0.2-1.3 ms here) MuJoCo's physics is about a fifth; the rest is Python,
and three pieces of it take about half: the contact scan behind `touching_object` (a Python
object per contact, twice), scipy's `Rotation.from_matrix` for the object's quaternion
(argument checks, a Gram matrix, an SVD guard) and the `np.split` / `np.hstack` that lay out
the observation. A reset runs the task's `reset_model` twice, and `mj_resetData` between the
two wipes the first run's physics. `speed_up` computes the three pieces with the same
floating-point operations in the same order and skips the wiped physics, so every
observation, reward and info keeps its bits (tests/test_envs.py compares every MT10 task with
MetaWorld's own code; benchmarks/metaworld_step_speed.py all 50). Only for the MetaWorld
version this was checked against; any other is left as it is.
"""

from __future__ import annotations

import functools
import math
import sys
import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from types import MethodType

import numpy as np

CHECKED_VERSION = "3.1.1"
_shipped_blocks = 0  # `as_shipped` blocks open: envs built inside one stay as MetaWorld ships


def speed_up(env) -> bool:
    """Put the fast paths on one MetaWorld env (an `ALL_V3_ENVIRONMENTS` instance); False
    where this MetaWorld is not the checked version, or inside `as_shipped` (nothing changed)."""
    if not _checked_version() or _shipped_blocks:
        return False
    _install_rotation()
    env._pad_geoms = (env.data.geom("leftpad_geom").id, env.data.geom("rightpad_geom").id)
    env._first_of_two = False
    for name in FAST_PATHS:
        setattr(env, name, _FastPath(env, name))
    return True


@functools.cache
def _checked_version() -> bool:
    from importlib.metadata import version

    return version("metaworld") == CHECKED_VERSION


class _FastPath:
    """`FAST_PATHS[name]` bound to one env, as a method would be, without the reference cycle
    of a bound method (the env is held weakly: it is freed when its last user drops it) and
    picklable and deep-copyable with the env (rebound to the copy by name)."""

    def __init__(self, env, name: str):
        self._env, self._name = weakref.ref(env), name

    def __call__(self, *args, **kwargs):
        return FAST_PATHS[self._name](self._env(), *args, **kwargs)

    def __reduce__(self):
        return _FastPath, (self._env(), self._name)


def _touching_object(self, object_geom_id: int) -> bool:
    """Both pads touch the object with a positive normal force (MetaWorld's rule; its force
    sums over the same contacts in the same order)."""
    contact = self.data.contact
    g1, g2 = contact.geom1, contact.geom2
    on_object = (g1 == object_geom_id) | (g2 == object_geom_id)
    forces = []
    for pad in self._pad_geoms:
        rows = on_object & ((g1 == pad) | (g2 == pad))
        forces.append(sum(self.data.efc_force[a] for a in contact.efc_address[rows].tolist()))
    return 0 < forces[0] and 0 < forces[1]


def _reset(self, seed=None, options=None):
    """MetaWorld's reset, which runs `reset_model` twice: itself, then gymnasium's MuJoCo reset
    after `mj_resetData`. The reset data wipes the first run's physics (50 steps of moving the
    hand home), so that run skips them; its draws of the task's random vector stay."""
    self._first_of_two = True
    try:
        return type(self).reset(self, seed=seed, options=options)
    finally:
        self._first_of_two = False


def _reset_model(self):
    if not self._first_of_two:
        return type(self).reset_model(self)
    self._first_of_two = False
    self._reset_hand = MethodType(_hand_home_without_physics, self)
    try:
        return type(self).reset_model(self)
    finally:
        del self._reset_hand


def _hand_home_without_physics(self, steps: int = 50) -> None:
    self.init_tcp = self.tcp_center  # as MetaWorld's `_reset_hand` ends (overwritten next run)


def _curr_obs_no_goal(self) -> np.ndarray:
    """MetaWorld's hand position, gripper opening and object poses (18 values), laid out by
    slicing instead of split and hstack."""
    pos_hand = self.get_endeff_pos()
    finger_right, finger_left = self.data.body("rightclaw"), self.data.body("leftclaw")
    gripper_distance_apart = np.linalg.norm(finger_right.xpos - finger_left.xpos)
    gripper_distance_apart = np.clip(gripper_distance_apart / 0.1, 0.0, 1.0)
    obj_pos, obj_quat = self._get_pos_objects(), self._get_quat_objects()
    assert len(obj_pos) % 3 == 0 and len(obj_quat) % 4 == 0
    if len(obj_pos) // 3 != len(obj_quat) // 4:  # MetaWorld's own layout fails: let it say so
        return type(self)._get_curr_obs_combined_no_goal(self)
    out = np.zeros(4 + self._obs_obj_max_len)
    out[:3] = pos_hand
    out[3] = gripper_distance_apart
    for i in range(len(obj_pos) // 3):
        out[4 + 7 * i : 7 + 7 * i] = obj_pos[3 * i : 3 * i + 3]
        out[7 + 7 * i : 11 + 7 * i] = obj_quat[4 * i : 4 * i + 4]
    return out


def quaternion_of_rotation(matrix) -> list[float] | None:
    """scipy's `Rotation.from_matrix(m).as_quat()` (x, y, z, w) for a float64 3x3 rotation
    matrix, with its operations in its order; None where scipy would do more than this (a
    matrix off orthogonal by more than 1e-13, whose Gram matrix scipy may orthogonalise by
    SVD at 1e-12, or not a proper rotation: scipy refuses those)."""
    m = np.asarray(matrix)
    if m.shape != (3, 3) or m.dtype != np.float64:
        return None
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = rows = m.tolist()
    off = (
        a00 * a00 + a01 * a01 + a02 * a02 - 1.0,
        a10 * a10 + a11 * a11 + a12 * a12 - 1.0,
        a20 * a20 + a21 * a21 + a22 * a22 - 1.0,
        a00 * a10 + a01 * a11 + a02 * a12,
        a00 * a20 + a01 * a21 + a02 * a22,
        a10 * a20 + a11 * a21 + a12 * a22,
    )
    det = (
        a00 * (a11 * a22 - a12 * a21)
        - a01 * (a10 * a22 - a12 * a20)
        + a02 * (a10 * a21 - a11 * a20)
    )
    if not (all(abs(x) <= 1e-13 for x in off) and det > 0.5):  # NaN fails both
        return None
    trace = a00 + a11 + a22
    decision = (a00, a11, a22, trace)
    choice = max(range(4), key=decision.__getitem__)  # the first maximum, as np.argmax
    if choice == 3:
        q = [a21 - a12, a02 - a20, a10 - a01, 1 + trace]
    else:
        i, j, k = choice, (choice + 1) % 3, (choice + 2) % 3
        q = [0.0] * 4
        q[i] = 1 - trace + 2 * rows[i][i]
        q[j] = rows[j][i] + rows[i][j]
        q[k] = rows[k][i] + rows[i][k]
        q[3] = rows[k][j] - rows[j][k]
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return [x / norm for x in q]


class _MatrixRotation:
    """What `Rotation.from_matrix(m)` gives where MetaWorld only asks for `as_quat()`; any
    other attribute is scipy's own Rotation of the same matrix."""

    def __init__(self, matrix, quat: list[float]):
        self._matrix, self._quat = matrix, quat

    def as_quat(self, canonical: bool = False, **kwargs):
        if canonical or kwargs:
            return self._scipy().as_quat(canonical=canonical, **kwargs)
        return np.array(self._quat)

    def _scipy(self):
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(self._matrix)

    def __getattr__(self, name):
        return getattr(self._scipy(), name)


class _Rotation:
    """Stands in for scipy's `Rotation` inside MetaWorld's task modules: `from_matrix` takes
    the fast path where `quaternion_of_rotation` can, everything else is scipy's."""

    @staticmethod
    def from_matrix(matrix, **kwargs):
        from scipy.spatial.transform import Rotation

        quat = None if kwargs else quaternion_of_rotation(matrix)
        if quat is None:
            return Rotation.from_matrix(matrix, **kwargs)
        return _MatrixRotation(matrix, quat)

    def __getattr__(self, name):  # pragma: no cover - MetaWorld only calls from_matrix
        from scipy.spatial.transform import Rotation

        return getattr(Rotation, name)


ROTATION = _Rotation()

FAST_PATHS = {
    "touching_object": _touching_object,
    "_get_curr_obs_combined_no_goal": _curr_obs_no_goal,
    "reset": _reset,
    "reset_model": _reset_model,
}
"""The env methods `speed_up` replaces, by name."""


@contextmanager
def as_shipped(env) -> Iterator[None]:
    """MetaWorld's own code inside, for `env`, for every task module's quaternions and for
    any env built inside (it stays as shipped): what the test and the benchmark compare the
    fast paths with."""
    global _shipped_blocks
    from scipy.spatial.transform import Rotation

    saved = {name: env.__dict__.pop(name) for name in FAST_PATHS if name in env.__dict__}
    modules = [
        m
        for n, m in list(sys.modules.items())
        if n.startswith("metaworld.envs.") and getattr(m, "Rotation", None) is ROTATION
    ]
    for module in modules:
        module.Rotation = Rotation
    _shipped_blocks += 1
    try:
        yield
    finally:
        _shipped_blocks -= 1
        env.__dict__.update(saved)
        for module in modules:
            module.Rotation = ROTATION


def _install_rotation() -> None:
    """MetaWorld's task modules name scipy's `Rotation` at import: point them at ours."""
    import metaworld.env_dict  # noqa: F401 - imports every task module
    from scipy.spatial.transform import Rotation

    for name, module in list(sys.modules.items()):
        if name.startswith("metaworld.envs.") and getattr(module, "Rotation", None) is Rotation:
            module.Rotation = ROTATION
