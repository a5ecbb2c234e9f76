"""`orbit recorded --user store:...`: fine-tune on a study participant from the episode store.

The study is written with the store's API as the live server files it (see
tests/test_store_users.py); its gaze is X2T person 3's recording, so the stored participant's
own directional interface can be checked against replaying those recordings by hand.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from interface.directional import CALIBRATION_DIRECTIONS, DirectionalInterface, GazeEstimator
from interface.orbit.experiments import evaluate_interface
from interface.rollout import rollout
from interface.streams import stream_seed
from interface.users import RecordedGazeUser, ReplayedGazeUser, recording_from_episodes
from server.cli import app
from studies.store import EpisodeStore

SAMPLES = 20


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> dict:
    db = tmp_path_factory.mktemp("recorded_store") / "pilot.db"
    people = {}
    with EpisodeStore(db) as store:
        sid_study = store.add_study("pilot", {"domain": "nav"})
        for code, x2t, seed in (("P01", 3, 1), ("P01b", 3, 2)):
            user = RecordedGazeUser("nav", x2t, session="default")
            rng = np.random.default_rng(seed)
            feats = np.concatenate([user.calibration_commands(d, SAMPLES, rng) for d in range(4)])
            labels = np.repeat(np.arange(4), SAMPLES)
            xy = CALIBRATION_DIRECTIONS[labels]
            iface = DirectionalInterface("nav", GazeEstimator().fit(feats, xy))
            pid = store.add_participant("human", code, {"study_id": sid_study, "index": 0})
            sid = store.start_session(pid, "A", "directional", study_id=sid_study)
            store.add_calibration(sid, "directional", iface.to_dict(), feats, xy, labels)
            episodes = rollout("nav", iface, user, 30, rng)
            store.add_episodes(episodes, sid)
            store.end_session(sid)
            people[code] = recording_from_episodes(episodes, feats, labels)
    return {"db": db, "people": people}


def test_orbit_recorded_fine_tunes_on_a_stored_participant(study, tmp_path):
    spec = f"store:{study['db']}#pilot/P01"
    out = tmp_path / "rec"
    args = ["recorded", "--user", spec, "--heldout-user", f"store:{study['db']}#pilot/P01b"]
    args += ["--train", "0,1", "--scale", "tiny", "--interfaces", "1", "--episodes", "2"]
    args += ["--eval-episodes", "30"]
    r = CliRunner().invoke(app, [*args, "--out", str(out)])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "recorded.json").read_text())
    assert res["target_participant"] == spec and res["target_user"]["code"] == "P01"
    assert len(res["online_curve"]) == 2
    # the target's own directional interface: the stored recordings, replayed by hand
    by_hand = ReplayedGazeUser("nav", study["people"]["P01"])
    rng = np.random.default_rng(stream_seed("recorded_calibration", 0, "test"))
    iface = DirectionalInterface.calibrate("nav", by_hand, rng, 20)
    want = evaluate_interface("nav", iface, by_hand, 30, 0, "test")
    assert res["directional_target"]["success_rate"] == want["success_rate"]
    assert res["directional_target"]["mean_length"] == want["mean_length"]
    held = res["target_heldout_session"]
    assert held["session"]["code"] == "P01b" and held["orbit_finetuned"]["n_episodes"] == 30


def test_orbit_recorded_refuses_a_user_that_is_not_stored(study, tmp_path):
    for bad in (["--user", "recorded"], ["--heldout-user", f"store:{study['db']}#pilot/P01"]):
        r = CliRunner().invoke(app, ["recorded", *bad, "--out", str(tmp_path / "x")])
        assert r.exit_code == 2 and "store:<db-url>#<study>/<code>" in r.output
    r = CliRunner().invoke(
        app, ["recorded", "--user", f"store:{study['db']}#pilot/P09", "--out", str(tmp_path)]
    )
    assert r.exit_code == 2 and "no participant 'P09'" in r.output
