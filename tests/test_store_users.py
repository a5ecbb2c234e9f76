"""A study participant from the episode store replayed as a recorded-gaze user (`--user store:`).

The study is written here with the store's API, the way the live server files it: a
human participant per code, one session per phase, a calibration with 0..3 direction
labels, complete episodes. Its commands are real X2T recordings (P3 and P6) played by
`RecordedGazeUser`, so the replay can be checked against the recordings themselves.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from interface.directional import CALIBRATION_DIRECTIONS, DirectionalInterface, GazeEstimator
from interface.rollout import evaluate, rollout
from interface.streams import directional_evaluation_seeds
from interface.users import (
    RecordedGazeUser,
    ReplayedGazeUser,
    recording_from_episodes,
)
from interface.users.recorded import load_participant
from server.cli import app
from studies.store import EpisodeStore
from studies.store.replay import display_spec, parse_store_user, store_user

SAMPLES = 20


def _record(
    store: EpisodeStore, study_id: int, code: str, x2t: int, seed: int, episodes: int = 40
) -> dict:
    """One participant: calibrate on X2T person `x2t`, then `episodes` directional episodes."""
    user = RecordedGazeUser("nav", x2t, session="default")
    rng = np.random.default_rng(seed)
    feats, labels = [], []
    for d in range(len(CALIBRATION_DIRECTIONS)):
        feats.append(user.calibration_commands(d, SAMPLES, rng))
        labels.append(np.full(SAMPLES, d, np.int64))
    feats, labels = np.concatenate(feats), np.concatenate(labels)
    iface = DirectionalInterface("nav", GazeEstimator().fit(feats, CALIBRATION_DIRECTIONS[labels]))
    pid = store.add_participant("human", code, {"study_id": study_id, "index": 0})
    sid = store.start_session(pid, "A", "directional", study_id=study_id)
    store.add_calibration(
        sid, "directional", iface.to_dict(), feats, CALIBRATION_DIRECTIONS[labels], labels
    )
    recorded = rollout("nav", iface, user, episodes, rng)
    store.add_episodes(recorded, sid)
    store.end_session(sid)
    return {"episodes": recorded, "features": feats, "labels": labels, "x2t": x2t}


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> dict:
    db = tmp_path_factory.mktemp("store_users") / "pilot.db"
    with EpisodeStore(db) as store:
        pilot = store.add_study("pilot", {"domain": "nav"})
        people = {
            "P01": _record(store, pilot, "P01", 3, 1),
            "P02": _record(store, pilot, "P02", 6, 2),
        }
        other = store.add_study("other", {"domain": "nav"})
        _record(store, other, "P01", 5, 3)  # codes repeat across studies
    return {"db": db, "people": people}


def _by_hand(recorded: dict, seeds: list[int], episodes: int) -> list[dict]:
    """The recordings as the test wrote them, replayed with `orbit evaluate`'s seeding (its
    default test stream)."""
    rec = recording_from_episodes(recorded["episodes"], recorded["features"], recorded["labels"])
    user = ReplayedGazeUser("nav", rec)
    out = []
    for seed in seeds:
        calib_ss, rollout_ss = directional_evaluation_seeds(seed, "test")
        iface = DirectionalInterface.calibrate("nav", user, np.random.default_rng(calib_ss), 20)
        out.append(evaluate("nav", iface, user, episodes, np.random.default_rng(rollout_ss)))
    return out


def test_orbit_evaluate_on_a_stored_participant_matches_replaying_by_hand(study):
    spec = f"store:{study['db']}#pilot/P01"
    r = CliRunner().invoke(
        app,
        ["evaluate", "--interface", "directional", "--user", spec, "--episodes", "100"]
        + ["--seed", "0", "--seed", "1", "--json"],
    )
    assert r.exit_code == 0, r.output
    res = json.loads(r.output)
    assert res["samples_per_direction"] == 20  # people calibrate on 20, as with recorded users
    expected = _by_hand(study["people"]["P01"], [0, 1], 100)
    for got, want in zip(res["per_seed"], expected, strict=True):
        assert got["success_rate"] == want["success_rate"]
        assert got["mean_length"] == want["mean_length"]
        assert got["user"]["code"] == "P01" and got["user"]["study"] == "pilot"
    # P3 decodes well and P6 poorly (results/directional): the replay keeps who is who.
    other = CliRunner().invoke(
        app,
        ["evaluate", "--user", f"store:{study['db']}#pilot/P02", "--episodes", "100", "--json"],
    )
    assert other.exit_code == 0, other.output
    assert json.loads(other.output)["success_rate"] < res["success_rate"]


def test_the_replay_plays_the_stored_commands_filed_under_their_intended_target(study):
    user = store_user(f"store:{study['db']}#pilot/P01", "nav")
    rec = user.recording
    x2t = load_participant(RecordedGazeUser("nav", 3).root, 3, "default")
    # Each replayed group is the start of one recorded X2T group for the same target: the
    # store kept the commands exactly and the intent filed them where P3 was looking.
    for group, length, k in zip(rec.groups, rec.lengths, rec.targets, strict=True):
        same_target = x2t["obses"][x2t["targets"] == k][:, :length]
        assert np.any(np.all(same_target == group[:length], axis=(1, 2)))
    stored = study["people"]["P01"]
    assert rec.lengths.sum() == sum(e.length for e in stored["episodes"])
    assert np.array_equal(rec.calibration, stored["features"])
    assert np.array_equal(rec.calibration_targets, 2 * stored["labels"])
    # Only this study's P01 (the other study's P01 replays P5, P02 replays P6).
    assert rec.source["episodes"] == 40 and rec.source["study"] == "pilot"


def test_stored_users_fail_clearly_on_bad_references(study, tmp_path: Path):
    with pytest.raises(ValueError, match="store:<db-url>#<study>/<code>"):
        parse_store_user(f"store:{study['db']}#pilot")
    ref = parse_store_user("store:postgresql://u:secret@host/db#pilot/study/P01")
    assert (ref.url, ref.study, ref.code) == ("postgresql://u:secret@host/db", "pilot/study", "P01")
    assert "secret" not in display_spec("store:postgresql://u:secret@host/db#pilot/P01")
    runner = CliRunner()
    for spec, message in (
        (f"store:{study['db']}#pilot/P09", "participants: P01, P02"),
        (f"store:{study['db']}#nope/P01", "no study 'nope'"),
        (f"store:{tmp_path / 'missing.db'}#pilot/P01", "no episode store"),
    ):
        r = runner.invoke(app, ["evaluate", "--user", spec, "--episodes", "5"])
        assert r.exit_code == 2 and message in r.output, r.output
    assert not (tmp_path / "missing.db").exists()


def test_orbit_finetune_with_a_stored_participant(study, tmp_path: Path):
    runner = CliRunner()
    ckpt = tmp_path / "orbit.pt"
    db = str(study["db"])
    r = runner.invoke(
        app, ["pretrain", "--db", db, "--out", str(ckpt), "--scale", "tiny", "--json"]
    )
    assert r.exit_code == 0, r.output
    out = tmp_path / "ft.json"
    r = runner.invoke(
        app,
        ["finetune", "--ckpt", str(ckpt), "--db", db, "--episodes", "2", "--out", str(out)]
        + ["--user", f"store:{db}#pilot/P02"],
    )
    assert r.exit_code == 0, r.output
    res = json.loads(out.read_text())
    assert res["user"]["code"] == "P02" and len(res["curve"]) == 2


def test_a_stored_participant_replays_the_same_from_sqlite_and_postgresql(store, store_url):
    """The reference is a URL on either backend (PostgreSQL: a private schema in its query)."""
    pilot = store.add_study("pilot", {"domain": "nav"})
    recorded = _record(store, pilot, "P01", 3, 4, episodes=10)
    r = CliRunner().invoke(
        app,
        ["evaluate", "--user", f"store:{store_url}#pilot/P01", "--episodes", "50", "--json"],
    )
    assert r.exit_code == 0, r.output
    got = json.loads(r.output)["per_seed"][0]
    want = _by_hand(recorded, [0], 50)[0]
    assert (got["success_rate"], got["mean_length"]) == (want["success_rate"], want["mean_length"])
