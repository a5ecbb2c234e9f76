"""`orbit simulate-study` follows the project's conventions: the study's draws (calibrations,
episodes, fine-tuning) come from the chosen stream of interface/streams.py while the offline
(training) data do not depend on it, and the ORBIT preset is the one asked for."""

from __future__ import annotations

import numpy as np
import pytest

SMALL = dict(
    participants=1,
    include_offline_user=False,
    episodes_a=3,
    episodes_b=1,
    offline_sessions=1,
    offline_episodes=5,
    orbit_scale="tiny",
    seed=5,
    orbit_overrides=dict(
        encoder_steps=10,
        value_steps=10,
        policy_steps=10,
        finetune_n=1,
        finetune_m=1,
        finetune_pool=4,
    ),
)


def _run(path, **changes) -> dict:
    from studies.simulate import SimulationConfig, simulate_study

    return simulate_study(
        f"sqlite:///{path}", SimulationConfig(**{**SMALL, **changes}), log=lambda _m: None
    )


def _phase(store, phase: str):
    return store.load_dataset("nav", phases=[phase])


def test_the_stream_changes_the_study_draws_but_not_the_offline_data(tmp_path):
    from studies.store import EpisodeStore
    from studies.store.listing import list_sessions

    runs = {s: _run(tmp_path / f"{s}.db", stream=s) for s in ("test", "validation")}
    assert {s: r["orbit_config"]["extra"]["preset"] for s, r in runs.items()} == {
        "test": "tuned",
        "validation": "tuned",
    }
    with (
        EpisodeStore(tmp_path / "test.db") as t,
        EpisodeStore(tmp_path / "validation.db") as v,
    ):
        off_t, off_v = _phase(t, "offline"), _phase(v, "offline")
        np.testing.assert_array_equal(off_t.commands, off_v.commands)
        np.testing.assert_array_equal(off_t.actions, off_v.actions)
        assert _phase(t, "A").n_episodes == _phase(v, "A").n_episodes == SMALL["episodes_a"]
        # the study's calibration drew other gaze samples; the offline sessions' did not
        feats = {}
        for name, store in (("test", t), ("validation", v)):
            for s in list_sessions(store):
                feats[name, s["phase"]] = [c.features for c in store.calibrations(s["id"])]
        np.testing.assert_array_equal(
            feats["test", "offline"][0], feats["validation", "offline"][0]
        )
        first = next(p for p in ("A", "B") if feats["test", p])  # the counterbalanced order
        assert feats["test", first][0].shape == feats["validation", first][0].shape == (80, 128)
        assert not np.array_equal(feats["test", first][0], feats["validation", first][0])


def test_the_preset_reaches_pretraining(tmp_path):
    summary = _run(tmp_path / "paper.db", orbit_preset="paper")
    cfg = summary["orbit_config"]
    assert cfg["extra"]["preset"] == "paper"
    assert cfg["beta4"] == 1.0 and cfg["rpe_weighting"] == "thirds"  # the appendix's values


def test_an_unknown_stream_is_refused():
    from studies.simulate import SimulationConfig

    with pytest.raises(ValueError, match="stream must be one of"):
        SimulationConfig(stream="train")
