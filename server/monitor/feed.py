"""The live feed: where the server pushes live states for the monitor to draw.

Deliberately free of viser and torch so the server can import it for nothing:

    from server.monitor.feed import push_live_state
    push_live_state(session_id, agent_xy, t=t, goal=goal, action=a, latency_ms=ms)
    push_live_state(session_id, agent_xy, t=t, done=True, success=True)   # episode over

`LiveFeed` keeps, per session, the points of the episode in progress (a bounded
deque) and a bounded log of recent step latencies. Pushing never blocks and never
raises on a full buffer: the oldest points are dropped, because the live loop must
not wait on a monitor. The monitor reads `snapshot()` on its own thread.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field


@dataclass
class LiveTrack:
    """The episode in progress (or just finished) of one session."""

    session_id: int | str
    goal: int | None = None
    points: deque = field(default_factory=lambda: deque(maxlen=2000))
    """(x, y) positions of the current episode, oldest first."""
    t: int = 0
    """Step index of the newest point."""
    done: bool = False
    success: bool | None = None
    episodes_finished: int = 0
    successes: int = 0
    updated_at: float = field(default_factory=time.monotonic)


@dataclass(frozen=True)
class FeedSnapshot:
    """A consistent copy of the feed, safe to read without the lock."""

    tracks: dict[int | str, tuple[int | None, tuple[tuple[float, float], ...], bool, bool | None]]
    """session -> (goal, points, done, success)."""
    latencies_ms: tuple[tuple[float, float], ...]
    """(seconds since the feed started, latency ms) of recent steps, all sessions."""
    version: int
    """Increments on every push: the monitor redraws only when it changed."""


class LiveFeed:
    """Thread-safe, bounded buffer of live navigation states from one or more sessions."""

    def __init__(
        self, max_points: int = 2000, max_latencies: int = 2000, forget_after_s: float = 600.0
    ) -> None:
        self._lock = threading.Lock()
        self._tracks: dict[int | str, LiveTrack] = {}
        self._latencies: deque = deque(maxlen=max_latencies)
        self._max_points = max_points
        self._forget_after_s = forget_after_s
        self._t0 = time.monotonic()
        self._version = 0

    def push(
        self,
        session_id: int | str,
        agent: Sequence[float],
        *,
        t: int | None = None,
        goal: int | None = None,
        action: int | None = None,
        latency_ms: float | None = None,
        done: bool = False,
        success: bool | None = None,
    ) -> None:
        """Record one live state. `agent` is the 2-D position after the step.

        A push with t == 0 (or the first push after a finished episode) starts a new
        track for the session. Bad values are rejected with ValueError before anything
        is changed, so a caller bug cannot corrupt the buffer.
        """
        if len(agent) < 2:
            raise ValueError(f"agent must have at least 2 coordinates, got {list(agent)}")
        x, y = float(agent[0]), float(agent[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"agent position must be finite, got {(x, y)}")
        if latency_ms is not None and not (math.isfinite(latency_ms) and latency_ms >= 0):
            raise ValueError(f"latency_ms must be a finite non-negative number, got {latency_ms}")
        now = time.monotonic()
        with self._lock:
            tr = self._tracks.get(session_id)
            if tr is None or tr.done or t == 0:
                finished, succ = (tr.episodes_finished, tr.successes) if tr else (0, 0)
                tr = LiveTrack(
                    session_id=session_id,
                    points=deque(maxlen=self._max_points),
                    episodes_finished=finished,
                    successes=succ,
                )
                self._tracks[session_id] = tr
            if goal is not None:
                tr.goal = int(goal)
            tr.points.append((x, y))
            tr.t = int(t) if t is not None else tr.t + 1
            tr.updated_at = now
            if done:
                tr.done = True
                tr.success = bool(success)
                tr.episodes_finished += 1
                tr.successes += int(bool(success))
            if latency_ms is not None:
                self._latencies.append((now - self._t0, float(latency_ms)))
            # Sessions silent for long (participant gone) are forgotten.
            stale = [
                k for k, v in self._tracks.items() if now - v.updated_at > self._forget_after_s
            ]
            for k in stale:
                del self._tracks[k]
            self._version += 1

    def snapshot(self) -> FeedSnapshot:
        with self._lock:
            return FeedSnapshot(
                tracks={
                    k: (v.goal, tuple(v.points), v.done, v.success) for k, v in self._tracks.items()
                },
                latencies_ms=tuple(self._latencies),
                version=self._version,
            )

    def clear(self) -> None:
        with self._lock:
            self._tracks.clear()
            self._latencies.clear()
            self._version += 1


LIVE_FEED = LiveFeed()
"""The process-wide feed: the server pushes here, an in-process monitor reads it."""


def push_live_state(session_id: int | str, agent: Sequence[float], **kw) -> None:
    """Push one live state into the process-wide feed (see `LiveFeed.push`)."""
    LIVE_FEED.push(session_id, agent, **kw)
