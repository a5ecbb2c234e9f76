"""Lunar Lander with 5 landing zones (paper appendix, after Reddy et al. 2018).

gymnasium's Box2D `LunarLander` (discrete actions 0 noop, 1 left orientation
engine, 2 main engine, 3 right orientation engine), changed as the paper says:

- Terrain made flat. `FlatLunarLander.reset` lets gymnasium build its world and
  then replaces the random terrain body (`self.moon`) with one flat edge at
  gymnasium's helipad height `H / 4` (so gymnasium's observation, which is
  relative to the helipad height, is unchanged). The helipad flags are moved to
  the goal zone, so `render()` shows the user's target.
- The initial random force is zero. gymnasium applies
  `uniform(-INITIAL_RANDOM, INITIAL_RANDOM)` in `reset` from a module constant;
  we set that constant to 0 for the duration of our `reset` (under a lock, since
  it is module-global).
- The ground is split into 5 equal landing zones over the normalised x range
  [-1, 1] (zone z spans [-1 + 0.4 z, -0.6 + 0.4 z]); one is drawn per episode.

Success and episode end (our definitions; the paper only says "landed in the
goal zone"): the lander is *at rest* when both legs touch the ground, it has not
crashed, and its normalised speed (obs[2], obs[3]) and angular speed (obs[5])
are all below REST_SPEED. gymnasium's own "not awake" test waits for Box2D's
0.5 s sleep timer, which with the paper's 200-step cap would cut off many good
landings. The episode ends when the lander is at rest (success iff its x lies in
the goal zone), crashes, leaves the screen (|x| >= 1) or reaches 200 steps.

Frame skip (our deviation): every action is held for FRAME_SKIP = 2 physics
frames. gymnasium's lander runs at 50 frames per second; from its start at the
top of the screen even the unmodified heuristic needs about 250-350 frames to
reach and settle on the outer zones, so with one frame per step and the paper's
200-step cap most episodes would time out (measured: 43 % heuristic success).
With 2 frames per step the heuristic lands in the goal zone in 99 % of
episodes, 122 steps on average, and the 200-step cap is kept.

The intended action is gymnasium's `heuristic` controller run on the state with
x shifted by the goal zone's centre (so it hovers to and lands on that zone).
Its discrete action maps to a 2-D intended velocity with ACTION_VELOCITIES:
main engine = up, left engine = left, right engine = right, noop = down (let it
fall). The directional interface maps the screen halves back the same way
(DIRECTION_ACTIONS). Box2D envs cannot be vectorised: BatchLander loops.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from interface.domains.base import MAX_STEPS, BatchDomain, SingleFromBatch

N_ZONES = 5
ZONE_EDGES = np.linspace(-1.0, 1.0, N_ZONES + 1)
"""Normalised x edges of the landing zones."""
ZONE_CENTRES = 0.5 * (ZONE_EDGES[:-1] + ZONE_EDGES[1:])
REST_SPEED = 0.05
"""At rest: |obs vx|, |obs vy| and |obs angular speed| all below this, both legs down."""
FRAME_SKIP = 2
"""Physics frames (1/50 s each) per action; see the module docstring."""
ACTION_VELOCITIES = np.array([[0.0, -1.0], [-1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
"""(4, 2) intended 2-D velocity of each action: noop down, left engine left, main up, right engine
right."""
DIRECTION_ACTIONS = np.array([3, 2, 1, 0], dtype=np.int64)
"""Directional interface: looking right/up/left/down -> right engine / main engine / left engine /
noop."""

_INITIAL_RANDOM_LOCK = threading.Lock()


def _make_env_class() -> type:
    """Build FlatLunarLander lazily so importing this module does not import Box2D."""
    import gymnasium.envs.box2d.lunar_lander as ll
    from Box2D.b2 import edgeShape

    class FlatLunarLander(ll.LunarLander):
        """gymnasium's LunarLander with flat terrain, no initial push and a goal zone."""

        def __init__(self, **kwargs: Any) -> None:
            kwargs.setdefault("continuous", False)
            kwargs.setdefault("enable_wind", False)
            super().__init__(**kwargs)
            self.goal_zone = N_ZONES // 2

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            options = dict(options or {})
            self.goal_zone = int(options.pop("goal_zone", self.goal_zone))
            if not 0 <= self.goal_zone < N_ZONES:
                raise ValueError(f"goal_zone must lie in [0, {N_ZONES}), got {self.goal_zone}")
            with _INITIAL_RANDOM_LOCK:
                saved = ll.INITIAL_RANDOM
                ll.INITIAL_RANDOM = 0.0
                try:
                    obs, info = super().reset(seed=seed, options=options)
                finally:
                    ll.INITIAL_RANDOM = saved
            self._flatten_terrain()
            return obs, info

        def _flatten_terrain(self) -> None:
            w = ll.VIEWPORT_W / ll.SCALE
            h = ll.VIEWPORT_H / ll.SCALE
            y = self.helipad_y
            self.world.DestroyBody(self.moon)
            self.moon = self.world.CreateStaticBody(shapes=edgeShape(vertices=[(0, 0), (w, 0)]))
            self.moon.CreateEdgeFixture(vertices=[(0, y), (w, y)], density=0, friction=0.1)
            self.moon.color1 = (0.0, 0.0, 0.0)
            self.moon.color2 = (0.0, 0.0, 0.0)
            self.sky_polys = [[(0, y), (w, y), (w, h), (0, h)]]
            lo, hi = ZONE_EDGES[self.goal_zone], ZONE_EDGES[self.goal_zone + 1]
            self.helipad_x1 = (lo + 1.0) * w / 2
            self.helipad_x2 = (hi + 1.0) * w / 2

    return FlatLunarLander


_ENV_CLASS: type | None = None


def flat_lunar_lander(**kwargs: Any) -> Any:
    """A new FlatLunarLander env (gymnasium API)."""
    global _ENV_CLASS
    if _ENV_CLASS is None:
        _ENV_CLASS = _make_env_class()
    return _ENV_CLASS(**kwargs)


def heuristic_action(states: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """gymnasium's `heuristic`, vectorised, aiming at each goal zone's centre. (n, 8), (n,) ->
    (n,)."""
    s = np.array(states, dtype=np.float64).reshape(-1, 8)
    x = s[:, 0] - ZONE_CENTRES[np.asarray(goals, dtype=np.int64)]
    angle_targ = np.clip(x * 0.5 + s[:, 2] * 1.0, -0.4, 0.4)
    hover_targ = 0.55 * np.abs(x)
    angle_todo = (angle_targ - s[:, 4]) * 0.5 - s[:, 5] * 1.0
    hover_todo = (hover_targ - s[:, 1]) * 0.5 - s[:, 3] * 0.5
    legs = (s[:, 6] > 0) | (s[:, 7] > 0)
    angle_todo = np.where(legs, 0.0, angle_todo)
    hover_todo = np.where(legs, -s[:, 3] * 0.5, hover_todo)
    a = np.zeros(len(s), np.int64)
    a = np.where(angle_todo > 0.05, 1, a)
    a = np.where(angle_todo < -0.05, 3, a)
    a = np.where((hover_todo > np.abs(angle_todo)) & (hover_todo > 0.05), 2, a)
    return a


def intended_velocity(states: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """(n, 8) lander observations, (n,) goal zones -> (n, 2) intended velocity."""
    return ACTION_VELOCITIES[heuristic_action(states, goals)]


def zone_of(x: np.ndarray) -> np.ndarray:
    """(n,) normalised x -> landing zone index (clipped to 0..4)."""
    return np.clip(np.searchsorted(ZONE_EDGES, x, side="right") - 1, 0, N_ZONES - 1)


def landing_outcome(env: Any, obs: np.ndarray, terminated: bool) -> tuple[bool, bool]:
    """(crashed, at rest) after a step: out of bounds or hull contact is a crash; legs down and
    nearly still, or put to sleep by Box2D, is at rest."""
    crashed = bool(env.game_over or abs(obs[0]) >= 1.0)
    at_rest = (
        not crashed
        and obs[6] > 0
        and obs[7] > 0
        and max(abs(obs[2]), abs(obs[3]), abs(obs[5])) < REST_SPEED
    ) or (not crashed and terminated)  # Box2D put it to sleep: at rest too
    return crashed, bool(at_rest)


class BatchLander(BatchDomain):
    """n FlatLunarLander episodes; Box2D is not vectorisable, so this loops over n envs."""

    name = "lander"
    state_dim = 8
    n_actions = 4
    n_goals = N_ZONES
    max_steps = MAX_STEPS

    def __init__(self, n: int, max_steps: int = MAX_STEPS, frame_skip: int = FRAME_SKIP) -> None:
        super().__init__(n)
        self.max_steps = int(max_steps)
        if frame_skip < 1:
            raise ValueError(f"frame_skip must be >= 1, got {frame_skip}")
        self.frame_skip = int(frame_skip)
        self.envs = [flat_lunar_lander() for _ in range(self.n)]
        self.obs = np.zeros((self.n, 8), np.float32)
        self.crashed = np.zeros(self.n, bool)
        self.landed = np.zeros(self.n, bool)

    def reset(self, rng: np.random.Generator, goals: np.ndarray | None = None) -> np.ndarray:
        self.goals = self._draw_goals(rng, goals)
        seeds = rng.integers(0, 2**31 - 1, size=self.n)
        for i, env in enumerate(self.envs):
            self.obs[i], _ = env.reset(
                seed=int(seeds[i]), options={"goal_zone": int(self.goals[i])}
            )
        self.steps[:] = 0
        self.done[:] = False
        self.succeeded[:] = False
        self.crashed[:] = False
        self.landed[:] = False
        return self.obs.copy()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        actions = self._check_actions(actions)
        reached = np.zeros(self.n, bool)
        for i in np.flatnonzero(~self.done):
            env = self.envs[i]
            for _ in range(self.frame_skip):
                obs, _, terminated, _, _ = env.step(int(actions[i]))
                if terminated:
                    break
            self.obs[i] = obs
            self.steps[i] += 1
            crashed, at_rest = landing_outcome(env, obs, terminated)
            if at_rest:
                self.landed[i] = True
                reached[i] = zone_of(np.array([obs[0]]))[0] == self.goals[i]
            self.crashed[i] = crashed
            self.done[i] = crashed or at_rest or self.steps[i] >= self.max_steps
        self.succeeded |= reached
        return self.obs.copy(), reached, self.done.copy()

    def render_state(self, i: int) -> dict[str, Any]:
        import gymnasium.envs.box2d.lunar_lander as ll

        env = self.envs[i]
        w, h = ll.VIEWPORT_W / ll.SCALE, ll.VIEWPORT_H / ll.SCALE

        def body(b: Any) -> dict[str, Any]:
            verts = [list(b.transform * v) for f in b.fixtures for v in f.shape.vertices]
            return {"position": list(b.position), "angle": float(b.angle), "vertices": verts}

        return {
            "domain": self.name,
            "world": [w, h],
            "ground_y": float(env.helipad_y),
            "lander": body(env.lander) if env.lander else None,
            "legs": [body(leg) for leg in env.legs] if env.lander else [],
            "zones": [
                [float(a), float(b)] for a, b in zip(ZONE_EDGES[:-1], ZONE_EDGES[1:], strict=True)
            ],
            "goal_index": int(self.goals[i]),
            "observation": self.obs[i].tolist(),
            "step": int(self.steps[i]),
            "done": bool(self.done[i]),
            "success": bool(self.succeeded[i]),
            "crashed": bool(self.crashed[i]),
        }


class Lander(SingleFromBatch):
    """One lander episode at a time (the live server's environment)."""

    batch_cls = BatchLander
