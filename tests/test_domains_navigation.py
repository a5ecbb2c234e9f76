"""Four-rooms geometry, dynamics and the single/batched domains."""

import json

import numpy as np
import pytest

from interface.domains import make_batch_domain, make_domain
from interface.domains.navigation import (
    ARENA_HALF,
    GOALS,
    NAV_ACTIONS,
    STEP_LENGTH,
    WALL_RADIUS,
    WALL_SEGMENTS,
    BatchNavigation,
    distance_to_walls,
    intended_velocity,
    move,
    room_of,
)

RIGHT, UP, LEFT, DOWN = 0, 1, 2, 3


def walk(start, action, n_steps, n_directions=4):
    env = BatchNavigation(1, n_directions=n_directions, max_steps=10_000)
    env.reset_to(np.array([start]), np.array([2]))  # goal far away (bottom left)
    path = [env.positions[0].copy()]
    for _ in range(n_steps):
        env.step(np.array([action]))
        path.append(env.positions[0].copy())
    return np.array(path)


@pytest.mark.parametrize(
    "start,action",
    [
        ((-0.2, 0.3), RIGHT),
        ((0.2, 0.3), LEFT),  # top door (x = 0 wall)
        ((0.0 + 0.3, 0.2), DOWN),
        ((-0.3, -0.2), UP),  # right / left doors (y = 0 wall)
    ],
)
def test_doors_are_passable(start, action):
    path = walk(start, action, 10)
    d = NAV_ACTIONS[action]
    assert (path[-1] - path[0]) @ d == pytest.approx(10 * STEP_LENGTH)  # no wall in the way
    axis = 0 if d[0] else 1
    assert np.sign(path[-1][axis]) == np.sign(d[axis])  # crossed into the next room


@pytest.mark.parametrize(
    "start,action,axis",
    [
        ((-0.2, 0.1), RIGHT, 0),
        ((-0.2, 0.5), RIGHT, 0),
        ((0.2, -0.5), LEFT, 0),
        ((0.1, 0.2), DOWN, 1),
        ((-0.5, -0.2), UP, 1),
        ((0.5, 0.2), DOWN, 1),
    ],
)
def test_walls_block(start, action, axis):
    path = walk(start, action, 40)
    # never crosses the wall centre line, stops at the capsule surface
    assert np.all(np.sign(path[:, axis]) == np.sign(start[axis]))
    assert abs(path[-1][axis]) == pytest.approx(WALL_RADIUS)


def test_moves_slide_along_walls_and_border():
    # diagonal up-right (8-direction action 1) against the central x = 0 wall:
    # x is blocked, y keeps its component
    path = walk((-WALL_RADIUS - 1e-9, 0.0 + 0.05), 1, 3, n_directions=8)
    assert path[-1][0] == pytest.approx(-WALL_RADIUS, abs=1e-6)
    assert path[-1][1] - path[0][1] == pytest.approx(3 * STEP_LENGTH / np.sqrt(2), rel=1e-6)
    # diagonal into the top border: y stays at the border, x keeps moving
    p = move(np.array([[0.2, ARENA_HALF]]), np.array([[np.sqrt(0.5), np.sqrt(0.5)]]))
    assert p[0, 1] == pytest.approx(ARENA_HALF)
    assert p[0, 0] == pytest.approx(0.2 + STEP_LENGTH / np.sqrt(2))


def _crosses_a_wall(a, b):
    """(n,) True where the straight move a -> b intersects a wall segment's centre line."""

    def orient(p, q, r):
        return np.sign(
            (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1])
            - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])
        )

    hit = np.zeros(len(a), bool)
    for x1, y1, x2, y2 in WALL_SEGMENTS:
        c, d = np.array([x1, y1]), np.array([x2, y2])
        hit |= (orient(a, b, c) * orient(a, b, d) < 0) & (orient(c, d, a) * orient(c, d, b) < 0)
    return hit


def test_random_walks_never_enter_or_cross_walls():
    rng = np.random.default_rng(0)
    env = make_batch_domain("nav", 300, n_directions=8, max_steps=400)
    prev = env.reset(rng).astype(np.float64)
    crossings = 0
    for _ in range(400):
        env.step(rng.integers(0, 8, size=300))
        p = env.positions
        assert (distance_to_walls(p) >= WALL_RADIUS - 1e-9).all()
        assert (np.abs(p) <= ARENA_HALF + 1e-12).all()
        # room changes happen (through the doors) but no move jumps through a wall
        assert not _crosses_a_wall(prev, p).any()
        crossings += int((room_of(p) != room_of(prev)).sum())
        env.done[:] = False  # keep walking (goal hits would otherwise freeze episodes)
        prev = p.copy()
    assert crossings > 50


def test_starts_are_in_free_space_and_not_at_the_goal():
    env = make_batch_domain("nav", 2000)
    s = env.reset(np.random.default_rng(1))
    assert s.shape == (2000, 2) and s.dtype == np.float32
    assert (distance_to_walls(env.positions) >= WALL_RADIUS).all()
    assert (np.linalg.norm(env.positions - GOALS[env.goals], axis=1) > env.success_radius).all()
    assert set(np.unique(env.goals)) == {0, 1, 2, 3}


def test_reset_is_deterministic_under_a_seed():
    a = make_batch_domain("nav", 50).reset(np.random.default_rng(7))
    b = make_batch_domain("nav", 50).reset(np.random.default_rng(7))
    c = make_batch_domain("nav", 50).reset(np.random.default_rng(8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


@pytest.mark.parametrize("n_directions", [4, 8])
def test_following_the_intent_always_reaches_the_goal(n_directions):
    env = make_batch_domain("nav", 1000, n_directions=n_directions)
    s = env.reset(np.random.default_rng(2))
    for _ in range(env.max_steps):
        v = intended_velocity(s, env.goals)
        s, _, done = env.step(np.argmax(v @ env.directions.T, axis=1))
        if done.all():
            break
    assert env.succeeded.all()
    assert env.steps.max() < 100


def test_batched_equals_unbatched_stepping():
    rng = np.random.default_rng(3)
    batch = make_batch_domain("nav", 20, max_steps=60)
    batch.reset(rng)
    singles = []
    for i in range(20):
        d = make_domain("nav", max_steps=60)
        d.reset(np.random.default_rng(0))
        d.batch.reset_to(batch.positions[i : i + 1], batch.goals[i : i + 1])
        singles.append(d)
    actions = rng.integers(0, 4, size=(60, 20))
    for t in range(60):
        states, success, done = batch.step(actions[t])
        for i, d in enumerate(singles):
            if d.batch.done[0]:
                assert done[i] and not success[i]
                continue
            r = d.step(int(actions[t, i]))
            assert np.array_equal(r.state, states[i])
            assert r.success == success[i] and r.done == done[i]


def test_done_episodes_stay_frozen_and_bad_actions_are_rejected():
    env = make_batch_domain("nav", 2, max_steps=3)
    env.reset(np.random.default_rng(0))
    for _ in range(3):
        env.step(np.array([0, 1]))
    frozen = env.positions.copy()
    _, success, done = env.step(np.array([2, 2]))
    assert done.all() and not success.any() and np.array_equal(env.positions, frozen)
    with pytest.raises(ValueError):
        env.step(np.array([0, 4]))
    with pytest.raises(ValueError):
        env.step(np.array([0]))


def test_single_domain_contract_and_render_state():
    d = make_domain("nav")
    s = d.reset(np.random.default_rng(0), goal=3)
    assert d.goal == 3 and s.shape == (2,)
    r = d.step(0)
    assert r.state.shape == (2,) and not r.done
    scene = json.loads(json.dumps(d.render_state()))
    assert scene["domain"] == "nav" and scene["goal"] == GOALS[3].tolist()
    assert len(scene["walls"]) == 6
    with pytest.raises(ValueError):
        make_domain("nowhere")
