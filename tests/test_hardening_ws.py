"""Issue 15 item 2: WebSocket messages are bounded. A real uvicorn server on loopback
(server.recording.serving.ServerThread), a real SQLite file, the `websockets` client."""

from __future__ import annotations

import asyncio
import json
import secrets
import time

import pytest
import websockets

from server.recording.client import register_participant, ws_url
from server.recording.serving import ServerThread
from server.settings import Settings

TOKEN = "ws-hardening-" + "t" * 20
PROTOCOL = {
    "name": "ws_limits",
    "calibrate_at_start": False,
    "phases": [
        {"id": "A", "interface": "orbit", "episodes": 1, "calibrate": "never", "survey": False}
    ],
}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ws")
    settings = Settings(
        db_url=f"sqlite:///{tmp / 'ws.db'}",
        port=0,
        token=TOKEN,
        runs_dir=tmp / "runs",
        finetune_process=False,
        max_outbox=8,
    )
    with ServerThread(settings) as srv:
        yield srv


async def _link(server: ServerThread) -> str:
    name = f"ws-{secrets.token_hex(3)}"
    reg = await register_participant(server.base_url, TOKEN, name, PROTOCOL)
    return ws_url(server.base_url, reg["secret"])


async def _answer(ws, payload: str | bytes, kinds=("error", "pong", "frame_ack")) -> dict:
    await ws.send(payload)
    while True:
        msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
        if msg["type"] in kinds:
            return msg


async def _greeted(url: str):
    ws = await websockets.connect(url, max_size=2**24)
    while json.loads(await ws.recv())["type"] != "progress":
        pass
    return ws


def test_big_text_refused_unparsed_and_not_echoed(server):
    async def go() -> None:
        async with await _greeted(await _link(server)) as ws:
            huge = json.dumps({"type": "survey", "phase": "A", "likert": [1] * 300_000})
            err = await _answer(ws, huge)
            assert err["code"] == "too_large" and len(err["message"]) < 200
            # a type name or an extra key the size of the limit comes back cut short
            for msg in (
                {"type": "x" * 30_000},
                {"type": "ping", "k" * 30_000: 1},
                {"type": "start", "v": "9" * 30_000},
            ):
                err = await _answer(ws, json.dumps(msg))
                assert err["type"] == "error" and len(json.dumps(err)) < 600, err["code"]
            # lists have a maximum length (checked by the model, before any use)
            err = await _answer(
                ws, json.dumps({"type": "survey", "phase": "A", "likert": [1] * 5000})
            )
            assert err["code"] == "bad_fields" and "at most 64" in err["message"]
            # NaN would make the pong invalid JSON: refused
            err = await _answer(ws, '{"type": "ping", "t": NaN}')
            assert err["type"] == "error" and err["code"] == "bad_json"
            # and the session goes on
            pong = await _answer(ws, json.dumps({"type": "ping", "t": 5}))
            assert pong["type"] == "pong" and pong["t"] == 5

    asyncio.run(go())


def test_transport_caps_messages_near_the_frame_limit(server):
    async def go() -> None:
        url = await _link(server)
        async with await _greeted(url) as ws:
            # just over the frame limit: an in-band ack, the connection stays open
            ack = await _answer(ws, b"\xff\xd8" + bytes(2_000_000 + 1000))
            assert ack["status"] == "invalid_frame" and "exceeds 2000000" in ack["reason"]
            # far over it: the transport refuses the message and closes (1009), from its
            # header, before reading it all: the close can reach us while we are still sending
            # (frames are not deflated, so all 8 MB go on the wire)
            with pytest.raises(websockets.ConnectionClosed) as closed:
                await ws.send(b"\xff\xd8" + bytes(8_000_000))
                for _ in range(100):
                    await asyncio.wait_for(ws.recv(), 10)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009

    asyncio.run(go())


class StalledPeer:
    """The server side of a browser that sends and never reads: `receive` hands out the
    given messages, then waits for a close; `send_json` never completes (a full socket)."""

    def __init__(self, messages: list[str]) -> None:
        self._messages = list(messages)
        self._closed = asyncio.Event()
        self.close_code: int | None = None

    async def receive(self) -> dict:
        if self._messages:
            return {"type": "websocket.receive", "text": self._messages.pop(0)}
        await self._closed.wait()
        return {"type": "websocket.disconnect", "code": self.close_code}

    async def send_json(self, data: dict) -> None:
        await asyncio.Event().wait()

    async def close(self, code: int = 1000, reason: str | None = None) -> None:
        self.close_code = code
        self._closed.set()


def test_client_that_does_not_read_is_closed_not_buffered(tmp_path):
    """A real LiveSession (real LiveContext, SQLite store) facing a peer that never reads:
    5000 `hello`s each want a `progress` reply; the queue stops at max_outbox and the
    session closes the connection with 1008. Old code queued all 5000 (and more, forever)."""
    from server.live.context import LiveContext
    from server.live.session import LiveSession
    from studies.protocol import parse_protocol

    settings = Settings(
        db_url=f"sqlite:///{tmp_path / 's.db'}",
        token=TOKEN,
        runs_dir=tmp_path,
        finetune_process=False,
        max_outbox=16,
    )
    ctx = LiveContext(settings)
    try:
        proto = parse_protocol(PROTOCOL)
        sid = ctx.records.create_study("stalled", proto)
        ref, _ = ctx.records.register_participant(sid, "P01", proto)
        session = LiveSession(ctx, ref, proto)
        peer = StalledPeer([json.dumps({"type": "hello"})] * 5000)

        async def go() -> int:
            task = asyncio.ensure_future(session.run(peer))
            sizes = []
            for _ in range(200):
                await asyncio.sleep(0.01)
                if session._outbox is not None:
                    sizes.append(session._outbox.qsize())
                if peer.close_code is not None:
                    break
            await asyncio.wait_for(task, 10)
            return max(sizes)

        biggest = asyncio.run(go())
        assert peer.close_code == 1008
        assert biggest <= 16
    finally:
        ctx.close()


class ReadingPeer(StalledPeer):
    """A browser that sends `messages` at once and reads everything (its replies' times)."""

    def __init__(self, messages: list[str]) -> None:
        super().__init__(messages)
        self.reply_times: list[float] = []

    async def send_json(self, data: dict) -> None:
        self.reply_times.append(time.monotonic())


def test_a_message_flood_is_paced_per_connection(tmp_path):
    """600 pings at once from one connection, 100 messages/s allowed (bursts of 200): the
    last pong comes >= 4 s later, so a flood costs the event loop 100 messages a second,
    not all of them at once. Old code answered all 600 at once."""
    from server.live.context import LiveContext
    from server.live.session import LiveSession
    from studies.protocol import parse_protocol

    settings = Settings(
        db_url=f"sqlite:///{tmp_path / 'r.db'}",
        token=TOKEN,
        runs_dir=tmp_path,
        finetune_process=False,
        max_messages_per_s=100.0,
        max_outbox=1000,
    )
    ctx = LiveContext(settings)
    try:
        proto = parse_protocol(PROTOCOL)
        ref, _ = ctx.records.register_participant(
            ctx.records.create_study("flood", proto), "P01", proto
        )
        session = LiveSession(ctx, ref, proto)
        peer = ReadingPeer([json.dumps({"type": "ping", "t": i}) for i in range(600)])

        async def go() -> None:
            task = asyncio.ensure_future(session.run(peer))
            t0 = time.monotonic()
            while len(peer.reply_times) < 602 and time.monotonic() - t0 < 30:  # + welcome, progress
                await asyncio.sleep(0.05)
            await peer.close()
            await asyncio.wait_for(task, 10)

        asyncio.run(go())
        assert len(peer.reply_times) >= 602
        spread = peer.reply_times[-1] - peer.reply_times[0]
        assert spread >= 3.5, spread
    finally:
        ctx.close()
