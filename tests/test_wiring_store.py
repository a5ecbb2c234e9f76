"""`EpisodeStore.end_episode` is one transaction: a failure between any two of its statements
leaves the episode exactly as it was (still open, no tail steps, old meta, old rewards), and
the same call then succeeds. Failures are real: an SQLAlchemy cursor event that makes one
statement raise, and a database trigger that makes the server refuse the statement.
Runs on SQLite and (when reachable) PostgreSQL."""

from __future__ import annotations

import numpy as np
import pytest
import sqlalchemy as sa

from studies.store import EpisodeStore

SD, CD = 2, 5


def _steps(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    s = rng.normal(size=(n, SD)).astype(np.float32)
    ns = rng.normal(size=(n, SD)).astype(np.float32)
    x = rng.normal(size=(n, CD)).astype(np.float32)
    a = rng.integers(0, 4, n)
    r = rng.normal(size=n).astype(np.float32)
    return s, ns, x, a, r


def _is_tail_insert(sql: str) -> bool:
    return sql.startswith("INSERT INTO STEPS")


def _is_meta_update(sql: str) -> bool:
    return sql.startswith("UPDATE EPISODES SET META")


def _is_close(sql: str) -> bool:
    return sql.startswith("UPDATE EPISODES SET") and "STATUS" in sql.split("WHERE")[0]


def _is_last_reward(sql: str) -> bool:
    return sql.startswith("UPDATE STEPS SET REWARD")


FAIL_AT = {
    "tail-insert": _is_tail_insert,
    "meta-update": _is_meta_update,
    "close": _is_close,
    "last-reward": _is_last_reward,
}
"""end_episode's write statements, in the order it runs them."""


@pytest.fixture
def live(store_url):
    """A store (short busy timeout: a second writer inside end_episode fails fast on SQLite)
    with one open episode holding 5 appended steps, plus the tail that ends it."""
    store = EpisodeStore(store_url, busy_timeout_s=2.0)
    sid = store.start_session(store.add_participant("simulated"), "A", "orbit")
    eid = store.open_episode(sid, "nav", 2, SD, CD, meta={"note": "before"})
    rng = np.random.default_rng(19)
    store.append_steps(eid, 0, *_steps(rng, 5))
    tail = _steps(rng, 3)
    yield store, eid, tail
    store.close()


def _snapshot(store: EpisodeStore, eid: int) -> dict:
    ep = store.get_episode(eid)
    with store.engine.connect() as conn:
        row = conn.execute(
            sa.text("select status, length, success, ended_at from episodes where id = :i"),
            {"i": eid},
        ).one()
    return {
        "row": tuple(row),
        "meta": {k: ep.meta.get(k) for k in ("note", "abort_reason")},
        "rewards": ep.rewards.tobytes(),
        "states": ep.states.tobytes(),
        "length": ep.length,
    }


def _end(store: EpisodeStore, eid: int, tail: tuple[np.ndarray, ...]) -> int:
    return store.end_episode(
        eid,
        "complete",
        True,
        t0=5,
        tail=tail,
        meta={"note": "after", "reward_mode": "key"},
        last_reward=1.0,
    )


def _check_ended(store: EpisodeStore, eid: int, tail: tuple[np.ndarray, ...]) -> None:
    ep = store.get_episode(eid)
    assert ep.meta["status"] == "complete" and ep.success and ep.length == 8
    assert ep.meta["note"] == "after" and ep.meta["reward_mode"] == "key"
    assert np.array_equal(ep.states[5:], tail[0]) and np.array_equal(ep.next_states[5:], tail[1])
    assert np.array_equal(ep.commands[5:], tail[2]) and ep.actions[5:].tolist() == list(tail[3])
    assert np.array_equal(ep.rewards[5:7], tail[4][:2]) and ep.rewards[7] == 1.0


@pytest.mark.parametrize("point", list(FAIL_AT))
def test_end_episode_is_atomic_under_a_statement_failure(live, point):
    store, eid, tail = live
    before = _snapshot(store, eid)
    hits = []

    def fail(conn, cursor, statement, parameters, context, executemany):
        sql = " ".join(statement.replace('"', "").split()).upper()
        if FAIL_AT[point](sql):
            hits.append(sql)
            raise RuntimeError(f"injected failure at {point}")

    sa.event.listen(store.engine, "before_cursor_execute", fail)
    try:
        with pytest.raises(RuntimeError, match="injected failure"):
            _end(store, eid, tail)
    finally:
        sa.event.remove(store.engine, "before_cursor_execute", fail)
    assert len(hits) == 1, f"end_episode no longer runs the {point} statement: {hits}"
    assert _snapshot(store, eid) == before
    assert store.counts()["steps"] == 5
    # nothing half-done blocks the retry: the same call now closes the episode
    assert _end(store, eid, tail) == 8
    _check_ended(store, eid, tail)


TRIGGERS = {
    # (table, column, SQLite WHEN, PostgreSQL WHEN)
    "close": ("episodes", "status", "NEW.status <> 'open'", "(NEW.status <> 'open')"),
    "last-reward": ("steps", "reward", "1", "(true)"),
}


@pytest.mark.parametrize("point", list(TRIGGERS))
def test_end_episode_rolls_back_when_the_database_refuses_a_statement(live, point):
    """A trigger makes the database itself reject the close / last-reward update."""
    store, eid, tail = live
    table, column, when_sqlite, when_pg = TRIGGERS[point]
    before = _snapshot(store, eid)
    with store.engine.begin() as conn:
        if store.is_sqlite:
            conn.exec_driver_sql(
                f"CREATE TRIGGER injected BEFORE UPDATE OF {column} ON {table} "
                f"WHEN {when_sqlite} BEGIN SELECT RAISE(ABORT, 'injected by trigger'); END"
            )
        else:
            conn.exec_driver_sql(
                "CREATE FUNCTION injected_failure() RETURNS trigger AS "
                "$$ BEGIN RAISE EXCEPTION 'injected by trigger'; END $$ LANGUAGE plpgsql"
            )
            conn.exec_driver_sql(
                f"CREATE TRIGGER injected BEFORE UPDATE OF {column} ON {table} "
                f"FOR EACH ROW WHEN {when_pg} EXECUTE FUNCTION injected_failure()"
            )
    with pytest.raises(sa.exc.DBAPIError, match="injected by trigger"):
        _end(store, eid, tail)
    assert _snapshot(store, eid) == before
    assert store.counts()["steps"] == 5
    with store.engine.begin() as conn:
        conn.exec_driver_sql("DROP TRIGGER injected" + ("" if store.is_sqlite else f" ON {table}"))
    assert _end(store, eid, tail) == 8
    _check_ended(store, eid, tail)


def test_episode_headers_keep_what_the_writer_gave(store_url):
    """Seed, interface, version, meta and timestamps given to open_episode / add_episode are
    what the store gives back (mutants that dropped them survived the store tests)."""
    from datetime import datetime, timezone

    from interface.dataset import Episode

    store = EpisodeStore(store_url)
    try:
        sid = store.start_session(store.add_participant("human", "P7"), "B", "directional")
        live = store.open_episode(
            sid,
            "nav",
            3,
            SD,
            CD,
            interface_kind="orbit",
            interface_version="v9",
            seed=41,
            meta={"note": "live"},
        )
        store.append_steps(live, 0, *_steps(np.random.default_rng(1), 2))
        assert store.finish_episode(live, success=True) == 2
        m = store.get_episode(live).meta
        assert (m["seed"], m["interface_kind"], m["interface_version"]) == (41, "orbit", "v9")
        assert m["note"] == "live" and m["status"] == "complete" and m["phase"] == "B"
        t0 = datetime(2026, 1, 2, 3, 4, 5, tzinfo=timezone.utc)
        s, ns, x, a, r = _steps(np.random.default_rng(2), 3)
        ep = Episode("nav", 1, s, ns, x, a, r, False, {"seed": 7})
        eid = store.add_episode(ep, sid, started_at=t0, ended_at=t0.timestamp() + 60)
        m = store.get_episode(eid).meta
        assert m["seed"] == 7 and m["interface_kind"] == "directional"
        assert m["started_at"] == t0.isoformat()
        assert m["ended_at"] == datetime(2026, 1, 2, 3, 5, 5, tzinfo=timezone.utc).isoformat()
    finally:
        store.close()
