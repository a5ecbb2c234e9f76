"""Planar kinematic pushing."""

import json

import numpy as np
import pytest

from interface.domains import make_batch_domain, make_domain
from interface.domains.pushing import (
    ACTION_VELOCITIES,
    EFFECTOR_STEP,
    GOALS,
    PUCK_LIMIT,
    PUCK_RADIUS,
    intended_velocity,
    push,
)


def test_actions_are_eight_unit_directions_with_x2t_indexing():
    assert ACTION_VELOCITIES.shape == (8, 2)
    assert np.allclose(np.linalg.norm(ACTION_VELOCITIES, axis=1), 1)
    assert ACTION_VELOCITIES[0].tolist() == [1, 0] and ACTION_VELOCITIES[2].tolist() == [0, 1]


def test_reset_puts_both_at_the_centre_and_first_push_moves_the_puck_ahead():
    env = make_batch_domain("pushing", 3)
    s = env.reset(np.random.default_rng(0), goals=np.array([0, 1, 2]))
    assert s.shape == (3, 4) and np.all(s == 0)
    s, _, _ = env.step(np.array([0, 2, 5]))
    for i, a in enumerate([0, 2, 5]):
        d = ACTION_VELOCITIES[a]
        assert np.allclose(s[i, :2], EFFECTOR_STEP * d, atol=1e-6)
        assert np.allclose(s[i, 2:], (EFFECTOR_STEP + PUCK_RADIUS) * d, atol=1e-6)


def test_push_along_the_contact_normal_and_no_push_without_contact():
    # effector touching the puck from the left, moving right: puck moves right by one step
    e, p = push(np.array([[0.0, 0.0]]), np.array([[PUCK_RADIUS, 0.0]]), np.array([[1.0, 0.0]]))
    assert np.allclose(p, [[PUCK_RADIUS + EFFECTOR_STEP, 0.0]]) and np.allclose(
        e, [[EFFECTOR_STEP, 0]]
    )
    # off-centre contact (normal at 45 degrees) pushing right: the puck also moves up
    n = np.array([[np.sqrt(0.5), np.sqrt(0.5)]])
    e, p = push(np.zeros((1, 2)), n * PUCK_RADIUS, np.array([[1.0, 0.0]]))
    assert p[0, 0] > n[0, 0] * PUCK_RADIUS and p[0, 1] > n[0, 1] * PUCK_RADIUS
    assert np.linalg.norm(p - e) == pytest.approx(PUCK_RADIUS)
    # moving away: nothing happens to the puck
    e, p = push(np.zeros((1, 2)), np.array([[PUCK_RADIUS, 0.0]]), np.array([[-1.0, 0.0]]))
    assert np.allclose(p, [[PUCK_RADIUS, 0.0]])


def test_puck_and_effector_stay_on_the_table_and_never_overlap():
    rng = np.random.default_rng(0)
    env = make_batch_domain("pushing", 200, max_steps=300)
    env.reset(rng)
    for _ in range(300):
        env.step(rng.integers(0, 8, size=200))
        assert (np.abs(env.effector) <= 1 + 1e-12).all()
        assert (np.abs(env.puck) <= PUCK_LIMIT + 1e-12).all()
        moved = np.linalg.norm(env.puck, axis=1) > 0
        gap = np.linalg.norm(env.effector - env.puck, axis=1)
        assert (gap[moved] >= PUCK_RADIUS - 1e-6).all()
        env.done[:] = False


def test_scripted_pusher_reaches_every_goal():
    env = make_batch_domain("pushing", 200)
    s = env.reset(np.random.default_rng(1))
    for _ in range(env.max_steps):
        v = intended_velocity(s, env.goals)
        s, _, done = env.step(np.argmax(v @ ACTION_VELOCITIES.T, axis=1))
        if done.all():
            break
    assert env.succeeded.all()
    assert set(env.goals.tolist()) == {0, 1, 2, 3}


def test_scripted_pusher_goes_around_a_puck_that_is_in_the_way():
    env = make_batch_domain("pushing", 1)
    env.reset(np.random.default_rng(0), goals=np.array([1]))  # goal top left
    env.effector[:] = [-0.4, 0.2]  # between puck and goal: must get behind the puck first
    env.puck[:] = [0.0, 0.0]
    s = env.states()
    for _ in range(env.max_steps):
        v = intended_velocity(s, env.goals)
        s, _, done = env.step(np.argmax(v @ ACTION_VELOCITIES.T, axis=1))
        if done[0]:
            break
    assert env.succeeded[0]


def test_batched_equals_unbatched_and_render_state():
    rng = np.random.default_rng(2)
    actions = rng.integers(0, 8, size=(80, 6))
    batch = make_batch_domain("pushing", 6, max_steps=80)
    batch.reset(np.random.default_rng(0), goals=np.arange(6) % 4)
    singles = [make_domain("pushing", max_steps=80) for _ in range(6)]
    for i, d in enumerate(singles):
        d.reset(np.random.default_rng(0), goal=i % 4)
    for t in range(80):
        states, success, done = batch.step(actions[t])
        for i, d in enumerate(singles):
            if d.batch.done[0]:
                continue
            r = d.step(int(actions[t, i]))
            assert np.array_equal(r.state, states[i]) and r.success == success[i]
    scene = json.loads(json.dumps(singles[0].render_state()))
    assert scene["domain"] == "pushing" and scene["goal"] == GOALS[0].tolist()
