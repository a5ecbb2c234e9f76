"""Four-rooms point-mass navigation (the paper's user-study task, after GCSL).

Geometry (docs/design.md, "Domains"): arena [-0.6, 0.6]^2; walls on x = 0 and y = 0, each made
of three segments covering [-0.6, -0.4], [-0.2, 0.2] and [0.4, 0.6], thickened
into capsules of radius 0.03. That leaves four doors, 0.2 wide between segment
ends (0.14 of free space once the capsule caps are counted), centred at
(0, +-0.3) and (+-0.3, 0). The agent is a point; state = its 2-D position.

Dynamics: each action moves the point `step_length` along a unit direction
(NAV_ACTIONS: 0 right, 1 up, 2 left, 3 down; 8 directions are allowed with
`n_directions=8`). The move is split into sub-steps no longer than half a wall
radius, so the point can never tunnel through a wall. After each sub-step a
point that ended inside a capsule is pushed back to the capsule surface along
the surface normal, i.e. the blocked (normal) component of the motion is
projected out and the tangential component is kept: the agent slides along
walls instead of stopping. The arena border is handled the same way (clipping
removes the outward component only).

Choices the paper does not make (picked, as docs/design.md records, so that the
simulated directional interface, sigma = 1, lag 0.75, 10 calibration samples
per direction, lands near the paper's 79.9 % success and 98 mean steps; Table II):
- STEP_LENGTH = 0.06 and SUCCESS_RADIUS = 0.1: the cell of a sweep (step 0.025..0.06 x
  radius 0.05..0.1, 500 episodes x 10 seeds each, results/directional/nav_tuning.json)
  closest to the paper in units of its std over seeds (5.8 points, 8 steps): 81.2 %
  and 97.6 steps. With seeds 0-2 (results/directional/nav_directional.json): 82.5 %, 95 steps.
- Goals are the four outer room corners inset by GOAL_INSET = 0.1, i.e. (+-0.5, +-0.5),
  so that the success disc lies fully inside the room.
- Starts are uniform over free space (rejection sampling), excluding points
  inside a wall capsule and points already inside the goal's success disc.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from interface.domains.base import MAX_STEPS, BatchDomain, SingleFromBatch

ARENA_HALF = 0.6
"""The arena is [-ARENA_HALF, ARENA_HALF]^2."""
WALL_RADIUS = 0.03
"""Capsule radius of every wall segment."""
_SEG_RANGES = ((-0.6, -0.4), (-0.2, 0.2), (0.4, 0.6))
WALL_SEGMENTS = np.array(
    [[0.0, a, 0.0, b] for a, b in _SEG_RANGES] + [[a, 0.0, b, 0.0] for a, b in _SEG_RANGES],
    dtype=np.float64,
)
"""(6, 4) wall segments as (x1, y1, x2, y2): three on x = 0, then three on y = 0."""
DOOR_CENTRES = np.array([[0.0, 0.3], [-0.3, 0.0], [0.0, -0.3], [0.3, 0.0]], dtype=np.float64)
"""Doors: between rooms 0|1 (top), 1|2 (left), 2|3 (bottom), 3|0 (right)."""
GOAL_INSET = 0.1
GOALS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], dtype=np.float64) * (
    ARENA_HALF - GOAL_INSET
)
"""(4, 2) goal positions, indexed like the rooms (quadrants counter-clockwise from top right)."""
STEP_LENGTH = 0.06
"""Distance one action moves the agent (tuned, see module docstring)."""
SUCCESS_RADIUS = 0.1
"""The goal is reached when the agent is within this distance of it (tuned)."""

NAV_ACTIONS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]], dtype=np.float64)
"""The 4 unit directions: 0 right, 1 up, 2 left, 3 down."""


def action_directions(n_directions: int) -> np.ndarray:
    """(n_directions, 2) unit vectors at angles 2*pi*k/n_directions (4 -> NAV_ACTIONS)."""
    if n_directions not in (4, 8):
        raise ValueError(f"navigation supports 4 or 8 action directions, got {n_directions}")
    ang = 2 * np.pi * np.arange(n_directions) / n_directions
    d = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    d[np.abs(d) < 1e-12] = 0.0
    return d


def room_of(positions: np.ndarray) -> np.ndarray:
    """(n,) room index (0 top-right, 1 top-left, 2 bottom-left, 3 bottom-right)."""
    x, y = positions[:, 0], positions[:, 1]
    right, top = x >= 0, y >= 0
    return np.where(top, np.where(right, 0, 1), np.where(right, 3, 2)).astype(np.int64)


def distance_to_walls(positions: np.ndarray) -> np.ndarray:
    """(n,) distance from each point to the nearest wall segment centre line."""
    a = WALL_SEGMENTS[None, :, :2]
    ab = WALL_SEGMENTS[None, :, 2:] - a
    ap = positions[:, None, :] - a
    t = np.clip((ap * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(positions[:, None, :] - closest, axis=-1).min(axis=1)


def _push_out_of_walls(p: np.ndarray, prev: np.ndarray) -> np.ndarray:
    """Project points that ended inside a capsule back onto its surface (sliding).

    Two passes over the six segments resolve the junction at the centre where
    two capsules meet.
    """
    # Only points near a wall can move, and each point's push depends on that point alone, so
    # the loop runs on those points only (the margin keeps rounding differences between the two
    # distance computations from ever leaving a push out). Most sub-steps end clear of every
    # wall: one vectorised check, then ~60 small numpy calls fewer.
    near = distance_to_walls(p) < WALL_RADIUS + 1e-9
    if near.any():
        p[near] = _push_out_of_walls_loop(p[near], prev[near])
    return p


def _push_out_of_walls_loop(p: np.ndarray, prev: np.ndarray) -> np.ndarray:
    for _ in range(2):
        for x1, y1, x2, y2 in WALL_SEGMENTS:
            a = np.array([x1, y1])
            ab = np.array([x2 - x1, y2 - y1])
            t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
            closest = a + t[:, None] * ab
            off = p - closest
            dist = np.linalg.norm(off, axis=1)
            inside = dist < WALL_RADIUS
            if not inside.any():
                continue
            # Normal from the segment to the point; if the point sits exactly on the
            # centre line (cannot happen from outside with sub-steps <= r/2), use the
            # side it came from.
            degenerate = inside & (dist < 1e-12)
            if degenerate.any():
                off[degenerate] = prev[degenerate] - closest[degenerate]
                dist[degenerate] = np.linalg.norm(off[degenerate], axis=1)
            normal = off[inside] / np.maximum(dist[inside], 1e-12)[:, None]
            p[inside] = closest[inside] + normal * WALL_RADIUS
    return p


def move(
    positions: np.ndarray, directions: np.ndarray, step_length: float = STEP_LENGTH
) -> np.ndarray:
    """Move points (n, 2) by step_length along unit directions (n, 2), sliding along walls."""
    p = np.array(positions, dtype=np.float64, copy=True)
    n_sub = max(1, int(np.ceil(step_length / (0.5 * WALL_RADIUS))))
    delta = np.asarray(directions, dtype=np.float64) * (step_length / n_sub)
    for _ in range(n_sub):
        prev = p.copy()
        p = np.clip(p + delta, -ARENA_HALF, ARENA_HALF)
        p = _push_out_of_walls(p, prev)
    return p


def sample_free_positions(
    rng: np.random.Generator, n: int, avoid: np.ndarray | None = None, avoid_radius: float = 0.0
) -> np.ndarray:
    """n points uniform over free space; optionally outside discs of avoid_radius around avoid (n,
    2)."""
    out = np.zeros((n, 2))
    todo = np.arange(n)
    while len(todo):
        cand = rng.uniform(-ARENA_HALF, ARENA_HALF, size=(len(todo), 2))
        ok = distance_to_walls(cand) >= WALL_RADIUS
        if avoid is not None:
            ok &= np.linalg.norm(cand - avoid[todo], axis=1) > avoid_radius
        out[todo[ok]] = cand[ok]
        todo = todo[~ok]
    return out


ROOM_CENTRES = np.array([[0.3, 0.3], [-0.3, 0.3], [-0.3, -0.3], [0.3, -0.3]], dtype=np.float64)
DOOR_AXIS = np.array([0, 1, 0, 1], dtype=np.int64)
"""Coordinate axis normal to each door's wall (doors 0, 2 are in x = 0; doors 1, 3 in y = 0)."""
DOOR_APPROACH = 0.1
"""Intent: aim at the point this far in front of a door, then go straight through."""
DOOR_HALF_SLOT = 0.06
"""Half-width of the straight-through slot (the free gap is 0.2 - 2 * 0.03 = 0.14 wide)."""
DOOR_SLOT_DEPTH = DOOR_APPROACH + 0.06
"""How far in front of a door the straight-through slot starts (beyond the approach point,
so an agent dithering around the approach point by up to a step is already in the slot)."""


def _route(positions: np.ndarray, goals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point: (door to go through next or -1 when in the goal's room, room behind that door)."""
    room = room_of(positions)
    goal_pos = GOALS[goals]
    diff = (goals - room) % 4
    door = np.full(len(room), -1, np.int64)
    nxt = room.copy()
    ccw, cw = diff == 1, diff == 3
    door[ccw], nxt[ccw] = room[ccw], (room[ccw] + 1) % 4
    door[cw], nxt[cw] = (room[cw] - 1) % 4, (room[cw] - 1) % 4
    opp = np.flatnonzero(diff == 2)
    if len(opp):
        p, g, r = positions[opp], goal_pos[opp], room[opp]
        d1a, d1b = DOOR_CENTRES[r], DOOR_CENTRES[(r + 1) % 4]  # via the ccw neighbour
        d2a, d2b = DOOR_CENTRES[(r - 1) % 4], DOOR_CENTRES[(r - 2) % 4]  # via the cw neighbour

        def length(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            return (
                np.linalg.norm(a - p, axis=1)
                + np.linalg.norm(b - a, axis=1)
                + np.linalg.norm(g - b, axis=1)
            )

        via_ccw = length(d1a, d1b) <= length(d2a, d2b)
        door[opp] = np.where(via_ccw, r, (r - 1) % 4)
        nxt[opp] = np.where(via_ccw, (r + 1) % 4, (r - 1) % 4)
    return door, nxt


def intended_velocity(positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """(n, 2) unit direction along a shortest door-to-door path to the goal.

    Same room: straight at the goal. Otherwise the next door is the shared one
    (adjacent room) or the first door of the shorter two-door route (opposite
    room). The user aims at a point DOOR_APPROACH in front of that door and,
    once lined up in front of it, goes straight through (perpendicular to the
    wall); aiming at the door centre itself would make a discrete-action agent
    dither on the wall line. Rooms are convex, so these straight segments never
    cross a wall: the simple, explicit version of "shortest path through the doors".
    """
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    goals = np.asarray(goals, dtype=np.int64).reshape(-1)
    door, nxt = _route(positions, goals)
    v = GOALS[goals] - positions
    via = np.flatnonzero(door >= 0)
    if len(via):
        d = door[via]
        axis = DOOR_AXIS[d]
        normal = np.zeros((len(via), 2))
        normal[np.arange(len(via)), axis] = np.sign(ROOM_CENTRES[nxt[via], axis])
        rel = positions[via] - DOOR_CENTRES[d]
        depth = (rel * normal).sum(1)  # negative on the near side
        lateral = np.abs(rel[np.arange(len(via)), 1 - axis])
        in_slot = (depth >= -DOOR_SLOT_DEPTH) & (lateral <= DOOR_HALF_SLOT)
        approach = DOOR_CENTRES[d] - DOOR_APPROACH * normal - positions[via]
        v[via] = np.where(in_slot[:, None], normal, approach)
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    return v / np.maximum(norm, 1e-12)


class BatchNavigation(BatchDomain):
    """n four-rooms episodes stepped together."""

    name = "nav"
    state_dim = 2
    n_goals = 4
    max_steps = MAX_STEPS

    def __init__(
        self,
        n: int,
        step_length: float = STEP_LENGTH,
        success_radius: float = SUCCESS_RADIUS,
        n_directions: int = 4,
        max_steps: int = MAX_STEPS,
    ) -> None:
        super().__init__(n)
        self.step_length = float(step_length)
        self.success_radius = float(success_radius)
        self.directions = action_directions(n_directions)
        self.n_actions = n_directions
        self.max_steps = int(max_steps)
        self.positions = np.zeros((self.n, 2))

    def reset(self, rng: np.random.Generator, goals: np.ndarray | None = None) -> np.ndarray:
        self.goals = self._draw_goals(rng, goals)
        self.positions = sample_free_positions(rng, self.n, GOALS[self.goals], self.success_radius)
        self.steps[:] = 0
        self.done[:] = False
        self.succeeded[:] = False
        return self.states()

    def reset_to(self, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Start all episodes at given free-space positions (n, 2) with given goals (n,)."""
        positions = np.asarray(positions, dtype=np.float64).reshape(self.n, 2)
        if (np.abs(positions) > ARENA_HALF).any() or (
            distance_to_walls(positions) < WALL_RADIUS
        ).any():
            raise ValueError("start positions must lie inside the arena and outside the walls")
        self.goals = self._draw_goals(np.random.default_rng(0), goals)
        self.positions = positions.copy()
        self.steps[:] = 0
        self.done[:] = False
        self.succeeded[:] = False
        return self.states()

    def states(self) -> np.ndarray:
        return self.positions.astype(np.float32)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        actions = self._check_actions(actions)
        active = ~self.done
        new = move(self.positions[active], self.directions[actions[active]], self.step_length)
        self.positions[active] = new
        self.steps[active] += 1
        reached = np.zeros(self.n, bool)
        reached[active] = (
            np.linalg.norm(new - GOALS[self.goals[active]], axis=1) <= self.success_radius
        )
        self.succeeded |= reached
        self.done |= reached | (self.steps >= self.max_steps)
        return self.states(), reached, self.done.copy()

    def intended_velocity(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        return intended_velocity(states, goals)

    def render_state(self, i: int) -> dict[str, Any]:
        return {
            "domain": self.name,
            "arena": [-ARENA_HALF, ARENA_HALF],
            "walls": WALL_SEGMENTS.tolist(),
            "wall_radius": WALL_RADIUS,
            "agent": self.positions[i].tolist(),
            "goal": GOALS[self.goals[i]].tolist(),
            "goal_index": int(self.goals[i]),
            "goals": GOALS.tolist(),
            "success_radius": self.success_radius,
            "step": int(self.steps[i]),
            "done": bool(self.done[i]),
            "success": bool(self.succeeded[i]),
        }


class Navigation(SingleFromBatch):
    """One four-rooms episode at a time (the live server's environment)."""

    batch_cls = BatchNavigation


DIRECTION_ACTIONS = np.array([0, 1, 2, 3], dtype=np.int64)
"""Directional interface: looking right/up/left/down -> actions right/up/left/down."""
