"""The study export gives back exactly the values stored: every step's state, next state,
command, action and reward in steps.csv (each float32 read back bit for bit) and in
episodes.npz, and the episode rows in episodes.csv. Real store (SQLite file and, when
reachable, PostgreSQL) and the real StudyRecords the server uses."""

from __future__ import annotations

import csv
import io
import json
import zipfile
from types import SimpleNamespace

import numpy as np
import pytest

from interface.dataset import Episode, TrajectoryDataset
from server.live.records import StudyRecords
from server.routers.export import export_study_zip
from studies.protocol import parse_protocol
from studies.store import EpisodeStore

CD = 6
PROTOCOL = {
    "name": "export_values",
    "domain": "nav",
    "seed": 3,
    "max_steps": 12,
    "phases": [{"id": "A", "interface": "directional", "episodes": 2, "survey": False}],
}


def _episode(rng: np.random.Generator, n: int, success: bool) -> Episode:
    """Values that 7 significant digits do not round-trip (random float32 of all magnitudes)."""
    s = (rng.normal(size=(n, 2)) * 10.0 ** rng.integers(-6, 6, (n, 2))).astype(np.float32)
    ns = (rng.normal(size=(n, 2)) * 10.0 ** rng.integers(-6, 6, (n, 2))).astype(np.float32)
    x = rng.normal(size=(n, CD)).astype(np.float32)
    x[0, :3] = [-0.0, np.finfo(np.float32).tiny, np.finfo(np.float32).max]
    r = rng.normal(size=n).astype(np.float32)
    return Episode(
        domain="nav",
        goal=int(rng.integers(4)),
        states=s,
        next_states=ns,
        commands=x,
        actions=rng.integers(0, 4, n),
        rewards=r,
        success=success,
        meta={},
    )


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, np.float32).view(np.uint32)


@pytest.fixture
def exported(store_url):
    store = EpisodeStore(store_url)
    records = StudyRecords(store)
    study = records.create_study("export_values", parse_protocol(PROTOCOL))
    ref, _ = records.register_participant(study, "P01", records.study_protocol(study))
    sid = store.start_session(ref.participant_id, "A", "directional", study_id=study)
    rng = np.random.default_rng(7)
    episodes = [_episode(rng, 9, True), _episode(rng, 4, False), _episode(rng, 6, False)]
    ids = [
        store.add_episode(episodes[0], sid),
        store.add_episode(episodes[1], sid, status="aborted"),
        store.add_episode(episodes[2], sid),
    ]
    data = export_study_zip(SimpleNamespace(records=records, store=store), study)
    store.close()
    return zipfile.ZipFile(io.BytesIO(data)), episodes, ids, sid


def test_steps_csv_round_trips_every_value_bit_for_bit(exported):
    z, episodes, ids, _ = exported
    rows = list(csv.reader(io.StringIO(z.read("steps.csv").decode())))
    header, rows = rows[0], rows[1:]
    assert header[:8] == [
        "episode_id",
        "t",
        "state_0",
        "state_1",
        "next_state_0",
        "next_state_1",
    ] + [
        "action",
        "reward",
    ]
    assert header[8:] == [f"x{i}" for i in range(CD)]
    assert len(rows) == sum(e.length for e in episodes)
    by_ep = {eid: [r for r in rows if int(r[0]) == eid] for eid in ids}
    for eid, ep in zip(ids, episodes, strict=True):
        got = by_ep[eid]
        assert [int(r[1]) for r in got] == list(range(ep.length))
        f32 = np.array([[np.float32(v) for v in r[2:6] + [r[7]] + r[8:]] for r in got])
        assert np.array_equal(bits(f32[:, 0:2]), bits(ep.states)), "state columns"
        assert np.array_equal(bits(f32[:, 2:4]), bits(ep.next_states)), "next-state columns"
        assert np.array_equal(bits(f32[:, 4]), bits(ep.rewards)), "reward column"
        assert np.array_equal(bits(f32[:, 5:]), bits(ep.commands)), "command columns"
        assert [int(r[6]) for r in got] == ep.actions.tolist()


def test_episodes_npz_and_csv_match_the_store(exported):
    z, episodes, ids, sid = exported
    npz = TrajectoryDataset.load_npz(io.BytesIO(z.read("episodes.npz")))
    want = TrajectoryDataset.from_episodes([episodes[0], episodes[2]])  # complete ones only
    for name in ("states", "next_states", "commands", "rewards"):
        assert np.array_equal(bits(getattr(npz, name)), bits(getattr(want, name))), name
    for name in ("actions", "lengths", "goals", "success"):
        assert np.array_equal(getattr(npz, name), getattr(want, name)), name
    eps = list(csv.DictReader(io.StringIO(z.read("episodes.csv").decode())))
    assert [int(e["episode_id"]) for e in eps] == ids
    assert [e["status"] for e in eps] == ["complete", "aborted", "complete"]
    assert [int(e["length"]) for e in eps] == [e.length for e in episodes]
    assert [int(e["success"]) for e in eps] == [1, 0, 0]
    assert [int(e["goal"]) for e in eps] == [e.goal for e in episodes]
    assert {int(e["session_id"]) for e in eps} == {sid}
    summary = json.loads(z.read("study.json"))
    assert summary["counts"] == {
        "episodes": 3,
        "complete": 2,
        "steps": sum(e.length for e in episodes),
        "survey_answers": 0,
    }
