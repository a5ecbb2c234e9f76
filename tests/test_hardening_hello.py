"""A flood of `hello` messages is paced: each one is answered with a progress read from the
store, but one connection makes at most one store read per HELLO_REFRESH_S (before, 200
hellos a second each ran two selects and slowed /healthz for everyone: attack.py)."""

from __future__ import annotations

import asyncio
import json
import time

import websockets

from server.live.session import HELLO_REFRESH_S
from server.recording.client import register_participant, ws_url
from server.recording.serving import ServerThread
from server.settings import Settings

TOKEN = "hello-pacing-" + "t" * 20
PROTOCOL = {
    "name": "hello_pacing",
    "calibrate_at_start": False,
    "phases": [
        {"id": "A", "interface": "orbit", "episodes": 1, "calibrate": "never", "survey": False}
    ],
}


def test_hello_flood_reads_the_store_at_a_bounded_rate(tmp_path):
    settings = Settings(
        db_url=f"sqlite:///{tmp_path / 'h.db'}",
        port=0,
        token=TOKEN,
        runs_dir=tmp_path / "runs",
        finetune_process=False,
    )
    with ServerThread(settings) as srv:
        records = srv.server.config.app.state.ctx.records
        reads: list[float] = []
        progress = records.progress

        def counted(*a, **kw):  # the real store read, counted
            reads.append(time.monotonic())
            return progress(*a, **kw)

        records.progress = counted

        async def go() -> int:
            reg = await register_participant(srv.base_url, TOKEN, "H1", PROTOCOL)
            async with websockets.connect(ws_url(srv.base_url, reg["secret"])) as ws:
                while json.loads(await ws.recv())["type"] != "progress":
                    pass
                n0 = len(reads)
                for _ in range(12):
                    await ws.send(json.dumps({"type": "hello"}))
                got = 0
                while got < 12:  # every hello is answered
                    if json.loads(await asyncio.wait_for(ws.recv(), 30))["type"] == "progress":
                        got += 1
                assert len(reads) - n0 == 12  # each answer is a fresh read ...
                return n0

        flood = reads[asyncio.run(go()) :]
    # ... but paced: one connection's 12 reads span 11 intervals (less the jitter of when
    # the database thread runs the first and the last one)
    assert flood[-1] - flood[0] >= 11 * HELLO_REFRESH_S - 0.1, flood
