"""Simulated and recorded-gaze users."""

import numpy as np
import pytest

from interface.domains import make_batch_domain
from interface.domains.navigation import NAV_ACTIONS, intended_velocity
from interface.users import (
    DEFAULT_GAZE_ROOT,
    CommandModelConfig,
    GazeDataMissing,
    RecordedGazeUser,
    SimulatedUser,
    paper_command_config,
)
from interface.users.recorded import load_participant, nearest_target


def nav_states(n=64, seed=0):
    env = make_batch_domain("nav", n)
    return env, env.reset(np.random.default_rng(seed))


def test_paper_defaults():
    assert (paper_command_config("nav").sigma, paper_command_config("nav").lag_prob) == (1.0, 0.75)
    assert (paper_command_config("lander").sigma, paper_command_config("lander").lag_prob) == (
        0.25,
        0.25,
    )
    with pytest.raises(ValueError):
        CommandModelConfig(lag_prob=1.0)
    with pytest.raises(ValueError):
        CommandModelConfig(sigma=-1)


def test_noise_free_command_is_relu_of_projected_intent():
    env, s = nav_states()
    user = SimulatedUser("nav", CommandModelConfig(sigma=0.0, lag_prob=0.0, projection_seed=3))
    user.reset(env.goals, np.random.default_rng(0))
    x = user.command(s)
    v = intended_velocity(s, env.goals)
    assert x.shape == (64, 128) and x.dtype == np.float32
    assert np.allclose(x, np.maximum(v @ user.model.projection.T, 0), atol=1e-6)
    # a different projection seed is a different person
    other = SimulatedUser("nav", CommandModelConfig(sigma=0.0, lag_prob=0.0, projection_seed=4))
    assert not np.allclose(other.model.projection, user.model.projection)


def test_lag_repeats_previous_command_at_the_configured_rate():
    env, s = nav_states(n=2000)
    user = SimulatedUser("nav", CommandModelConfig(sigma=1.0, lag_prob=0.75))
    user.reset(env.goals, np.random.default_rng(1))
    first = user.command(s)
    second = user.command(s)
    repeated = np.all(first == second, axis=1)
    assert abs(repeated.mean() - 0.75) < 0.03
    assert (first >= 0).all()


def test_simulated_user_is_deterministic_under_a_seed():
    env, s = nav_states()
    outs = []
    for _ in range(2):
        user = SimulatedUser("nav")
        user.reset(env.goals, np.random.default_rng(5))
        outs.append(np.stack([user.command(s) for _ in range(5)]))
    assert np.array_equal(outs[0], outs[1])


def test_calibration_commands_point_the_right_way():
    user = SimulatedUser("nav", CommandModelConfig(sigma=0.0, lag_prob=0.0))
    for d in range(4):
        x = user.calibration_commands(d, 10, np.random.default_rng(0))
        assert np.allclose(x, np.maximum(NAV_ACTIONS[d] @ user.model.projection.T, 0), atol=1e-6)
    with pytest.raises(ValueError):
        user.calibration_commands(4, 1, np.random.default_rng(0))


def test_command_before_reset_or_wrong_shape_is_an_error():
    user = SimulatedUser("nav")
    with pytest.raises(RuntimeError):
        user.command(np.zeros((1, 2)))
    user.reset(np.zeros(3), np.random.default_rng(0))
    with pytest.raises(ValueError):
        user.command(np.zeros((2, 2)))


def test_nearest_target_uses_y_up_angles():
    v = np.array([[1, 0], [1, 1], [0, 1], [-1, 0], [0, -1], [1, -0.1]])
    assert nearest_target(v).tolist() == [0, 1, 2, 4, 6, 0]


def test_recorded_user_emits_that_persons_recorded_features():
    data = load_participant(DEFAULT_GAZE_ROOT, 2, "default")
    env, s = nav_states(n=32)
    user = RecordedGazeUser("nav", participant=2)
    user.reset(env.goals, np.random.default_rng(0))
    k = nearest_target(intended_velocity(s, env.goals))
    x = user.command(s)
    assert x.shape == (32, 128) and x.dtype == np.float32
    for i in range(32):
        pool = data["obses"][data["targets"] == k[i]].reshape(-1, 128)
        assert np.any(np.all(pool == x[i], axis=1)), (
            "command is not a recorded sample of the intended target"
        )
    # consecutive steps with the same intent play one recorded group in order
    x2 = user.command(s)
    g, p = user._group, user._pos
    assert np.array_equal(x2, data["obses"][g, p - 1])


def test_recorded_calibration_comes_from_the_calibration_file():
    data = load_participant(DEFAULT_GAZE_ROOT, 0, "offline")
    user = RecordedGazeUser("nav", participant=0, session="offline")
    left = user.calibration_commands(2, 20, np.random.default_rng(0))  # look left = target k = 4
    expected = data["signals"][nearest_target(data["labels"]) == 4]
    assert len(expected) == 20
    assert sorted(map(tuple, left)) == sorted(map(tuple, expected))


def test_missing_gaze_data_is_a_clear_error(tmp_path):
    with pytest.raises(GazeDataMissing, match="recorded gaze file not found"):
        RecordedGazeUser("nav", participant=0, root=tmp_path)
    with pytest.raises(ValueError, match=r"one of \[0, 1, 2, 3, 4, 5, 6, 7\]"):
        RecordedGazeUser("nav", participant=9)
