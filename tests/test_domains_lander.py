"""Lunar Lander with flat terrain and 5 landing zones (gymnasium Box2D)."""

import json

import numpy as np
import pytest

from interface.domains import make_batch_domain, make_domain
from interface.domains.lander import (
    ACTION_VELOCITIES,
    DIRECTION_ACTIONS,
    N_ZONES,
    ZONE_EDGES,
    flat_lunar_lander,
    heuristic_action,
    zone_of,
)


def test_terrain_is_flat_and_there_is_no_initial_push():
    env = flat_lunar_lander()
    obs, _ = env.reset(seed=123, options={"goal_zone": 0})
    edges = [f.shape.vertices for f in env.moon.fixtures]
    ys = np.array([v[1] for e in edges[1:] for v in e])
    assert len(edges) == 2 and np.allclose(ys, env.helipad_y)  # one flat edge at the helipad height
    # no random initial force: every seed starts identically (only engine dispersion is random)
    obs2, _ = flat_lunar_lander().reset(seed=7, options={"goal_zone": 4})
    assert np.array_equal(obs, obs2)
    assert abs(obs[2]) < 1e-6  # no horizontal velocity after the first frame
    # the patch of gymnasium's module constant is undone
    import gymnasium.envs.box2d.lunar_lander as ll

    assert ll.INITIAL_RANDOM == 1000.0


def test_zones_split_the_ground_into_five_equal_parts():
    assert np.allclose(np.diff(ZONE_EDGES), 0.4) and len(ZONE_EDGES) == N_ZONES + 1
    assert zone_of(np.array([-0.99, -0.5, 0.0, 0.3, 0.99])).tolist() == [0, 1, 2, 3, 4]


def test_heuristic_matches_gymnasium_on_the_centre_zone():
    from gymnasium.envs.box2d.lunar_lander import heuristic

    env = flat_lunar_lander()
    rng = np.random.default_rng(0)
    states = rng.uniform(-1, 1, size=(200, 8)).astype(np.float32)
    states[:, 6:] = rng.integers(0, 2, size=(200, 2))
    ours = heuristic_action(states, np.full(200, 2))  # zone 2 is centred on x = 0
    theirs = [heuristic(env, s) for s in states]
    assert ours.tolist() == theirs


def test_action_velocity_mapping_round_trips_through_the_directional_mapping():
    # looking right/up/left/down selects the action whose intended velocity is that direction
    dirs = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])
    assert np.array_equal(ACTION_VELOCITIES[DIRECTION_ACTIONS], dirs)


@pytest.mark.slow
def test_shifted_heuristic_lands_in_every_zone():
    env = make_batch_domain("lander", 10)
    s = env.reset(np.random.default_rng(0), goals=np.arange(10) % 5)
    for _ in range(env.max_steps):
        s, _, done = env.step(heuristic_action(s, env.goals))
        if done.all():
            break
    assert env.succeeded.mean() >= 0.9
    assert not env.crashed.any()
    landed_zone = zone_of(s[:, 0])
    assert np.array_equal(landed_zone[env.succeeded], env.goals[env.succeeded])


def test_determinism_batched_equals_unbatched_and_render_state():
    rng = np.random.default_rng(1)
    actions = rng.integers(0, 4, size=(40, 3))
    runs = []
    for _ in range(2):
        env = make_batch_domain("lander", 3, max_steps=40)
        out = [env.reset(np.random.default_rng(5))]
        for t in range(40):
            out.append(env.step(actions[t])[0])
        runs.append(np.stack(out))
    assert np.array_equal(runs[0], runs[1])
    # a single-episode lander driven by the same seed stream as batch element 0
    batch = make_batch_domain("lander", 1, max_steps=40)
    single = make_domain("lander", max_steps=40)
    sb = batch.reset(np.random.default_rng(9))
    ss = single.reset(np.random.default_rng(9))
    assert np.array_equal(sb[0], ss) and single.goal == batch.goals[0]
    for t in range(40):
        sb, succ, done = batch.step(actions[t, :1])
        r = single.step(int(actions[t, 0]))
        assert np.array_equal(r.state, sb[0]) and r.done == done[0]
        if r.done:
            break
    scene = json.loads(json.dumps(single.render_state()))
    assert scene["domain"] == "lander" and len(scene["zones"]) == 5
    assert scene["lander"]["vertices"]
