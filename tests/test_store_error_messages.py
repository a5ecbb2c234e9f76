"""Episode store, the write path's refusals: each bad call raises StoreError with a message that
names what was wrong (the argument, the bad value or shape, the episode or session), and writes
nothing. The store's mutants that replaced a message by None survived every other test
(results/mutation/README.md): those tests only check that StoreError is raised. Every test runs
on SQLite and (when reachable) PostgreSQL."""

from __future__ import annotations

import numpy as np
import pytest
import sqlalchemy as sa

from interface.dataset import Episode
from studies.store import EpisodeStore, StoreError

SD, CD = 2, 3
TABLES = (
    "participants",
    "sessions",
    "calibrations",
    "calibration_samples",
    "episodes",
    "steps",
    "survey_responses",
)


def _counts(store: EpisodeStore) -> dict[str, int]:
    with store.engine.connect() as conn:
        return {
            t: int(conn.execute(sa.text(f"select count(*) from {t}")).scalar_one()) for t in TABLES
        }


def _steps(n: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(n)
    return (
        rng.normal(size=(n, SD)).astype(np.float32),
        rng.normal(size=(n, SD)).astype(np.float32),
        rng.normal(size=(n, CD)).astype(np.float32),
        rng.integers(0, 4, n),
        rng.normal(size=n).astype(np.float32),
    )


def _refused(store: EpisodeStore, call, *fragments: str) -> str:
    """Run `call`, expect StoreError, check every fragment is in its message and no row was
    written; return the message."""
    before = _counts(store)
    with pytest.raises(StoreError) as err:
        call()
    msg = str(err.value)
    for f in fragments:
        assert f in msg, f"{f!r} not in {msg!r}"
    assert _counts(store) == before
    return msg


@pytest.fixture
def sid(store: EpisodeStore) -> int:
    return store.start_session(store.add_participant("simulated", "sim"), "B", "orbit")


def test_participant_kind_and_unknown_ids(store, sid):
    _refused(store, lambda: store.add_participant("robot"), "'robot'", "participant kind")
    _refused(store, lambda: store.start_session(999, "B", "orbit"), "participant", "999")
    _refused(store, lambda: store.start_session(1, "B", "orbit", study_id=77), "study", "77")
    _refused(store, lambda: store.end_session(555), "session", "555")
    _refused(store, lambda: store.open_episode(444, "nav", 0, SD, CD), "session", "444")
    ep = Episode("nav", 0, *_steps(2), success=True, meta={})
    _refused(store, lambda: store.add_episode(ep, 333), "session", "333")


def test_calibration_refusals_name_the_bad_array(store, sid):
    feats = np.zeros((3, 4), np.float32)
    _refused(
        store,
        lambda: store.add_calibration(sid, "gaze", {}, np.zeros((0, 4)), target_labels=[]),
        "features",
        "(0, 4)",
    )
    _refused(
        store,
        lambda: store.add_calibration(sid, "gaze", {}, feats, targets_xy=np.zeros((2, 2))),
        "targets_xy",
        "(2, 2)",
        "(3, 2)",
    )
    _refused(
        store,
        lambda: store.add_calibration(sid, "gaze", {}, feats),
        "targets_xy",
        "target_labels",
    )
    _refused(
        store,
        lambda: store.add_calibration(sid, "gaze", {}, feats, target_labels=[0.5, 1, 2]),
        "target_labels",
        "integers",
    )
    _refused(
        store,
        lambda: store.add_calibration(sid, "gaze", {}, feats, target_labels=[0, 1]),
        "target_labels",
        "(2,)",
        "(3,)",
    )


def test_episode_refusals_name_the_status_or_the_array(store, sid):
    ep = Episode("nav", 0, *_steps(2), success=True, meta={})
    _refused(store, lambda: store.add_episode(ep, sid, status="open"), "'open'", "add_episode")
    s, ns, c, a, r = _steps(2)
    flat = Episode("nav", 0, s[:, 0], ns, c, a, r, success=True, meta={})
    _refused(store, lambda: store.add_episode(flat, sid), "2-D", "(2,)")
    wide = Episode("nav", 0, s, np.ones((2, 3), np.float32), c, a, r, success=True, meta={})
    _refused(store, lambda: store.add_episode(wide, sid), "next_states", "(2, 3)", "(2, 2)")


def test_open_episode_refusals_name_the_episode_and_its_state(store, sid):
    eid = store.open_episode(sid, "nav", 0, SD, CD)
    store.append_steps(eid, 0, *_steps(2))
    _refused(store, lambda: store.append_steps(eid, 1, *_steps(2)), f"episode {eid}", "1..2")
    _refused(store, lambda: store.append_steps(eid + 50, 2, *_steps(1)), f"{eid + 50}")
    _refused(store, lambda: store.end_episode(eid, "open", True), "'open'", "end_episode")
    s, ns, c, a, r = _steps(1)
    _refused(store, lambda: store.append_steps(eid, 2, s, ns, c[:, :2], a, r), "commands")
    wide = np.ones((1, SD + 1), np.float32)
    _refused(store, lambda: store.append_steps(eid, 2, wide, ns, c, a, r), "states has shape")
    gap = store.open_episode(sid, "nav", 0, SD, CD)
    store.append_steps(gap, 1, *_steps(1))  # t = 1 without t = 0
    _refused(store, lambda: store.finish_episode(gap, True), f"episode {gap}", "missing")
    assert store.finish_episode(eid, True) == 2
    _refused(store, lambda: store.append_steps(eid, 2, *_steps(1)), "complete", "not open")
    _refused(store, lambda: store.abort_episode(eid), f"episode {eid}", "complete", "not open")
    _refused(store, lambda: store.finish_episode(eid + 50, True), f"{eid + 50}")


def test_survey_refusals_name_the_item(store, sid):
    _refused(store, lambda: store.add_survey_response(sid, "q1"), "'q1'", "value or a text")
    _refused(
        store, lambda: store.add_survey_response(sid, "q2", float("nan")), "'q2'", "finite", "nan"
    )
    _refused(store, lambda: store.add_survey_response(222, "q3", 1.0), "session", "222")
