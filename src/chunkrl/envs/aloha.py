"""ALOHA bimanual tasks (gym-aloha's MuJoCo scenes) as fast, seeded, state-observation envs.

gym-aloha's own env renders three 480x640 cameras every step (~6 steps/s here), reads the
object pose from a module-level `BOX_POSE` that every env in a process shares, and stops
Insertion at 300 steps although its scripted demos insert at steps ~355-380. This module
drives the same scenes' physics directly instead: no rendering in the control loop (only
`render()`, for videos), the object pose of an episode drawn from its seed and kept on the
env, and 400-step episodes at 50 Hz.

One observation layout serves both tasks, so one policy runs on either (zero-shot and
retention evaluations need that): 14 joint positions (grippers normalised to 0 closed ..
1 open, as gym-aloha), 14 joint velocities, three 7-d object slots (cube, peg, socket:
position + quaternion; an absent object is zero) and a 2-d task one-hot.

Reward is gym-aloha's staged reward with stage 4 only for a *strict* success (below);
`info["stage"]` is gym-aloha's own 0-4 stage. Gym-aloha pays 4 on Insertion for any
peg-pin contact, grasped or not (RL learns to knock the peg in), and on Transfer Cube while
the right gripper still holds the cube. Strict success (`info["success"]`, which ends the
episode): Insertion: the peg touches the pin while the right fingers touch the peg, the left
fingers touch the socket and neither object touches the table. Transfer Cube: the left
fingers hold the cube off the table and the right fingers no longer touch it (the handover
is complete). gym-aloha's success is `episode max stage == 4`.
The suite family "aloha" (`aloha/transfer_cube`, `aloha/insertion`) registers at the end.
"""

from __future__ import annotations

import logging
from typing import Any

import gymnasium as gym
import numpy as np

from chunkrl.core.errors import EnvError
from chunkrl.core.seeding import episode_seed
from chunkrl.envs.registry import Suite, offscreen_gl_defaults, register_suite, unknown_env

log = logging.getLogger(__name__)

TASKS = ("transfer_cube", "insertion")
MAX_EPISODE_STEPS = 400
DT = 0.02  # 50 Hz control
JOINT_DIM = 14
OBS_SLICES = {
    "qpos": (0, 14),
    "qvel": (14, 28),
    "cube": (28, 35),
    "peg": (35, 42),
    "socket": (42, 49),
    "task": (49, 51),
}
OBS_DIM = 51
# ACT's tokens: the joint positions, and the scene (object slots + task one-hot), as LeRobot's
# observation.state / observation.environment_state. Joint velocities stay out (ACT reads
# positions only): noisy exploration actions make them jump, and a policy that reads them
# fails under noise it would otherwise absorb (BENCHMARKS.md).
OBS_GROUPS = {"joints": (0, 14), "scene": (28, 51)}
# which slots a task's free joints (qpos[16:]) fill, in order
TASK_OBJECTS = {"transfer_cube": ("cube",), "insertion": ("peg", "socket")}

START_ARM_POSE = np.array([0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239] * 2, dtype=np.float64)
# finger joint position (m) <-> the normalised gripper command/observation
GRIPPER_CLOSE, GRIPPER_OPEN = 0.01844, 0.05800
GRIPPER_VEL_SCALE = GRIPPER_OPEN - GRIPPER_CLOSE

_LEFT_FINGER = "vx300s_left/10_left_gripper_finger"
_RIGHT_FINGER = "vx300s_right/10_right_gripper_finger"
_SOCKET = ("socket-1", "socket-2", "socket-3", "socket-4")


def normalize_gripper(x):
    return (x - GRIPPER_CLOSE) / (GRIPPER_OPEN - GRIPPER_CLOSE)


def unnormalize_gripper(x):
    return x * (GRIPPER_OPEN - GRIPPER_CLOSE) + GRIPPER_CLOSE


def sample_object_pose(task: str, seed: int) -> np.ndarray:
    """gym-aloha's own draws (`utils.sample_box_pose` / `sample_insertion_pose`) for `seed`:
    cube `(7,)` or peg + socket `(14,)`, positions uniform on its table ranges, upright."""
    rng = np.random.RandomState(seed)
    quat = [1.0, 0.0, 0.0, 0.0]
    if task == "transfer_cube":
        return np.concatenate([rng.uniform([0.0, 0.4, 0.05], [0.2, 0.6, 0.05]), quat])
    peg = rng.uniform([0.1, 0.4, 0.05], [0.2, 0.6, 0.05])
    socket = rng.uniform([-0.2, 0.4, 0.05], [-0.1, 0.6, 0.05])
    return np.concatenate([peg, quat, socket, quat])


class AlohaSim:
    """One ALOHA scene's physics: reset to a pose, step 50 Hz controls, read contacts.

    `end_effector=True` loads the mocap scene the scripted experts plan in, with the weld
    torque scale set so the mocap bodies drag the arms as under MuJoCo 2.3 (under 3.x the
    welds are weak and the scripts fail: 2/10 and 0/10 measured, 20/20 with the fix;
    `weld_fix=False` loads the scene as shipped).
    """

    def __init__(self, task: str, end_effector: bool = False, weld_fix: bool = True):
        offscreen_gl_defaults()  # before dm_control loads: it picks its GL backend on import
        from dm_control import mujoco
        from dm_control.rl.control import PhysicsError
        from gym_aloha.constants import ASSETS_DIR

        self._physics_error = PhysicsError

        if task not in TASKS:
            raise EnvError(f"unknown ALOHA task {task!r}; valid: {', '.join(TASKS)}")
        self.task = task
        self.end_effector = end_effector
        scene = f"bimanual_viperx_{'end_effector_' if end_effector else ''}{task}.xml"
        self.physics = mujoco.Physics.from_xml_path(str(ASSETS_DIR / scene))
        if end_effector and weld_fix:
            self.physics.model.eq_data[:, 10] = 10.0  # weld torque scale (MuJoCo 3.x fix)
        self.n_sub_steps = int(round(DT / self.physics.model.opt.timestep))
        m = self.physics.model
        self._geom_names = [m.id2name(i, "geom") for i in range(m.ngeom)]
        self._visuals_fast = False

    def reset(self, object_pose: np.ndarray) -> None:
        p = self.physics
        with p.reset_context():
            p.data.qpos[:16] = START_ARM_POSE
            if self.end_effector:
                p.data.mocap_pos[0] = [-0.31718881, 0.5, 0.29525084]
                p.data.mocap_pos[1] = [0.31718881, 0.49999888, 0.29525084]
                p.data.mocap_quat[:] = [1.0, 0.0, 0.0, 0.0]
                p.data.ctrl[:] = [GRIPPER_CLOSE, -GRIPPER_CLOSE] * 2
            else:
                p.data.ctrl[:] = START_ARM_POSE
            p.data.qpos[16:] = object_pose

    def step_joints(self, action: np.ndarray) -> bool:
        """14-d joint-position action (grippers normalised) -> one 50 Hz step; False when the
        integrator diverged (dm_control's PhysicsError: the state is invalid until a reset)."""
        lg, rg = unnormalize_gripper(action[6]), unnormalize_gripper(action[13])
        ctrl = np.concatenate([action[:6], [lg, -lg], action[7:13], [rg, -rg]])
        self.physics.set_control(ctrl)
        try:
            self.physics.step(self.n_sub_steps)
        except self._physics_error:
            return False
        return True

    def step_mocap(self, left: np.ndarray, right: np.ndarray) -> None:
        """Per arm `[xyz, quat, gripper]` (8-d) for the mocap scene -> one 50 Hz step."""
        p = self.physics
        p.data.mocap_pos[0], p.data.mocap_quat[0] = left[:3], left[3:7]
        p.data.mocap_pos[1], p.data.mocap_quat[1] = right[:3], right[3:7]
        lg, rg = unnormalize_gripper(left[7]), unnormalize_gripper(right[7])
        p.data.ctrl[:] = [lg, -lg, rg, -rg]
        p.step(self.n_sub_steps)

    def joints(self) -> tuple[np.ndarray, np.ndarray]:
        """(14 joint positions, 14 velocities) with the grippers normalised, as gym-aloha."""
        q, v = self.physics.data.qpos, self.physics.data.qvel
        qpos = np.concatenate(
            [q[:6], [normalize_gripper(q[6])], q[8:14], [normalize_gripper(q[14])]]
        )
        qvel = np.concatenate(
            [v[:6], [v[6] / GRIPPER_VEL_SCALE], v[8:14], [v[14] / GRIPPER_VEL_SCALE]]
        )
        return qpos, qvel

    def object_state(self) -> np.ndarray:
        return self.physics.data.qpos[16:].copy()

    def contacts(self) -> set[tuple[str, str]]:
        d = self.physics.data
        n = d.ncon
        names = self._geom_names
        return {(names[a], names[b]) for a, b in zip(d.contact.geom1[:n], d.contact.geom2[:n])}

    def render(self, width: int, height: int, camera: str) -> np.ndarray:
        if not self._visuals_fast:  # shadows and multisampling off: 45 -> 7 ms a frame
            m = self.physics.model
            m.vis.quality.shadowsize = 0
            m.vis.quality.offsamples = 0
            m.light_castshadow[:] = 0
            self._visuals_fast = True
        return self.physics.render(height=height, width=width, camera_id=camera)


def stage_and_strict(task: str, pairs: set[tuple[str, str]]) -> tuple[int, bool]:
    """gym-aloha's reward stage (0-4) from the contact pairs, and the strict success."""
    if task == "transfer_cube":
        left = ("red_box", _LEFT_FINGER) in pairs
        right = ("red_box", _RIGHT_FINGER) in pairs
        on_table = ("red_box", "table") in pairs
        stage = 0
        if right:
            stage = 2 if not on_table else 1
        if left:
            stage = 4 if not on_table else 3
        return stage, left and not on_table and not right
    right = ("red_peg", _RIGHT_FINGER) in pairs
    left = any((s, _LEFT_FINGER) in pairs for s in _SOCKET)
    peg_table = ("red_peg", "table") in pairs
    socket_table = any((s, "table") in pairs for s in _SOCKET)
    lifted = not peg_table and not socket_table
    peg_socket = any(("red_peg", s) in pairs for s in _SOCKET)
    pin = ("red_peg", "pin") in pairs
    stage = 0
    if left and right:
        stage = 2 if lifted else 1
    if peg_socket and lifted:
        stage = 3
    if pin:
        stage = 4
    return stage, pin and left and right and lifted


class AlohaEnv(gym.Env):
    """One ALOHA task with state observations (module docstring: layout, reward, success).

    Action: 14 absolute joint positions (grippers normalised), clipped to the joint limits.
    `reset(seed=s)` (or `options={"goal_seed": s}`) places the objects as gym-aloha does for
    seed `s`; without either the env draws a seed from its own generator. The pose lives on
    this env, so envs sharing a process never share it. `options={"replay_actions": a}`
    steps `a` before the episode begins (a start from a demo state).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        task: str,
        task_index: int = 0,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        terminate_on_success: bool = True,
        render_mode: str | None = None,
        width: int = 320,
        height: int = 240,
        camera_name: str = "top",
    ):
        self.sim = AlohaSim(task)
        self.task = task
        self.task_index = int(task_index)  # within its suite (one task each); the one-hot is global
        self.max_episode_steps = int(max_episode_steps)
        self.terminate_on_success = terminate_on_success
        self.render_mode = render_mode
        self._render_args = (width, height, camera_name)
        low, high = self._joint_limits()
        self.action_space = gym.spaces.Box(low, high, (JOINT_DIM,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        self._onehot = np.zeros(len(TASKS), np.float32)
        self._onehot[TASKS.index(task)] = 1.0
        self._slots = [OBS_SLICES[s] for s in TASK_OBJECTS[task]]
        self._steps = 0
        self.goal_seed: int | None = None

    def _joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        m = self.sim.physics.model
        arm = [m.jnt_range[j] for j in (*range(6), *range(8, 14))]
        low, high = np.array([r[0] for r in arm]), np.array([r[1] for r in arm])
        # grippers: normalised 0 (closed) .. 1 (open)
        low, high = np.insert(low, [6, 12], 0.0), np.insert(high, [6, 12], 1.0)
        return low.astype(np.float32), high.astype(np.float32)

    def _obs(self) -> np.ndarray:
        qpos, qvel = self.sim.joints()
        obs = np.zeros(OBS_DIM, np.float32)
        obs[:14], obs[14:28] = qpos, qvel
        state = self.sim.object_state()
        for j, (lo, hi) in enumerate(self._slots):
            obs[lo:hi] = state[7 * j : 7 * j + 7]
        obs[49:51] = self._onehot
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        goal_seed = self.goal_seed = episode_seed(seed, options, self.np_random)
        self.sim.reset(sample_object_pose(self.task, goal_seed))
        prefix = options.get("replay_actions")
        prefix = np.zeros((0, JOINT_DIM)) if prefix is None else np.asarray(prefix)
        for a in prefix:
            if not self.sim.step_joints(self._clip(a)):
                raise EnvError(f"replaying the start's actions diverged on seed {goal_seed}")
        self._steps = 0
        info = {"task": self.task, "task_index": self.task_index, "goal_seed": goal_seed}
        info["replayed_steps"] = len(prefix)
        self._last_obs = self._obs()
        return self._last_obs, info

    def _clip(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (JOINT_DIM,):
            raise EnvError(f"ALOHA action must have shape ({JOINT_DIM},), got {a.shape}")
        return np.clip(a, self.action_space.low, self.action_space.high)

    def step(self, action):
        if not self.sim.step_joints(self._clip(action)):
            return self._diverged()
        self._steps += 1
        stage, strict = stage_and_strict(self.task, self.sim.contacts())
        reward = 4.0 if strict else float(min(stage, 3))
        terminated = strict and self.terminate_on_success
        truncated = (not terminated) and self._steps >= self.max_episode_steps
        info = {
            "success": strict,
            "is_success": strict,  # SB3's name (Monitor, EvalCallback)
            "stage": stage,
            "task": self.task,
            "task_index": self.task_index,
        }
        self._last_obs = self._obs()
        return self._last_obs, reward, terminated, truncated, info

    def _diverged(self):
        """A step whose physics diverged (mjWARN_BADQACC: an RL policy's joint targets can
        drive the contacts there): the episode is cut off (truncated, reward 0, the last valid
        observation, `info["physics_error"]`) and the next reset restores a valid state,
        so one bad episode does not end a run."""
        self._steps += 1
        log.warning(
            "aloha/%s seed %s: the physics diverged at step %d; the episode is cut off",
            self.task,
            self.goal_seed,
            self._steps,
        )
        info = {"success": False, "is_success": False, "stage": 0, "task": self.task}
        info["task_index"] = self.task_index
        return self._last_obs, 0.0, False, True, {**info, "physics_error": True}

    def perturb(self, p: float) -> None:
        """Move the first object (the cube; the peg) by `(p, p)` millimetres in x, y
        (envs/wrappers.py `Perturbation`)."""
        self.sim.physics.data.qpos[16:18] += p / 1000.0

    def render(self):
        return self.sim.render(*self._render_args)

    def close(self):
        pass


def _aloha_names() -> list[str]:
    return [f"aloha/{t}" for t in TASKS]


def _make(suite: Suite, task_index: int | None, **kwargs: Any) -> gym.Env:
    return AlohaEnv(suite.tasks[0], **kwargs)


@register_suite("aloha", make=_make, names=_aloha_names)
def aloha_suite(rest: str) -> Suite:
    """`transfer_cube` or `insertion`: one task each, in the shared 51-d layout."""
    if rest not in TASKS:
        raise unknown_env(f"aloha/{rest}")
    return Suite(
        f"aloha/{rest}",
        (rest,),
        False,
        MAX_EPISODE_STEPS,
        obs_slices=dict(OBS_SLICES),
        obs_groups=dict(OBS_GROUPS),
        reward_stages=4,
        control_fps=50,
    )
