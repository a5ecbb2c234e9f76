"""The validation and test streams never share a seed (interface/streams.py)."""

from __future__ import annotations

import pytest

from interface.streams import (
    MAX_INTERFACES,
    MAX_OFFLINE_SEED,
    MAX_SEED,
    PURPOSES,
    offline_seed,
    stream_seed,
)


def test_validation_and_test_streams_never_share_a_seed():
    val = {stream_seed(p, s, "validation") for p in PURPOSES for s in range(MAX_SEED)}
    test = {stream_seed(p, s, "test") for p in PURPOSES for s in range(MAX_SEED)}
    assert len(val) == len(test) == len(PURPOSES) * MAX_SEED  # no collision inside a stream
    assert not val & test
    offline = {offline_seed(s, i) for s in range(MAX_OFFLINE_SEED) for i in range(MAX_INTERFACES)}
    assert not offline & (val | test)  # training data never replays an evaluation episode


def test_validation_stream_keeps_the_offsets_earlier_choices_were_made_on():
    assert stream_seed("evaluation", 3, "validation") == 10_003
    assert stream_seed("directional_calibration", 0, "validation") == 20_000
    assert stream_seed("online", 2, "validation") == 30_002
    assert stream_seed("recorded_calibration", 1, "validation") == 40_001


@pytest.mark.parametrize(
    "args", [("evaluation", MAX_SEED, "test"), ("evaluation", 0, "train"), ("eval", 0, "test")]
)
def test_out_of_range_or_unknown_is_refused(args):
    with pytest.raises(ValueError):
        stream_seed(*args)
    with pytest.raises(ValueError):
        offline_seed(MAX_OFFLINE_SEED, 0)


def test_evaluation_draws_differ_between_streams():
    """The same experiment seed gives other episodes on the test stream than on validation."""
    from interface.directional import DirectionalInterface
    from interface.orbit.experiments import evaluate_interface, make_user

    user = make_user("nav", "scripted")
    di = DirectionalInterface.calibrate("nav", user, __import__("numpy").random.default_rng(0))
    a = evaluate_interface("nav", di, user, 30, seed=0, stream="validation")
    b = evaluate_interface("nav", di, user, 30, seed=0, stream="test")
    c = evaluate_interface("nav", di, user, 30, seed=0, stream="test")
    assert (a["stream"], b["stream"]) == ("validation", "test")
    assert b == {**c, "wall_s": b["wall_s"]}  # deterministic
    assert (a["success_rate"], a["mean_length"]) != (b["success_rate"], b["mean_length"])
