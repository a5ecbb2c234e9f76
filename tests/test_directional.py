"""GazeEstimator and the directional interface."""

import json

import numpy as np
import pytest

from interface.directional import (
    DirectionalInterface,
    GazeEstimator,
    calibrate_estimator,
    direction_of,
)
from interface.users import RecordedGazeUser, SimulatedUser, list_participants


def test_estimator_recovers_a_linear_map_and_round_trips_through_json():
    rng = np.random.default_rng(0)
    w = rng.standard_normal((16, 2))
    x = rng.standard_normal((200, 16))
    y = x @ w + np.array([0.5, -1.0])
    est = GazeEstimator(alpha=1e-3).fit(x, y)
    x_test = rng.standard_normal((50, 16))
    assert np.allclose(est.predict(x_test), x_test @ w + np.array([0.5, -1.0]), atol=1e-3)
    again = GazeEstimator.from_dict(json.loads(json.dumps(est.to_dict())))
    assert np.array_equal(again.predict(x_test), est.predict(x_test))


def test_estimator_handles_fewer_samples_than_dims_and_dead_units():
    rng = np.random.default_rng(1)
    x = np.maximum(rng.standard_normal((40, 128)), 0)
    x[:, :10] = 0.0  # dead ReLU units
    est = GazeEstimator().fit(x, rng.standard_normal((40, 2)))
    assert np.isfinite(est.predict(x)).all()


def test_estimator_rejects_bad_input():
    with pytest.raises(ValueError):
        GazeEstimator().fit(np.zeros((10, 4)), np.zeros((10, 3)))
    with pytest.raises(ValueError):
        GazeEstimator().fit(np.full((10, 4), np.nan), np.zeros((10, 2)))
    with pytest.raises(RuntimeError):
        GazeEstimator().predict(np.zeros((1, 4)))
    est = GazeEstimator().fit(np.random.default_rng(0).random((10, 4)), np.zeros((10, 2)))
    with pytest.raises(ValueError):
        est.predict(np.zeros((1, 5)))
    with pytest.raises(ValueError):
        GazeEstimator.from_dict({"alpha": 1.0})


def test_direction_is_the_dominant_axis():
    pos = np.array([[1.0, 0.2], [0.1, 2.0], [-3.0, 1.0], [0.5, -0.7]])
    assert direction_of(pos).tolist() == [0, 1, 2, 3]


@pytest.mark.parametrize(
    "domain,expected", [("nav", [0, 1, 2, 3]), ("pushing", [0, 2, 4, 6]), ("lander", [3, 2, 1, 0])]
)
def test_noise_free_simulated_user_is_decoded_perfectly(domain, expected):
    from interface.users import CommandModelConfig

    user = SimulatedUser(domain, CommandModelConfig(sigma=0.0, lag_prob=0.0, projection_seed=2))
    iface = DirectionalInterface.calibrate(domain, user, np.random.default_rng(0), 10)
    rng = np.random.default_rng(1)
    acts = [iface.act(None, user.calibration_commands(d, 5, rng)) for d in range(4)]
    assert [a.tolist() for a in acts] == [[e] * 5 for e in expected]
    again = DirectionalInterface.from_dict(json.loads(json.dumps(iface.to_dict())))
    assert again.domain == domain and again.kind == "directional"


def test_calibration_is_deterministic_under_a_seed():
    user = SimulatedUser("nav")
    a = calibrate_estimator(user, np.random.default_rng(3)).to_dict()
    b = calibrate_estimator(user, np.random.default_rng(3)).to_dict()
    assert a == b


# `or [0]`: with the data missing the test fails instead of collecting zero cases.
@pytest.mark.parametrize("participant", list_participants() or [0])
def test_calibration_beats_chance_on_recorded_users(participant):
    """20 calibration samples per direction, decoded on the separate data.hdf5 recording."""
    user = RecordedGazeUser("nav", participant=participant)
    iface = DirectionalInterface.calibrate("nav", user, np.random.default_rng(0), 20)
    accuracy = []
    for d in range(4):  # right, up, left, down = recorded targets 0, 2, 4, 6
        x = user._obses[user._groups_of_target[2 * d]].reshape(-1, user.dim)
        accuracy.append(np.mean(iface.act(None, x) == d))
    # chance is 0.25; the weakest recorded person decodes at about 0.39
    assert np.mean(accuracy) > 0.33
