"""The study export, the parts the export mutants (results/mutation/README.md) showed no test
looked at: only the study's own episodes (not another study's in the same database), its survey
answers and calibrations, a study of one one-step episode, an empty study's files, and the
child process's error and timeout. Real store (SQLite and, when reachable, PostgreSQL) and the
real StudyRecords the server uses."""

from __future__ import annotations

import csv
import io
import json
import re
import subprocess
import zipfile
from types import SimpleNamespace

import numpy as np
import pytest

from interface.dataset import Episode, TrajectoryDataset
from server.live.records import StudyRecords
from server.routers.export import export_in_child, export_study_zip
from studies.protocol import parse_protocol
from studies.store import EpisodeStore

CD = 5


def _protocol(name: str) -> dict:
    return {
        "name": name,
        "domain": "nav",
        "max_steps": 12,
        "phases": [{"id": "A", "interface": "directional", "episodes": 2}],
    }


def _episode(rng: np.random.Generator, n: int) -> Episode:
    return Episode(
        domain="nav",
        goal=int(rng.integers(4)),
        states=rng.normal(size=(n, 2)).astype(np.float32),
        next_states=rng.normal(size=(n, 2)).astype(np.float32),
        commands=rng.normal(size=(n, CD)).astype(np.float32),
        actions=rng.integers(0, 4, n),
        rewards=rng.normal(size=n).astype(np.float32),
        success=bool(n % 2),
        meta={},
    )


def _study(records: StudyRecords, name: str, code: str) -> tuple[int, int]:
    """A study with one registered participant and one phase-A session: (study id, session id)."""
    study = records.create_study(name, parse_protocol(_protocol(name)))
    ref, _ = records.register_participant(study, code, records.study_protocol(study))
    sid = records.store.start_session(ref.participant_id, "A", "directional", study_id=study)
    return study, sid


def _export(store: EpisodeStore, records: StudyRecords, study: int) -> zipfile.ZipFile:
    data = export_study_zip(SimpleNamespace(records=records, store=store), study)
    return zipfile.ZipFile(io.BytesIO(data))


def _rows(z: zipfile.ZipFile, name: str) -> list[dict]:
    return list(csv.DictReader(io.StringIO(z.read(name).decode())))


@pytest.fixture
def two_studies(store_url):
    """Study "mine" (3 episodes, 2 calibrations, 3 survey answers) and study "other" (2 episodes,
    its own survey answer and calibration) in one database."""
    store = EpisodeStore(store_url)
    records = StudyRecords(store)
    rng = np.random.default_rng(16)
    mine, sid = _study(records, "mine", "P01")
    other, osid = _study(records, "other", "Q01")
    ids = [store.add_episode(_episode(rng, n), sid) for n in (4, 1, 3)]
    for n in (2, 5):
        store.add_episode(_episode(rng, n), osid)
    feats = rng.normal(size=(8, CD)).astype(np.float32)
    xy = rng.normal(size=(8, 2))
    labels = np.arange(8) % 4
    cal_both = store.add_calibration(sid, "directional", {"w": 1}, feats, xy, labels)
    cal_labels = store.add_calibration(sid, "directional", {"w": 2}, feats[:4], None, labels[:4])
    store.add_calibration(osid, "directional", {}, feats, xy, labels)
    store.add_survey_response(sid, "I felt in control", value=6)
    store.add_survey_response(sid, "The system improved over time", value=2, text="slowly")
    store.add_survey_response(sid, "strategy", text="looked at the star")
    store.add_survey_response(osid, "I felt in control", value=1)
    z = _export(store, records, mine)
    yield SimpleNamespace(
        z=z,
        ids=ids,
        sid=sid,
        cal_both=cal_both,
        cal_labels=cal_labels,
        feats=feats,
        xy=xy,
        labels=labels,
    )
    store.close()


def test_the_export_holds_only_the_studys_own_episodes(two_studies):
    t = two_studies
    assert [int(r["episode_id"]) for r in _rows(t.z, "episodes.csv")] == t.ids
    steps = _rows(t.z, "steps.csv")
    assert sorted({int(r["episode_id"]) for r in steps}) == t.ids
    assert len(steps) == 4 + 1 + 3  # the one-step episode's row too
    assert [int(r["t"]) for r in steps if int(r["episode_id"]) == t.ids[1]] == [0]
    npz = TrajectoryDataset.load_npz(io.BytesIO(t.z.read("episodes.npz")))
    assert npz.lengths.tolist() == [4, 1, 3]


def test_the_export_holds_the_studys_survey_answers(two_studies):
    t = two_studies
    got = [
        (int(r["session_id"]), r["participant"], r["phase"], r["item"], r["value"], r["text"])
        for r in _rows(t.z, "surveys.csv")
    ]
    assert got == [
        (t.sid, "P01", "A", "I felt in control", "6.0", ""),
        (t.sid, "P01", "A", "The system improved over time", "2.0", "slowly"),
        (t.sid, "P01", "A", "strategy", "", "looked at the star"),
    ]
    assert all(r["created_at"] for r in _rows(t.z, "surveys.csv"))
    assert json.loads(t.z.read("study.json"))["counts"]["survey_answers"] == 3


def test_the_export_holds_the_studys_calibrations(two_studies):
    t = two_studies
    with np.load(io.BytesIO(t.z.read("calibrations.npz"))) as cal:
        assert sorted(cal.files) == sorted(
            [
                f"cal{t.cal_both}_features",
                f"cal{t.cal_both}_targets_xy",
                f"cal{t.cal_both}_labels",
                f"cal{t.cal_labels}_features",
                f"cal{t.cal_labels}_labels",  # labels only: no targets_xy array
            ]
        )
        np.testing.assert_array_equal(cal[f"cal{t.cal_both}_features"], t.feats)
        np.testing.assert_array_equal(cal[f"cal{t.cal_both}_targets_xy"], t.xy)
        np.testing.assert_array_equal(cal[f"cal{t.cal_both}_labels"], t.labels)
        np.testing.assert_array_equal(cal[f"cal{t.cal_labels}_features"], t.feats[:4])
        np.testing.assert_array_equal(cal[f"cal{t.cal_labels}_labels"], t.labels[:4])
    meta = json.loads(t.z.read("study.json"))["calibrations"]
    assert [
        (m["calibration_id"], m["session_id"], m["participant"], m["n_samples"]) for m in meta
    ] == [
        (t.cal_both, t.sid, "P01", 8),
        (t.cal_labels, t.sid, "P01", 4),
    ]
    assert all(m["created_at"] for m in meta)


def test_a_study_of_one_one_step_episode(store_url):
    with EpisodeStore(store_url) as store:
        records = StudyRecords(store)
        study, sid = _study(records, "single", "P01")
        ep = _episode(np.random.default_rng(1), 1)
        eid = store.add_episode(ep, sid)
        z = _export(store, records, study)
    (row,) = _rows(z, "episodes.csv")
    assert (int(row["episode_id"]), int(row["length"]), int(row["goal"])) == (eid, 1, ep.goal)
    (step,) = _rows(z, "steps.csv")
    assert (int(step["episode_id"]), int(step["t"]), int(step["action"])) == (eid, 0, ep.actions[0])
    assert np.float32(step["x0"]) == ep.commands[0, 0]


def test_an_empty_study_exports_every_file_with_its_headers(store_url):
    with EpisodeStore(store_url) as store:
        records = StudyRecords(store)
        study = records.create_study("empty", parse_protocol(_protocol("empty")))
        z = _export(store, records, study)
    header = next(csv.reader(io.StringIO(z.read("steps.csv").decode())))
    assert header == (
        ["episode_id", "t", "state_0", "state_1", "next_state_0", "next_state_1"]
        + ["action", "reward"]
        + [f"x{i}" for i in range(128)]
    )
    assert z.read("episodes.csv").decode().splitlines() == ["episode_id"]
    npz = TrajectoryDataset.load_npz(io.BytesIO(z.read("episodes.npz")))
    assert npz.n_episodes == 0 and npz.states.shape[-1] == 2 and npz.commands.shape[-1] == 128
    assert json.loads(z.read("study.json"))["counts"] == {
        "episodes": 0,
        "complete": 0,
        "steps": 0,
        "survey_answers": 0,
    }


# ------------------------------------------------------------------ the export's child process


def test_export_in_child_writes_the_same_archive(tmp_path):
    url = f"sqlite:///{tmp_path / 'child.db'}"
    with EpisodeStore(url) as store:
        records = StudyRecords(store)
        study, sid = _study(records, "child", "P01")
        store.add_episode(_episode(np.random.default_rng(2), 3), sid)
        want = _export(store, records, study)
    out = tmp_path / "export.zip"
    export_in_child(url, study, out)
    got = zipfile.ZipFile(out)
    assert sorted(got.namelist()) == sorted(want.namelist())
    for name in ("steps.csv", "episodes.csv", "surveys.csv"):
        assert got.read(name) == want.read(name), name


def test_export_in_child_reports_the_childs_last_error_line(tmp_path):
    url = f"sqlite:///{tmp_path / 'child.db'}"
    EpisodeStore(url).close()
    with pytest.raises(RuntimeError) as err:
        export_in_child(url, 999, tmp_path / "export.zip")
    message = str(err.value)
    # "export failed (<code>): <the last line the child wrote>", as text (not bytes)
    assert message.startswith("export failed (1): ")
    last = message.removeprefix("export failed (1): ")
    assert re.fullmatch(r"\w+Error: .+[^'\"]", last), last  # the exception line, as text


def test_export_in_child_gives_up_at_its_timeout(tmp_path):
    url = f"sqlite:///{tmp_path / 'child.db'}"
    EpisodeStore(url).close()
    with pytest.raises(subprocess.TimeoutExpired):
        export_in_child(url, 1, tmp_path / "export.zip", timeout_s=0.01)  # Python starts slower
