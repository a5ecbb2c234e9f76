"""Episode store, the records around the episodes: `get_or_add_participant`, `add_study`,
`start_session` and `end_session`. Each is checked for the values read back, what a repeated call
does (get_or_add and end_session are idempotent), and the error on an unknown id (nothing
written). These had no test in tests/test_store.py (results/mutation/README.md: their mutants
survived). Every test runs on SQLite and (when reachable) PostgreSQL."""

from __future__ import annotations

from datetime import datetime

import numpy as np
import pytest
import sqlalchemy as sa

from studies.store import EpisodeStore, StoreError
from studies.store.listing import find_study, list_participants, list_sessions, list_studies


def _rows(store: EpisodeStore, table: str) -> int:
    with store.engine.connect() as conn:
        return int(conn.execute(sa.text(f"select count(*) from {table}")).scalar_one())


# ------------------------------------------------------------------ get_or_add_participant


def test_get_or_add_participant_creates_once_and_then_returns_the_same_id(store):
    pid = store.get_or_add_participant("recorded", "x2t-P3", meta={"x2t_participant": 3})
    again = store.get_or_add_participant("recorded", "x2t-P3", meta={"x2t_participant": 99})
    assert again == pid
    assert _rows(store, "participants") == 1
    (row,) = list_participants(store)
    # the first call's values; the second call's meta is not written anywhere
    assert (row["id"], row["kind"], row["label"], row["meta"]) == (
        pid,
        "recorded",
        "x2t-P3",
        {"x2t_participant": 3},
    )
    assert row["created_at"] is not None


def test_get_or_add_participant_keys_on_kind_and_label_together(store):
    a = store.get_or_add_participant("recorded", "P1")
    b = store.get_or_add_participant("recorded", "P2")  # same kind, other label
    c = store.get_or_add_participant("simulated", "P1")  # same label, other kind
    assert len({a, b, c}) == 3
    assert store.get_or_add_participant("recorded", "P2") == b
    assert store.get_or_add_participant("simulated", "P1") == c
    assert store.get_or_add_participant("recorded", "P1") == a
    got = {(r["kind"], r["label"]): r["id"] for r in list_participants(store)}
    assert got == {("recorded", "P1"): a, ("recorded", "P2"): b, ("simulated", "P1"): c}


def test_get_or_add_participant_returns_the_oldest_of_duplicates(store):
    # add_participant does not deduplicate; get_or_add must pick one row, always the same one
    first = store.add_participant("human", "P07")
    store.add_participant("human", "P07")
    assert store.get_or_add_participant("human", "P07") == first
    assert _rows(store, "participants") == 2


def test_get_or_add_participant_refuses_an_unknown_kind_and_writes_nothing(store):
    with pytest.raises(StoreError, match="participant kind 'robot'"):
        store.get_or_add_participant("robot", "R1")
    assert _rows(store, "participants") == 0


# ---------------------------------------------------------------------------------- add_study


def test_add_study_reads_back_name_protocol_and_creation_time(store):
    protocol = {
        "domain": "nav",
        "phases": [{"id": "A", "episodes": np.int64(100)}],  # numpy scalars stored as JSON
        "weights": np.array([0.5, 0.25]),
    }
    sid = store.add_study("pilot 2026", protocol)
    empty = store.add_study("no protocol")
    assert empty == sid + 1
    studies = list_studies(store)
    assert [(s["id"], s["name"]) for s in studies] == [(sid, "pilot 2026"), (empty, "no protocol")]
    assert studies[0]["protocol"] == {
        "domain": "nav",
        "phases": [{"id": "A", "episodes": 100}],
        "weights": [0.5, 0.25],
    }
    assert studies[1]["protocol"] == {}
    for s in studies:
        assert datetime.fromisoformat(s["created_at"]) is not None


def test_add_study_of_a_name_already_used_is_a_new_study(store):
    old = store.add_study("pilot", {"version": 1})
    new = store.add_study("pilot", {"version": 2})
    assert new != old
    assert find_study(store, "pilot")["id"] == new  # by name: the newest
    assert find_study(store, old)["protocol"] == {"version": 1}


def test_add_study_refuses_a_protocol_that_is_not_json_and_writes_nothing(store):
    with pytest.raises(StoreError, match="study protocol must be JSON-serialisable"):
        store.add_study("bad", {"x": float("nan")})
    with pytest.raises(StoreError, match="study protocol must be JSON-serialisable"):
        store.add_study("bad", {"x": object()})
    assert _rows(store, "studies") == 0


# ----------------------------------------------------------------- start_session, end_session


def test_start_session_reads_back_every_value(store):
    pid = store.add_participant("human", "P01")
    study = store.add_study("pilot")
    sid = store.start_session(pid, "B", "orbit", study_id=study, meta={"order": ["B", "A"]})
    bare = store.start_session(pid, "offline", "directional")
    got = store.get_session(sid)
    assert (
        got["participant_id"],
        got["study_id"],
        got["phase"],
        got["interface_kind"],
        got["meta"],
    ) == (pid, study, "B", "orbit", {"order": ["B", "A"]})
    assert got["ended_at"] is None and datetime.fromisoformat(got["started_at"])
    b = store.get_session(bare)
    assert (b["study_id"], b["phase"], b["interface_kind"], b["meta"]) == (
        None,
        "offline",
        "directional",
        {},
    )
    assert [s["id"] for s in list_sessions(store, study_id=study)] == [sid]


def test_start_session_refuses_unknown_participant_or_study_and_writes_nothing(store):
    pid = store.add_participant("human")
    with pytest.raises(StoreError, match="no participant with id 999"):
        store.start_session(999, "A", "directional")
    with pytest.raises(StoreError, match="no study with id 999"):
        store.start_session(pid, "A", "directional", study_id=999)
    assert _rows(store, "sessions") == 0


def test_end_session_sets_the_end_time_of_that_session_only(store):
    pid = store.add_participant("human")
    sid = store.start_session(pid, "A", "directional")
    other = store.start_session(pid, "B", "orbit")
    store.end_session(sid)
    ended = store.get_session(sid)
    assert ended["ended_at"] is not None
    assert datetime.fromisoformat(ended["ended_at"]) >= datetime.fromisoformat(ended["started_at"])
    assert store.get_session(other)["ended_at"] is None
    # the other values are untouched
    assert (ended["phase"], ended["interface_kind"], ended["participant_id"]) == (
        "A",
        "directional",
        pid,
    )


def test_end_session_twice_keeps_the_first_end_time(store):
    sid = store.start_session(store.add_participant("human"), "A", "directional")
    store.end_session(sid)
    first = store.get_session(sid)
    store.end_session(sid)  # e.g. a resumed collection ending it again: no error, no change
    assert store.get_session(sid) == first


def test_end_session_refuses_an_unknown_id_and_changes_nothing(store):
    sid = store.start_session(store.add_participant("human"), "A", "directional")
    with pytest.raises(StoreError, match=f"no session with id {sid + 1}"):
        store.end_session(sid + 1)
    assert store.get_session(sid)["ended_at"] is None
    with pytest.raises(StoreError, match=f"no session with id {sid + 1}"):
        store.get_session(sid + 1)
