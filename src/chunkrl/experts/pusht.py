"""A privileged Push-T expert: greedy search over push primitives, replanned after each push.

A primitive is: go around the T (out to a safe circle, along it, in along the chosen edge's
normal) to a start point beside edge `e` at fraction `u` along it, then push for `d` pixels
at `v` pixels a step in the edge's inward normal turned by `delta`. Each decision draws
candidate primitives, simulates every one on a private copy of the physics (gym-pusht's own
scene, restored from the observed state), and scores the block's end pose by centre-of-mass
distance to the goal plus an angle term (the mean keypoint distance is flat for a T flipped
by 180 degrees), plus a small cost per step. The primitive is drawn from a softmax over the
scores at `temperature` (pixels): near-equal pushes on different edges are both taken, so
demos from one start differ — a multimodal dataset. The expert reads the block pose from the
observation and estimates the agent's velocity from its last two positions.
"""

from __future__ import annotations

import numpy as np

from chunkrl.envs.pusht import ARENA, block_pose
from chunkrl.experts.registry import register_expert

GOAL = np.array([256.0, 256.0]), np.pi / 4
COM_LOCAL = np.array([0.0, 45.0])
"""The T's centre of mass in its body frame (bar y 0..30, stem y 30..120)."""
EDGES = np.array(
    [  # (start, end, outward normal) in the body frame, around the T outline
        [(-60, 0), (60, 0), (0, -1)],
        [(60, 0), (60, 30), (1, 0)],
        [(60, 30), (15, 30), (0, 1)],
        [(15, 30), (15, 120), (1, 0)],
        [(15, 120), (-15, 120), (0, 1)],
        [(-15, 120), (-15, 30), (-1, 0)],
        [(-15, 30), (-60, 30), (0, 1)],
        [(-60, 30), (-60, 0), (-1, 0)],
    ],
    np.float64,
)
AGENT_RADIUS, GAP = 15.0, 6.0
SAFE_RADIUS = 77.0 + AGENT_RADIUS + 10.0
"""Beyond this distance from the centre of mass the agent cannot touch the T."""
APPROACH_STEP = 40.0
"""Pixels the target moves per control step on the way to a push."""
ANGLE_WEIGHT = 100.0
"""Pixels of position error one radian of angle error counts as (~1.7 px a degree): high
enough that the expert turns the T early rather than parking it on the goal mis-turned."""
FINE_ERROR = 12.0
"""Below this pose error a primitive is scored by the goal coverage it leaves."""
STEP_COST = 0.05
"""Per control step, as a fraction of the error before the push."""
STALL, STALL_WIDEN = 0.02, 3
"""A decision whose best primitive gains less than 2 % redraws 3x the candidates."""


def rot(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def pose_error(pos: np.ndarray, angle: float) -> float:
    """Centre-of-mass distance to the goal plus `ANGLE_WEIGHT` x the wrapped angle error."""
    com = pos + rot(angle) @ COM_LOCAL
    goal_com = GOAL[0] + rot(GOAL[1]) @ COM_LOCAL
    d_angle = (angle - GOAL[1] + np.pi) % (2 * np.pi) - np.pi
    return float(np.linalg.norm(com - goal_com) + ANGLE_WEIGHT * abs(d_angle))


def _line(a: np.ndarray, b: np.ndarray, step: float) -> list[np.ndarray]:
    n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
    return [a + (b - a) * (k / n) for k in range(1, n + 1)]


def approach_path(agent: np.ndarray, com: np.ndarray, pre: np.ndarray) -> list[np.ndarray]:
    """Targets from the agent to `pre` that keep outside the safe circle until the end:
    out radially, along the circle, then straight to `pre`."""
    out = []
    r_agent = agent - com
    dist = np.linalg.norm(r_agent)
    a0 = np.arctan2(r_agent[1], r_agent[0])
    a1 = np.arctan2(*(pre - com)[::-1])
    start = agent
    if dist < SAFE_RADIUS:
        start = com + SAFE_RADIUS * np.array([np.cos(a0), np.sin(a0)])
        out += _line(agent, start, APPROACH_STEP)
    turn = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
    radius = max(dist, SAFE_RADIUS)
    n_arc = int(np.ceil(abs(turn) * radius / APPROACH_STEP))
    for k in range(1, n_arc + 1):
        a = a0 + turn * k / n_arc
        out.append(com + radius * np.array([np.cos(a), np.sin(a)]))
    out += _line(out[-1] if out else start, pre, APPROACH_STEP)
    return out


def primitive_targets(agent, pos, angle, params) -> np.ndarray:
    """Control targets `(T, 2)` of primitive `params = (edge, u, delta, d, v)`."""
    edge, u, delta, d, v = params
    r = rot(angle)
    a, b, n = EDGES[int(edge)]
    contact = pos + r @ (a + u * (b - a))
    normal = r @ n
    start = contact + normal * (AGENT_RADIUS + GAP)
    pre = start + normal * 25.0
    com = pos + r @ COM_LOCAL
    push_dir = rot(delta) @ -normal
    path = approach_path(agent, com, pre) + _line(pre, start, APPROACH_STEP)
    path += _line(start, start + push_dir * (d + GAP), v)
    return np.clip(np.array(path), 0.0, ARENA)


class PushSimulator:
    """gym-pusht's scene restored to an observed state and stepped without rendering or
    reward (the PD control loop is gym-pusht's own)."""

    def __init__(self):
        from gym_pusht.envs.pusht import PushTEnv as _GymPushT

        self.env = _GymPushT(obs_type="state")

    def run(self, state: np.ndarray, agent_vel: np.ndarray, targets: np.ndarray):
        """Block position and angle after `targets`."""
        env = self.env
        env.reset(options={"reset_to_state": state})
        # gym-pusht sets the position before the angle, and pymunk turns a body about its
        # centre of mass: set the angle first so the origin lands where it was observed
        env.block.angle = state[4]
        env.block.position = tuple(state[2:4])
        env.agent.velocity = tuple(agent_vel)
        kp, kv, dt = env.k_p, env.k_v, env.dt
        agent, space = env.agent, env.space
        for target in targets:
            tx, ty = target
            for _ in range(10):
                (px, py), (vx, vy) = agent.position, agent.velocity
                agent.velocity = (
                    vx + (kp * (tx - px) - kv * vx) * dt,
                    vy + (kp * (ty - py) - kv * vy) * dt,
                )
                space.step(dt)
        return np.array(env.block.position), float(env.block.angle)


class PushTExpert:
    """`act(obs)` -> the next agent target; plans a primitive whenever the last one is done.
    `reset(seed)` restarts the plan and the candidate stream (collect passes the goal seed)."""

    def __init__(self, candidates: int = 160, temperature: float = 2.0):
        self.candidates, self.temperature = candidates, temperature
        self.sim = PushSimulator()
        self.reset()

    def reset(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng([seed, 7])
        self.queue: list[np.ndarray] = []
        self.last_agent: np.ndarray | None = None

    def _draw(self, n: int) -> np.ndarray:
        g = self.rng
        return np.stack(
            [
                g.integers(0, len(EDGES), n),
                g.uniform(0.1, 0.9, n),
                g.uniform(-0.7, 0.7, n),
                np.exp(g.uniform(np.log(2.0), np.log(90.0), n)),
                g.choice([4.0, 8.0, 12.0, 18.0], n),
            ],
            1,
        )

    def _score(self, state, vel, err, params, step_cost: float) -> tuple[float, np.ndarray]:
        agent, pos, angle = state[:2], state[2:4], state[4]
        targets = primitive_targets(agent, pos, angle, params)
        end_pos, end_angle = self.sim.run(state, vel, targets)
        end_err = pose_error(end_pos, end_angle)
        if err < FINE_ERROR:  # the last pixels: aim at the metric itself
            end_err = 100.0 * (1.0 - self.sim.env._get_coverage())
        return end_err + step_cost * err * len(targets) / 10.0, targets

    def plan(self, obs: np.ndarray) -> list[np.ndarray]:
        agent = obs[0:2].astype(np.float64)
        pos, angle = block_pose(obs)
        vel = np.zeros(2) if self.last_agent is None else (agent - self.last_agent) * 10.0
        state = np.array([*agent, *pos, angle])
        err = pose_error(pos, angle)
        best = [self._score(state, vel, err, p, STEP_COST) for p in self._draw(self.candidates)]
        if min(s for s, _ in best) > (1 - STALL) * err:  # stuck: search wider, time is free
            more = self._draw(STALL_WIDEN * self.candidates)
            best = [self._score(state, vel, err, p, 0.0) for p in more]
        scores = np.array([s for s, _ in best])
        # the temperature scales with the error: free choice far away, precision near the goal
        p = np.exp(-(scores - scores.min()) / (self.temperature * max(err, 1.0) / 100.0))
        pick = self.rng.choice(len(best), p=p / p.sum())
        return list(best[pick][1])

    def act(self, obs: np.ndarray) -> np.ndarray:
        if not self.queue:
            self.queue = self.plan(obs)
        self.last_agent = obs[0:2].astype(np.float64)
        return self.queue.pop(0).astype(np.float32)


register_expert("pusht", lambda task, fixes: PushTExpert())
