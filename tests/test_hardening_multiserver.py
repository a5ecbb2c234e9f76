"""Issue 15 item 9: many servers on one database. An open episode has an owner (the server
instance recording it) and a heartbeat; a starting server aborts only its own or expired
ones. The store rules on SQLite and PostgreSQL, then two `orbit serve` processes on one
PostgreSQL (ORBIT_TEST_POSTGRES_URL, which CI sets)."""

from __future__ import annotations

import asyncio
import contextlib
import time
import uuid

import numpy as np
import pytest
import sqlalchemy as sa

from server.recording.client import (
    GazeActor,
    ParticipantClient,
    ScriptedParticipant,
    register_participant,
    ws_url,
)
from server.recording.serving import ServerProcess
from studies.store import EpisodeStore

TOKEN = "multi-server-" + "m" * 20


def _open(store: EpisodeStore, owner: str | None) -> int:
    pid = store.add_participant("human", "P")
    sid = store.start_session(pid, "A", "directional")
    return store.open_episode(sid, "nav", 0, 2, 4, owner=owner)


def test_abort_only_own_expired_or_unowned(store):
    mine = _open(store, "server-a")
    theirs = _open(store, "server-b")
    legacy = _open(store, None)
    aborted = store.abort_open_episodes(owner="server-a", stale_after_s=60)
    assert sorted(aborted) == sorted([mine, legacy])
    assert store.get_episode(theirs).meta["status"] == "open"
    # server-b still appends to its episode
    store.append_steps(
        theirs, 0, np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 4)), [0], np.zeros(1)
    )
    # server-b stops renewing: after the ttl its episode is anyone's to abort
    time.sleep(1.2)
    assert store.heartbeat("server-b") == 1
    assert store.abort_open_episodes(stale_after_s=1.0, unowned=False) == []
    time.sleep(1.2)
    assert store.abort_open_episodes(stale_after_s=1.0, unowned=False) == [theirs]
    assert store.get_episode(theirs).meta["status"] == "aborted"
    assert store.heartbeat("server-b") == 0  # a closed episode has no lease any more


@pytest.fixture
def pg_schema_url(postgres_url):
    schema = f"multi_{uuid.uuid4().hex[:10]}"
    engine = sa.create_engine(postgres_url, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(sa.text(f'create schema "{schema}"'))
    url = sa.engine.make_url(postgres_url).update_query_dict({"options": f"-csearch_path={schema}"})
    try:
        yield url.render_as_string(hide_password=False)
    finally:
        with engine.connect() as conn:
            conn.execute(sa.text(f'drop schema "{schema}" cascade'))
        engine.dispose()


def _episodes(url: str) -> list[dict]:
    with EpisodeStore(url) as st:
        e = sa.text("select id, status, length, meta from episodes order by id")
        with st.engine.connect() as conn:
            return [dict(r._mapping) for r in conn.execute(e)]


PROTOCOL = {
    "name": "two_servers",
    "seed": 2,
    "max_steps": 40,
    "calibrate_at_start": True,
    "calibration": {"frames_per_target": 2, "settle_s": 0.0},
    "phases": [{"id": "A", "interface": "directional", "episodes": 3, "survey": False}],
}


def test_two_servers_on_one_postgres_keep_each_others_episodes(tmp_path, pg_schema_url):
    lease = ["--lease-ttl", "3", "--control-hz", "10"]
    a = ServerProcess(
        pg_schema_url, tmp_path / "a", TOKEN, extra=lease, log_path=tmp_path / "a.log"
    )
    b = ServerProcess(
        pg_schema_url, tmp_path / "b", TOKEN, extra=lease, log_path=tmp_path / "b.log"
    )
    with contextlib.ExitStack() as cleanup, a:
        cleanup.callback(b.stop)  # B is started inside; stopped even when an assert fails

        async def first_part() -> tuple[str, list]:
            reg = await register_participant(a.base_url, TOKEN, "shared", PROTOCOL)
            c = await ParticipantClient(ws_url(a.base_url, reg["secret"])).connect()
            p = ScriptedParticipant(c, GazeActor(), fps=20)
            # calibrate, start an episode, and stop sending frames at once: it stays open
            await p.run(stop_on=lambda m: m.get("type") == "state")
            return reg["secret"], c

        secret, client = None, None

        async def scenario() -> dict:
            nonlocal secret, client
            secret, client = await first_part()
            open_rows = [r for r in _episodes(pg_schema_url) if r["status"] == "open"]
            assert len(open_rows) == 1
            # a second server starts on the same database (old code aborted A's episode here)
            await asyncio.to_thread(b.start)
            rows = {r["id"]: r for r in _episodes(pg_schema_url)}
            assert rows[open_rows[0]["id"]]["status"] == "open"
            # A goes on recording it to the end
            p = ScriptedParticipant(client, GazeActor(), fps=20)
            p._cursor = 0
            stats = await p.run(max_episodes=1, deadline=time.monotonic() + 180)
            await client.close()
            return {"open_id": open_rows[0]["id"], "ends": stats.episodes, "errors": stats.errors}

        res = asyncio.run(scenario())
        assert res["errors"] == [], res["errors"]
        end = res["ends"][0]
        assert end["status"] == "complete" and end["episode_id"] == res["open_id"]
        row = {r["id"]: r for r in _episodes(pg_schema_url)}[res["open_id"]]
        assert row["status"] == "complete" and row["length"] == end["steps"] > 0

        # Now A crashes mid-episode: B (alive, heart-beating) aborts A's episode once its
        # lease expires, without a restart of anything.
        async def crash_part() -> tuple[list, dict]:
            c = await ParticipantClient(ws_url(a.base_url, secret)).connect()
            p = ScriptedParticipant(c, GazeActor(), fps=20)
            await p.run(stop_on=lambda m: m.get("type") == "state")
            opened = [r for r in _episodes(pg_schema_url) if r["status"] == "open"]
            await asyncio.to_thread(a.kill9)  # the participant is still connected
            deadline = time.monotonic() + 60  # ttl 3 s, sweep every 1 s: margin for load
            while time.monotonic() < deadline:
                row = {r["id"]: r for r in _episodes(pg_schema_url)}[opened[0]["id"]]
                if row["status"] != "open":
                    break
                await asyncio.sleep(0.5)
            await c.abort()
            return opened, row

        opened, row = asyncio.run(crash_part())
        assert len(opened) == 1
        assert row["status"] == "aborted"
        assert "lease" in row["meta"]["abort_reason"]
