"""Scripted ALOHA experts, after ACT's recipe (Zhao et al. 2023).

Per episode the expert reads the object poses from the first observation, plans end-effector
waypoints for both arms, runs them in the mocap scene (`AlohaSim(end_effector=True)`, with
the weld fix), and records the joint positions that produced; the joint-space env then
replays that trajectory as its actions. `chunkrl collect` keeps only successful replays.
The waypoints (times in 50 Hz steps, positions in m) are ACT's: Transfer Cube grasps with
the right arm, meets the left arm above the table, closes the left gripper and opens the
right; Insertion grasps the peg (right) and the socket (left) and pushes them together.
"""

from __future__ import annotations

import numpy as np

from chunkrl.core.errors import EnvError
from chunkrl.envs.aloha import MAX_EPISODE_STEPS, OBS_SLICES, TASKS, AlohaSim, normalize_gripper
from chunkrl.experts.registry import register_expert

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
INIT_LEFT = np.array([-0.31718881, 0.5, 0.29525084])
INIT_RIGHT = np.array([0.31718881, 0.49999888, 0.29525084])


def axis_quat(axis, degrees: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) rotating by `degrees` about `axis`."""
    half = np.deg2rad(degrees) / 2
    return np.concatenate([[np.cos(half)], np.asarray(axis, float) * np.sin(half)])


def waypoints(task: str, objects: np.ndarray) -> tuple[list, list]:
    """Left and right `(t, xyz, quat, gripper)` lists; `objects` is qpos[16:] at t = 0
    (cube, or peg then socket; 7 each). Gripper 0 = closed, 1 = open."""
    if task == "transfer_cube":
        box = objects[:3]
        pick = axis_quat([0, 1, 0], -60)
        meet_q = axis_quat([1, 0, 0], 90)
        meet = np.array([0.0, 0.5, 0.25])
        left = [
            (0, INIT_LEFT, IDENTITY, 0),
            (100, meet + [-0.1, 0, -0.02], meet_q, 1),  # approach the meeting point
            (260, meet + [0.02, 0, -0.02], meet_q, 1),  # reach the cube
            (310, meet + [0.02, 0, -0.02], meet_q, 0),  # close
            (360, meet + [-0.1, 0, -0.02], meet_q, 0),  # pull away
            (400, meet + [-0.1, 0, -0.02], meet_q, 0),
        ]
        right = [
            (0, INIT_RIGHT, IDENTITY, 0),
            (90, box + [0, 0, 0.08], pick, 1),  # above the cube
            (130, box + [0, 0, -0.015], pick, 1),  # down
            (170, box + [0, 0, -0.015], pick, 0),  # close
            (200, meet + [0.05, 0, 0], pick, 0),  # towards the meeting point
            (220, meet, pick, 0),
            (310, meet, pick, 1),  # open: hand over
            (360, meet + [0.1, 0, 0], pick, 1),  # move away
            (400, meet + [0.1, 0, 0], pick, 1),
        ]
        return left, right
    peg, socket = objects[:3], objects[7:10]
    pick_r, pick_l = axis_quat([0, 1, 0], -60), axis_quat([0, 1, 0], 60)
    meet = np.array([0.0, 0.5, 0.15])
    lift_right = 0.00715
    left = [
        (0, INIT_LEFT, IDENTITY, 0),
        (120, socket + [0, 0, 0.08], pick_l, 1),
        (170, socket + [0, 0, -0.03], pick_l, 1),
        (220, socket + [0, 0, -0.03], pick_l, 0),
        (285, meet + [-0.1, 0, 0], pick_l, 0),
        (340, meet + [-0.05, 0, 0], pick_l, 0),  # insert
        (400, meet + [-0.05, 0, 0], pick_l, 0),
    ]
    right = [
        (0, INIT_RIGHT, IDENTITY, 0),
        (120, peg + [0, 0, 0.08], pick_r, 1),
        (170, peg + [0, 0, -0.03], pick_r, 1),
        (220, peg + [0, 0, -0.03], pick_r, 0),
        (285, meet + [0.1, 0, lift_right], pick_r, 0),
        (340, meet + [0.05, 0, lift_right], pick_r, 0),
        (400, meet + [0.05, 0, lift_right], pick_r, 0),
    ]
    return left, right


def interpolate(points: list, t: int) -> np.ndarray:
    """The 8-d mocap command `[xyz, quat, gripper]` at step `t`, linear between waypoints."""
    for (t0, x0, q0, g0), (t1, x1, q1, g1) in zip(points[:-1], points[1:]):
        if t0 <= t < t1:
            f = (t - t0) / (t1 - t0)
            return np.concatenate([x0 + (x1 - x0) * f, q0 + (q1 - q0) * f, [g0 + (g1 - g0) * f]])
    _, x, q, g = points[-1]
    return np.concatenate([x, q, [g]])


def plan_joint_trajectory(
    task: str, objects: np.ndarray, steps: int = MAX_EPISODE_STEPS, weld_fix: bool = True
) -> np.ndarray:
    """Run the waypoint script in the mocap scene; return the `(steps, 14)` joint-position
    actions (grippers: the commanded opening, normalised) that replay it in joint space."""
    sim = AlohaSim(task, end_effector=True, weld_fix=weld_fix)
    sim.reset(objects)
    left, right = waypoints(task, objects)
    actions = np.zeros((steps, 14))
    for t in range(steps):
        qpos, _ = sim.joints()
        ctrl = sim.physics.data.ctrl
        qpos[6], qpos[13] = normalize_gripper(ctrl[0]), normalize_gripper(ctrl[2])
        actions[t] = qpos
        sim.step_mocap(interpolate(left, t), interpolate(right, t))
    return actions.astype(np.float32)


class AlohaExpert:
    """`act(obs)` replays the trajectory planned from the episode's first observation;
    `reset()` starts a new episode (the collector calls it before each one)."""

    def __init__(self, task: str, weld_fix: bool = True):
        if task not in TASKS:
            raise EnvError(f"no ALOHA expert for task {task!r}; valid: {', '.join(TASKS)}")
        self.task = task
        self.weld_fix = weld_fix
        self.plan: np.ndarray | None = None
        self.t = 0

    def reset(self, seed: int | None = None) -> None:
        """A new episode (the plan is made from its first observation; `seed` unused)."""
        self.plan, self.t = None, 0

    def objects(self, obs: np.ndarray) -> np.ndarray:
        slots = ("cube",) if self.task == "transfer_cube" else ("peg", "socket")
        return np.concatenate([obs[slice(*OBS_SLICES[s])] for s in slots]).astype(np.float64)

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self.plan is None:
            self.plan = plan_joint_trajectory(self.task, self.objects(obs), weld_fix=self.weld_fix)
        action = self.plan[min(self.t, len(self.plan) - 1)]
        self.t += 1
        return action


# `fixes`: the weld fix (`--no-expert-fixes` plans in the mocap scene as shipped)
register_expert("aloha", lambda task, fixes: AlohaExpert(task, weld_fix=fixes))
