"""Recorded gaze centred on the session's own calibration (interface/users/recorded.py,
CENTERING): the centre, the replayed commands, a directional interface's indifference to it,
and `orbit recorded --center` end to end at tiny scale (the checkpoint remembers it)."""

from __future__ import annotations

import json

import numpy as np
import torch
from typer.testing import CliRunner

from interface.directional import DirectionalInterface
from interface.orbit import OrbitAgent
from interface.users.factory import make_user
from interface.users.recorded import calibration_center
from server.cli import app


def test_centre_is_the_mean_of_the_cardinal_targets_means():
    x = np.array([[1.0, 0.0], [3.0, 0.0], [0.0, 10.0], [5.0, 5.0], [100.0, 100.0]], np.float32)
    targets = np.array([0, 0, 2, 4, 1])  # target 1 is not cardinal; 6 is absent
    # per-target means: 0 -> (2, 0), 2 -> (0, 10), 4 -> (5, 5); equal weights, not per sample
    np.testing.assert_allclose(calibration_center(x, targets), [7 / 3, 5.0], rtol=1e-6)
    # no cardinal target recorded: every target present counts
    np.testing.assert_allclose(calibration_center(x[4:], targets[4:]), [100.0, 100.0])


def test_centred_user_replays_the_raw_commands_minus_the_centre():
    raw = make_user("nav", "recorded", 5, session="offline")
    cen = make_user("nav", "recorded", 5, session="offline", center=True)
    c = raw.recording.calibration_center()
    assert np.abs(c).max() > 0.1  # a real offset to remove
    assert cen.describe()["centered"] is True
    np.testing.assert_allclose(cen.recording.calibration_center(), 0.0, atol=1e-5)
    goals, states = np.array([0, 1, 2, 3]), np.full((4, 2), 0.5)
    for u in (raw, cen):
        u.reset(goals, np.random.default_rng(3))
    for _ in range(15):  # past one 10-sample group: new groups draw the same way
        np.testing.assert_allclose(cen.command(states), raw.command(states) - c, atol=1e-5)
    a, b = (u.calibration_commands(1, 7, np.random.default_rng(0)) for u in (raw, cen))
    np.testing.assert_allclose(b, a - c, atol=1e-5)


def test_a_calibrated_directional_interface_ignores_the_centring():
    raw = make_user("nav", "recorded", 0)
    cen = make_user("nav", "recorded", 0, center=True)
    ia, ib = (
        DirectionalInterface.calibrate("nav", u, np.random.default_rng(1), 20) for u in (raw, cen)
    )
    goals, states = np.array([0, 1, 2, 3] * 4), np.random.default_rng(2).random((16, 2))
    for u in (raw, cen):
        u.reset(goals, np.random.default_rng(4))
    for _ in range(12):
        np.testing.assert_array_equal(
            ia.act(states, raw.command(states)), ib.act(states, cen.command(states))
        )


TINY = [
    "recorded",
    "--target",
    "5",
    "--train",
    "0,3",
    "--scale",
    "tiny",
    "--interfaces",
    "2",
    "--episodes-per",
    "4",
    "--episodes",
    "2",
    "--eval-episodes",
    "4",
    "--stream",
    "validation",
]


def test_orbit_recorded_center_trains_marks_and_refuses_a_mismatched_checkpoint(tmp_path):
    torch.manual_seed(0)
    out = tmp_path / "c"
    r = CliRunner().invoke(app, [*TINY, "--center", "--out", str(out)])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "recorded.json").read_text())
    assert res["centered_commands"] is True
    assert res["target_user"]["centered"] is True
    agent = OrbitAgent.load(out / "pretrained.pt")
    assert agent.cfg.extra["centered_commands"] is True
    # fine-tuning it on raw features would feed it numbers it never saw: refused, with the fix
    r = CliRunner().invoke(
        app, [*TINY, "--pretrained", str(out / "pretrained.pt"), "--out", str(tmp_path / "r")]
    )
    assert r.exit_code == 2
    assert "pretrained with centred commands; pass --center" in r.output
    assert not (tmp_path / "r" / "recorded.json").exists()


def test_leave_one_out_settings_name_the_centring(tmp_path):
    out = tmp_path / "loo"
    args = ["recorded", "--leave-one-out", "--participants", "0,3", *TINY[5:], "--out", str(out)]
    r = CliRunner().invoke(app, [*args, "--center"])
    assert r.exit_code == 0, r.output
    assert json.loads((out / "settings.json").read_text())["centered_commands"] is True
    assert "centred on its own calibration" in (out / "leave_one_out.md").read_text()
    # the same folder without --center is another setting
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2
    assert "centered_commands" in r.output
