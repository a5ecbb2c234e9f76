"""A scripted participant over a real WebSocket, used by replay, tests and benchmarks.

`ParticipantClient` speaks the participant protocol (server/live/protocol.py) like the
page does: one frame in flight (the next frame goes after the previous ack). `GazeActor`
decides where the "participant" looks: at the calibration target while calibrating, and
along the shortest path to the goal during an episode (interface.domains.navigation's
intent), and renders that look as a real JPEG face frame (gaze.testing).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np

from server.live.calibration import TARGET_LABELS, TARGET_POSITIONS

DIRECTION_VECTORS = TARGET_POSITIONS
"""Where a participant looks for each named direction (screen [-1, 1]^2, y up)."""
ACTION_DIRECTION = {i: name for name, i in TARGET_LABELS.items()}


def ws_url(base_url: str, secret: str) -> str:
    base = base_url.rstrip("/")
    return (
        base.replace("http://", "ws://", 1).replace("https://", "wss://", 1)
        + f"/ws/participant/{secret}"
    )


async def register_participant(
    base_url: str, token: str, study_name: str, protocol: dict | str, code: str = "P01"
) -> dict[str, Any]:
    """Create a study with `protocol` and register one participant; returns the API's answer
    (secret, link, order, ...) plus ``study_id``."""
    auth = {"Authorization": f"Bearer {token}"}
    async with httpx.AsyncClient(base_url=base_url, headers=auth, timeout=30.0) as http:
        r = await http.post("/api/studies", json={"name": study_name, "protocol": protocol})
        if r.status_code != 201:
            raise RuntimeError(f"creating study {study_name!r} failed: {r.status_code} {r.text}")
        sid = r.json()["id"]
        r = await http.post(f"/api/studies/{sid}/participants", json={"code": code})
        if r.status_code != 201:
            raise RuntimeError(f"registering {code!r} failed: {r.status_code} {r.text}")
        return {**r.json(), "study_id": sid}


async def add_participant(base_url: str, token: str, study_id: int, code: str) -> dict[str, Any]:
    auth = {"Authorization": f"Bearer {token}"}
    async with httpx.AsyncClient(base_url=base_url, headers=auth, timeout=30.0) as http:
        r = await http.post(f"/api/studies/{study_id}/participants", json={"code": code})
        if r.status_code != 201:
            raise RuntimeError(f"registering {code!r} failed: {r.status_code} {r.text}")
        return r.json()


class ParticipantClient:
    """One participant WebSocket: a reader task files every server message in `log`."""

    def __init__(self, url: str, max_size: int | None = 2**24) -> None:
        self.url = url
        self.max_size = max_size
        self.ws: Any = None
        self.log: list[dict[str, Any]] = []
        self._new = asyncio.Event()
        self._reader: asyncio.Task | None = None
        self.closed = asyncio.Event()
        self.close_code: int | None = None

    async def connect(self) -> ParticipantClient:
        from websockets.asyncio.client import connect

        self.ws = await connect(
            self.url, max_size=self.max_size, open_timeout=30, ping_interval=None, compression=None
        )
        self.closed.clear()
        self._reader = asyncio.create_task(self._read())
        return self

    async def _read(self) -> None:
        try:
            async for raw in self.ws:
                msg = json.loads(raw)
                msg["_rx"] = time.monotonic()
                self.log.append(msg)
                self._new.set()
        except Exception:  # noqa: BLE001 - a closed socket ends the reader
            pass
        finally:
            self.close_code = getattr(self.ws, "close_code", None)
            self.closed.set()
            self._new.set()

    async def close(self) -> None:
        if self.ws is not None:
            with contextlib.suppress(Exception):
                await self.ws.close()
        if self._reader is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._reader, 5.0)

    async def abort(self) -> None:
        """Drop the TCP connection without a close handshake (a crashed tab, a pulled cable)."""
        with contextlib.suppress(Exception):
            self.ws.transport.abort()
        if self._reader is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._reader, 5.0)

    async def _send(self, data: str | bytes) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            await self.ws.send(data)
        except ConnectionClosed as e:  # one exception type for "the socket is gone"
            raise ConnectionError(f"socket closed: {e}") from e

    async def send_json(self, obj: dict[str, Any]) -> None:
        await self._send(json.dumps(obj))

    async def send_text(self, text: str) -> None:
        await self._send(text)

    async def send_bytes(self, data: bytes) -> None:
        await self._send(data)

    async def wait_for(self, pred: Any, start: int = 0, timeout: float = 30.0) -> tuple[int, dict]:
        """Index and message of the first message at or after `start` with pred(msg) true."""
        deadline = time.monotonic() + timeout
        i = start
        while True:
            while i < len(self.log):
                if pred(self.log[i]):
                    return i, self.log[i]
                i += 1
            if self.closed.is_set():
                raise ConnectionError(
                    f"socket closed ({self.close_code}) while waiting; last: {self.log[-3:]}"
                )
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no matching message in {timeout} s; last: {self.log[-3:]}")
            self._new.clear()
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._new.wait(), min(left, 1.0))

    async def wait_type(self, kind: str, start: int = 0, timeout: float = 30.0) -> tuple[int, dict]:
        return await self.wait_for(lambda m: m.get("type") == kind, start, timeout)

    async def frame(self, data: bytes, timeout: float = 30.0) -> dict[str, Any]:
        """Send one frame and wait for its ack (one frame in flight, like the page)."""
        n0 = len(self.log)
        await self.send_bytes(data)
        return (await self.wait_type("frame_ack", n0, timeout))[1]

    async def flush(self, timeout: float = 30.0) -> None:
        """Round trip a ping: every message the server queued before it has arrived."""
        t = time.monotonic()
        n0 = len(self.log)
        await self.send_json({"type": "ping", "t": t})
        await self.wait_for(lambda m: m.get("type") == "pong" and m.get("t") == t, n0, timeout)


@dataclass
class GazeActor:
    """Where the scripted participant looks, as real JPEG face frames of the astronaut photo."""

    size: tuple[int, int] = (320, 240)
    scale: float = 0.55
    quality: int = 60
    variants: int = 4
    """Distinct sensor-noise seeds per gaze direction (a recording stores each distinct JPEG
    once)."""
    noise: float = 2.0
    _cache: dict = field(default_factory=dict)
    _k: int = 0

    def jpeg(self, look: str | None) -> bytes:
        """One frame looking toward `look` (right/top/left/bottom, None = screen centre,
        "away" = no face in view)."""
        from gaze import testing

        self._k += 1
        var = self._k % self.variants
        key = (look, var)
        if key not in self._cache:
            if look == "away":  # the face leaves the frame: the pipeline says no_face
                frame = np.full((self.size[1], self.size[0], 3), testing.BACKGROUND_BGR, np.uint8)
                self._cache[key] = testing.encode_jpeg(frame, self.quality)
            else:
                vec = DIRECTION_VECTORS.get(look, (0.0, 0.0))
                self._cache[key] = testing.jpeg(
                    quality=self.quality,
                    size=self.size,
                    scale=self.scale,
                    gaze=testing.image_gaze(vec),
                    noise=self.noise,
                    seed=var,
                )
        return self._cache[key]

    @staticmethod
    def toward_goal(agent: list[float], goal_index: int) -> str:
        """The cardinal direction along the shortest path to the goal (the user's intent)."""
        from interface.domains.navigation import intended_velocity

        v = intended_velocity(np.asarray(agent, float)[None], np.asarray([goal_index]))[0]
        if abs(v[0]) >= abs(v[1]):
            return "right" if v[0] >= 0 else "left"
        return "top" if v[1] >= 0 else "bottom"


@dataclass
class RunStats:
    frames: int = 0
    acks: dict = field(default_factory=dict)
    episodes: list = field(default_factory=list)
    calibrations: int = 0
    errors: list = field(default_factory=list)
    ack_ms: list = field(default_factory=list)


class ScriptedParticipant:
    """Goes through the protocol like a cooperative person: calibrate when asked, start each
    episode, look toward the goal, answer surveys. Frames are paced at `fps` (0 = as fast as
    acks)."""

    def __init__(
        self,
        client: ParticipantClient,
        actor: GazeActor | None = None,
        fps: float = 15.0,
        away_every: int = 0,
    ) -> None:
        self.c = client
        self.actor = actor or GazeActor()
        self.fps = fps
        self.away_every = away_every
        """Every n-th episode, look away for a few frames mid-episode (exercises 'paused')."""
        self.stats = RunStats()
        self._cursor = 0
        self.look: str | None = None
        self.stage = "?"
        self.agent: list[float] = [0.0, 0.0]
        self.goal_index = 0
        self.survey: dict | None = None
        self.in_episode = False
        self._episode_frames = 0
        self.stop_on: Any = None
        """Optional predicate on each server message: stop (before acting on it) when true."""
        self.stopped_on: dict | None = None

    def _absorb(self) -> None:
        """Read the messages that arrived since last time and update what we know."""
        for m in self.c.log[self._cursor :]:
            if self.stop_on is not None and self.stopped_on is None and self.stop_on(m):
                self.stopped_on = m
            k = m.get("type")
            if k == "progress":
                self.stage = m["stage"]
                self.survey = m.get("survey")
            elif k == "calibration_target":
                self.look = m["direction"]
            elif k == "calibration_done":
                self.look = None
                self.stats.calibrations += 1
            elif k == "episode_start":
                self.in_episode = True
                self._episode_frames = 0
                self.agent = m["scene"]["agent"]
                self.goal_index = int(m["scene"]["goal_index"])
            elif k == "state":
                self.agent = m["agent"]
            elif k == "episode_end":
                self.in_episode = False
                self.stats.episodes.append(m)
            elif k == "error":
                self.stats.errors.append(m)
                if m.get("code") == "wrong_stage":
                    self.stage = "?"  # our idea of the stage was stale: ask again
        self._cursor = len(self.c.log)

    async def _next_action(self) -> bool:
        """Send the control message the current stage asks for; False when the protocol is done."""
        self._absorb()
        if self.stage == "done" or self.stopped_on is not None:
            return False
        if self.stage == "?":
            self.stage = "asking?"
            await self.c.send_json({"type": "hello"})
        elif self.stage == "calibrate":
            self.stage = "calibrating?"
            await self.c.send_json({"type": "calibrate"})
        elif self.stage == "ready" and not self.in_episode:
            self.stage = "starting?"
            await self.c.send_json({"type": "start"})
        elif self.stage == "survey" and self.survey is not None:
            self.stage = "surveying?"
            await self.c.send_json(
                {
                    "type": "survey",
                    "phase": self.survey["phase"],
                    "likert": [4] * len(self.survey["likert"]),
                    "text": ["scripted"] * len(self.survey["text"]),
                }
            )
        return True

    def _look(self) -> str | None:
        if self.in_episode:
            self._episode_frames += 1
            n = len(self.stats.episodes) + 1
            if self.away_every and n % self.away_every == 0 and 10 <= self._episode_frames < 30:
                return "away"
            return self.actor.toward_goal(self.agent, self.goal_index)
        return self.look

    async def run(
        self,
        max_episodes: int | None = None,
        deadline: float | None = None,
        stop: asyncio.Event | None = None,
        stop_on: Any = None,
    ) -> RunStats:
        """Stream frames until the protocol is done, `max_episodes` ended, the deadline, stop,
        or a server message for which stop_on(message) is true (nothing is sent after it)."""
        self.stop_on = stop_on
        await self.c.wait_type("progress")
        period = 1.0 / self.fps if self.fps > 0 else 0.0
        next_t = time.monotonic()
        while True:
            if stop is not None and stop.is_set():
                break
            if deadline is not None and time.monotonic() > deadline:
                break
            if (
                max_episodes is not None
                and len(self.stats.episodes) >= max_episodes
                and not self.in_episode
            ):
                break
            if not await self._next_action():
                break
            t0 = time.monotonic()
            ack = await self.c.frame(self.actor.jpeg(self._look()))
            self.stats.ack_ms.append((time.monotonic() - t0) * 1000.0)
            self.stats.frames += 1
            self.stats.acks[ack["status"]] = self.stats.acks.get(ack["status"], 0) + 1
            if period:
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
                else:
                    next_t = time.monotonic()
        self._absorb()
        return self.stats
