"""Episode store, the fields a mutation run (results/mutation/README.md) showed no test read back:
several steps appended in one call, the episode header's timestamps and interface version, the
keyword arguments of `add_episodes`, the abort reason and last reward of `end_episode`, and
the leases that let several live servers share one database (`open_episode(owner=...)`,
`heartbeat`, `abort_open_episodes`). Every test runs on SQLite and (when reachable)
PostgreSQL."""

from __future__ import annotations

from datetime import datetime, timezone

import numpy as np
import pytest
import sqlalchemy as sa

from interface.dataset import Episode
from studies.store import EpisodeStore, StoreError

SD, CD = 2, 6


@pytest.fixture
def sid(store: EpisodeStore) -> int:
    return store.start_session(store.add_participant("simulated", "sim"), "B", "orbit")


def _steps(seed: int, n: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    return (
        rng.normal(size=(n, SD)).astype(np.float32),
        rng.normal(size=(n, SD)).astype(np.float32),
        rng.normal(size=(n, CD)).astype(np.float32),
        rng.integers(0, 4, n),
        rng.normal(size=n).astype(np.float32),
    )


def _episode(seed: int, n: int = 4, **meta) -> Episode:
    s, ns, c, a, r = _steps(seed, n)
    return Episode("nav", 1, s, ns, c, a, r, success=True, meta=meta)


def _assert_steps(ep: Episode, want: tuple[np.ndarray, ...]) -> None:
    s, ns, c, a, r = want
    np.testing.assert_array_equal(ep.states, s)
    np.testing.assert_array_equal(ep.next_states, ns)
    np.testing.assert_array_equal(ep.commands, c)
    np.testing.assert_array_equal(ep.actions, a)
    np.testing.assert_array_equal(ep.rewards, r)


# ------------------------------------------------------------------------- steps in one call


def test_several_steps_appended_in_one_call_read_back_exactly(store, sid):
    eid = store.open_episode(sid, "nav", 1, SD, CD)
    first, second = _steps(1, 5), _steps(2, 3)
    store.append_steps(eid, 0, *first)  # five rows from one call: each row its own slice
    store.append_steps(eid, 5, *second)
    assert store.finish_episode(eid, success=True) == 8
    ep = store.get_episode(eid)
    _assert_steps(ep, tuple(np.concatenate([x, y]) for x, y in zip(first, second, strict=True)))


def test_each_step_row_holds_its_own_step(store, sid):
    # The episode loaders join a whole episode's rows, so rows cut at the wrong offsets but
    # tiling the same bytes would still read back right; one row, read by SQL, would not.
    eid = store.open_episode(sid, "nav", 1, SD, CD)
    s, ns, c, a, r = _steps(3, 4)
    store.append_steps(eid, 0, s, ns, c, a, r)
    with store.engine.connect() as conn:
        rows = (
            conn.execute(
                sa.text(
                    "select t, state, next_state, command, action, reward from steps "
                    "where episode_id = :e order by t"
                ),
                {"e": eid},
            )
            .mappings()
            .all()
        )  # mappings: Row.t is SQLAlchemy's tuple accessor, not the column
    assert [row["t"] for row in rows] == [0, 1, 2, 3]
    for t, row in enumerate(rows):
        np.testing.assert_array_equal(np.frombuffer(row["state"], np.float32), s[t])
        np.testing.assert_array_equal(np.frombuffer(row["next_state"], np.float32), ns[t])
        np.testing.assert_array_equal(np.frombuffer(row["command"], np.float32), c[t])
        assert (row["action"], np.float32(row["reward"])) == (a[t], r[t])


def test_overlapping_steps_are_refused_with_the_range_they_cover(store, sid):
    eid = store.open_episode(sid, "nav", 1, SD, CD)
    store.append_steps(eid, 0, *_steps(1, 3))
    with pytest.raises(StoreError, match=rf"episode {eid}: steps 2\.\.4 overlap"):
        store.append_steps(eid, 2, *_steps(2, 3))
    assert len(store.get_episode(eid).actions) == 3


# --------------------------------------------------------------------------- episode headers


def test_add_episode_takes_times_and_version_from_the_meta_and_arguments_win(store, sid):
    t0 = datetime(2026, 1, 2, 3, 4, 5, tzinfo=timezone.utc)
    from_meta = store.add_episode(
        _episode(
            1,
            started_at=t0.isoformat(),
            ended_at=t0.timestamp() + 30.0,
            interface_version="v-meta",
            note="kept",
        ),
        sid,
    )
    m = store.get_episode(from_meta).meta
    assert datetime.fromisoformat(m["started_at"]) == t0
    assert datetime.fromisoformat(m["ended_at"]) == datetime(
        2026, 1, 2, 3, 4, 35, tzinfo=timezone.utc
    )
    assert (m["interface_version"], m["interface_kind"], m["note"]) == ("v-meta", "orbit", "kept")

    t1 = datetime(2026, 5, 6, 7, 8, 9, tzinfo=timezone.utc)
    from_args = store.add_episode(
        _episode(2, started_at="2020-01-01T00:00:00+00:00", interface_version="v-meta"),
        sid,
        started_at=t1,
        ended_at=t1,
        interface_version="v-arg",
        interface_kind="directional",
    )
    m = store.get_episode(from_args).meta
    assert datetime.fromisoformat(m["started_at"]) == t1
    assert datetime.fromisoformat(m["ended_at"]) == t1
    assert (m["interface_version"], m["interface_kind"]) == ("v-arg", "directional")

    bare = store.get_episode(store.add_episode(_episode(3), sid)).meta
    assert bare["interface_version"] == ""  # no version given: empty, not "None"


def test_add_episodes_passes_its_keyword_arguments_to_every_episode(store, sid):
    ids = store.add_episodes(
        [_episode(1), _episode(2)], sid, status="aborted", interface_version="v7"
    )
    assert len(ids) == 2
    for eid in ids:
        m = store.get_episode(eid).meta
        assert (m["status"], m["interface_version"]) == ("aborted", "v7")
    assert store.episode_ids(status="complete") == []


# ------------------------------------------------------------------------------ end_episode


def test_end_episode_records_the_abort_reason_given_in_its_meta(store, sid):
    eid = store.open_episode(sid, "nav", 1, SD, CD, meta={"note": "old"})
    store.append_steps(eid, 0, *_steps(1, 2))
    store.end_episode(eid, "aborted", False, meta={"abort_reason": "participant left", "k": 1})
    m = store.get_episode(eid).meta
    assert (m["status"], m["abort_reason"], m["k"]) == ("aborted", "participant left", 1)
    assert "note" not in m  # meta is replaced, not merged


def test_end_episode_last_reward_changes_that_episode_only(store, sid):
    a = store.open_episode(sid, "nav", 1, SD, CD)
    b = store.open_episode(sid, "nav", 1, SD, CD)
    steps_b = _steps(2, 3)
    store.append_steps(a, 0, *_steps(1, 3))
    store.append_steps(b, 0, *steps_b)
    assert store.end_episode(a, "complete", True, last_reward=1.0) == 3
    assert store.get_episode(a).rewards[-1] == 1.0
    store.finish_episode(b, success=False)
    np.testing.assert_array_equal(store.get_episode(b).rewards, steps_b[4])


# ----------------------------------------------------------------------------------- leases


def _open(store, sid, owner=None) -> int:
    return store.open_episode(sid, "nav", 1, SD, CD, owner=owner)


def test_abort_open_episodes_of_one_owner_leaves_the_other_servers_episodes(store, sid):
    mine, theirs, legacy = (
        _open(store, sid, "server-a"),
        _open(store, sid, "server-b"),
        _open(store, sid),
    )
    assert store.abort_open_episodes("restart", owner="server-a", unowned=False) == [mine]
    assert store.get_episode(mine).meta["abort_reason"] == "restart"
    assert store.get_episode(theirs).meta["status"] == "open"
    # unowned episodes (no lease) go too when asked for, never another server's
    assert store.abort_open_episodes("restart", owner="server-a") == [legacy]
    assert store.get_episode(theirs).meta["status"] == "open"


def test_abort_open_episodes_by_staleness_of_the_lease(store, sid):
    a, b = _open(store, sid, "server-a"), _open(store, sid, "server-b")
    # renewed within the last hour: not stale
    assert store.abort_open_episodes(stale_after_s=3600.0, unowned=False) == []
    assert store.heartbeat("server-a") == 1 and store.heartbeat("nobody") == 0
    # a cutoff one second in the future: every lease is older
    assert store.abort_open_episodes(stale_after_s=-1.0, unowned=False) == [a, b]


def test_closing_an_episode_drops_its_lease_only(store, sid):
    a, b = _open(store, sid, "server-a"), _open(store, sid, "server-b")
    store.finish_episode(a, success=False)
    assert store.heartbeat("server-a") == 0  # a's lease went with its episode
    assert store.heartbeat("server-b") == 1  # b's is still there ...
    assert store.abort_open_episodes(owner="server-b", unowned=False) == [b]  # ... and found
