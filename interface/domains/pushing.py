"""Planar kinematic pushing (stand-in for the paper's Sawyer pushing task).

Paper (appendix, Environments): 4-D state = end-effector xy and puck xy,
normalised to [-1, 1]; puck and effector both reset to the centre of a
rectangle whose 4 corners are the possible puck goals; 8 discrete actions
(unit velocities in the 4 cardinal and 4 diagonal directions); 200 steps.
The paper ran MuJoCo's Sawyer; a planar kinematic pusher keeps the task's structure
(docs/design.md, deviations): no physics engine, no momentum, no friction model.

Our choices (the paper gives none of these numbers):
- The effector is a point; the puck a disc of radius PUCK_RADIUS = 0.1.
- Actions k = 0..7 move the effector EFFECTOR_STEP = 0.05 along angle 2*pi*k/8
  (0 right, 2 up, 4 left, 6 down: the same indexing as the X2T gaze targets).
- Contact: if the moved effector ends inside the puck, the puck is pushed along
  the contact normal (puck centre minus the effector's position before the
  move) just far enough to touch the effector again. Both start at the centre,
  so the first move has no normal: then the motion direction is used (the
  first move pushes the puck ahead of the effector).
- The puck stays on the table (centre within +-(1 - PUCK_RADIUS)); if the table
  edge stops it, the effector is held back at the puck surface.
- Goals: the corners (+-0.6, +-0.4) of a 1.2 x 0.8 rectangle around the centre;
  success when the puck centre is within SUCCESS_RADIUS = 0.1 of the goal.
- Directional interface (4 screen halves): right, up, left, down -> actions 0, 2, 4, 6.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from interface.domains.base import MAX_STEPS, BatchDomain, SingleFromBatch

PUCK_RADIUS = 0.1
EFFECTOR_STEP = 0.05
SUCCESS_RADIUS = 0.1
GOALS = np.array([[0.6, 0.4], [-0.6, 0.4], [-0.6, -0.4], [0.6, -0.4]], dtype=np.float64)
"""(4, 2) puck goals: corners of a rectangle, counter-clockwise from top right."""
_ANG = 2 * np.pi * np.arange(8) / 8
ACTION_VELOCITIES = np.round(np.stack([np.cos(_ANG), np.sin(_ANG)], axis=1), 12)
"""(8, 2) unit velocity of each action (angle 2*pi*k/8, y up)."""
DIRECTION_ACTIONS = np.array([0, 2, 4, 6], dtype=np.int64)
"""Directional interface: looking right/up/left/down -> actions right/up/left/down."""
PUCK_LIMIT = 1.0 - PUCK_RADIUS


def _normalize(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(norm, 1e-12), norm[..., 0]


def push(
    effector: np.ndarray, puck: np.ndarray, velocity: np.ndarray, step: float = EFFECTOR_STEP
) -> tuple[np.ndarray, np.ndarray]:
    """Kinematic push: move effectors (n, 2) by step * velocity (n, 2, unit); returns (effector,
    puck)."""
    e0 = np.asarray(effector, dtype=np.float64)
    p = np.array(puck, dtype=np.float64, copy=True)
    e = np.clip(e0 + step * velocity, -1.0, 1.0)
    q = p - e
    contact = np.linalg.norm(q, axis=1) < PUCK_RADIUS
    if contact.any():
        normal, norm0 = _normalize(p[contact] - e0[contact])
        coincident = norm0 < 1e-9
        normal[coincident] = velocity[contact][coincident]
        qc = q[contact]
        qn = (qc * normal).sum(1)
        # smallest t >= 0 with |q + t n| = R (|q| < R so the root is positive)
        t = -qn + np.sqrt(np.maximum(qn**2 - (qc * qc).sum(1) + PUCK_RADIUS**2, 0.0))
        p[contact] = np.clip(p[contact] + t[:, None] * normal, -PUCK_LIMIT, PUCK_LIMIT)
        # the table edge stopped the puck: hold the effector at the puck surface
        back = e[contact] - p[contact]
        dirn, dist = _normalize(back)
        blocked = dist < PUCK_RADIUS - 1e-9
        if blocked.any():
            d = dirn[blocked]
            d[dist[blocked] < 1e-9] = -velocity[contact][blocked][dist[blocked] < 1e-9]
            ec = e[contact]
            ec[blocked] = p[contact][blocked] + d * PUCK_RADIUS
            e[contact] = ec
    return e, p


def intended_velocity(states: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Scripted pusher: (n, 4) states, (n,) goals -> (n, 2) unit intended effector velocity.

    Get behind the puck (opposite the goal), going around it when the puck is in
    the way, then push along the puck-to-goal line, steering back onto it.
    """
    s = np.asarray(states, dtype=np.float64).reshape(-1, 4)
    e, p = s[:, :2], s[:, 2:]
    u, _ = _normalize(GOALS[np.asarray(goals, dtype=np.int64)] - p)  # push direction
    behind = p - u * (PUCK_RADIUS + 0.02)
    rel = e - p
    rel_dir, dist = _normalize(rel)
    cos_behind = -(rel_dir * u).sum(1)  # 1 when the effector is exactly behind the puck
    # (at the start both sit at the centre: push straight at the goal)
    aligned = ((cos_behind > 0.9) & (dist < PUCK_RADIUS + 0.08)) | (dist < 1e-9)
    # push: along u, correcting the sideways offset from the push line
    lateral = rel - (rel * u).sum(1, keepdims=True) * u
    v_push = u - lateral / PUCK_RADIUS
    # approach: straight to the spot behind the puck, or around the puck when close to it
    to_b = behind - e
    tangent = np.stack([-rel_dir[:, 1], rel_dir[:, 0]], axis=1)
    tangent *= np.sign((tangent * to_b).sum(1, keepdims=True) + 1e-12)
    close = dist < PUCK_RADIUS + 0.08
    v_around = tangent + np.where((dist < PUCK_RADIUS + 0.04)[:, None], rel_dir, 0.0)
    v = np.where(aligned[:, None], v_push, np.where(close[:, None], v_around, to_b))
    return _normalize(v)[0]


class BatchPushing(BatchDomain):
    """n pushing episodes stepped together."""

    name = "pushing"
    state_dim = 4
    n_actions = 8
    n_goals = 4
    max_steps = MAX_STEPS

    def __init__(self, n: int, max_steps: int = MAX_STEPS) -> None:
        super().__init__(n)
        self.max_steps = int(max_steps)
        self.effector = np.zeros((self.n, 2))
        self.puck = np.zeros((self.n, 2))

    def reset(self, rng: np.random.Generator, goals: np.ndarray | None = None) -> np.ndarray:
        self.goals = self._draw_goals(rng, goals)
        self.effector[:] = 0.0
        self.puck[:] = 0.0
        self.steps[:] = 0
        self.done[:] = False
        self.succeeded[:] = False
        return self.states()

    def states(self) -> np.ndarray:
        return np.concatenate([self.effector, self.puck], axis=1).astype(np.float32)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        actions = self._check_actions(actions)
        active = ~self.done
        e, p = push(self.effector[active], self.puck[active], ACTION_VELOCITIES[actions[active]])
        self.effector[active], self.puck[active] = e, p
        self.steps[active] += 1
        reached = np.zeros(self.n, bool)
        reached[active] = np.linalg.norm(p - GOALS[self.goals[active]], axis=1) <= SUCCESS_RADIUS
        self.succeeded |= reached
        self.done |= reached | (self.steps >= self.max_steps)
        return self.states(), reached, self.done.copy()

    def render_state(self, i: int) -> dict[str, Any]:
        return {
            "domain": self.name,
            "table": [-1.0, 1.0],
            "effector": self.effector[i].tolist(),
            "puck": self.puck[i].tolist(),
            "puck_radius": PUCK_RADIUS,
            "goal": GOALS[self.goals[i]].tolist(),
            "goal_index": int(self.goals[i]),
            "goals": GOALS.tolist(),
            "success_radius": SUCCESS_RADIUS,
            "step": int(self.steps[i]),
            "done": bool(self.done[i]),
            "success": bool(self.succeeded[i]),
        }


class Pushing(SingleFromBatch):
    """One pushing episode at a time."""

    batch_cls = BatchPushing
