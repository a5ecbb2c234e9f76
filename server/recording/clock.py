"""The live session's clock: wall (monotonic) time, or time given by the client (replay).

In ``control_clock = "wall"`` mode (the default, a real participant) the control loop
ticks by itself at ``control_hz`` and frames are stamped on arrival. In ``"client"``
mode the session has no timer of its own: the client sets the time with
``{"type": "clock", "t": ..., "done": ...}`` before each frame or message and asks for
each control tick with ``{"type": "tick", "t": ...}``, and frames are processed one at a
time in arrival order. Given the same frames, messages and times, a client-clocked
session takes exactly the same steps: that is what `orbit replay` relies on.
"""

from __future__ import annotations

import time


class WallClock:
    """Monotonic wall time (a live participant)."""

    client = False

    def __call__(self) -> float:
        return time.monotonic()

    def frame_done(self) -> float:
        """The time a frame's features became available (now)."""
        return time.monotonic()


class ClientClock:
    """Time set by the client's ``clock`` / ``tick`` messages (deterministic replay)."""

    client = True

    def __init__(self) -> None:
        self.now = 0.0
        self._done: float | None = None

    def __call__(self) -> float:
        return self.now

    def set(self, t: float, done: float | None = None) -> None:
        """Set the time (t) and, for the next frame, when its processing ends (done)."""
        self.now = float(t)
        self._done = None if done is None else float(done)

    def frame_done(self) -> float:
        if self._done is not None:
            self.now, self._done = self._done, None
        return self.now


def make_clock(mode: str) -> WallClock | ClientClock:
    if mode == "wall":
        return WallClock()
    if mode == "client":
        return ClientClock()
    raise ValueError(f"control_clock must be 'wall' or 'client', got {mode!r}")
