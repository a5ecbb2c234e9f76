"""Frame intake: JPEG bytes in, newest 128-D features out, never more than one frame in work.

The browser sends one frame and waits for its ack. If a frame arrives anyway while the
previous one is still being featurised, it is dropped (counted, acked as "dropped"), not
queued: a queue would only make the control loop act on older and older frames.

Featurisation runs in a thread pool (OpenCV's decode and Haar detection release the GIL),
so one participant's frames never stall the event loop serving the others.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class PipelineFactory:
    """Builds one gaze pipeline per participant (the face tracker keeps per-stream state),
    all sharing one featurizer instance (stateless; weights loaded once)."""

    def __init__(
        self,
        featurizer: str = "appearance",
        make: Callable[[], Any] | None = None,
        max_pixels: int | None = None,
        processes: int = 0,
    ) -> None:
        self._name = featurizer
        self._make = make
        self._max_pixels = max_pixels
        """Frames over this many pixels are refused by the decoder (None: gaze's default)."""
        self._featurizer: Any = None
        self._lock = threading.Lock()
        self.processes: Any = None
        """GazeProcesses when pipelines live in worker processes (settings.frame_processes)."""
        if processes > 0 and make is None:
            from server.live.gaze_processes import GazeProcesses

            self.processes = GazeProcesses(processes, featurizer, max_pixels)

    def new(self) -> Any:
        if self._make is not None:
            return self._make()
        if self.processes is not None:
            return self.processes.new()
        from gaze import GazePipeline, make_featurizer  # lazy: gaze pulls in OpenCV
        from gaze.frames import FrameLimits
        from gaze.pipeline import PipelineConfig

        with self._lock:
            if self._featurizer is None:
                self._featurizer = make_featurizer(self._name)
        config = PipelineConfig()
        if self._max_pixels is not None:
            config.limits = FrameLimits(max_pixels=self._max_pixels)
        return GazePipeline(featurizer=self._featurizer, config=config)

    def close(self) -> None:
        """Stop the gaze worker processes, if any."""
        if self.processes is not None:
            self.processes.close()


@dataclass
class FrameStats:
    """Counters and recent timings of one participant's frame stream."""

    received: int = 0
    ok: int = 0
    no_face: int = 0
    invalid: int = 0
    dropped: int = 0
    process_ms: deque = field(default_factory=lambda: deque(maxlen=600))
    """Server time per frame, receive -> features ready (includes waiting for a pool thread)."""
    arrivals: deque = field(default_factory=lambda: deque(maxlen=120))
    """Monotonic receive times of recent frames (for the frame rate)."""

    def fps(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        recent = [t for t in self.arrivals if now - t <= 2.0]
        if len(recent) < 2:
            return 0.0
        span = max(now - recent[0], 1e-6)
        return len(recent) / span

    def percentile_ms(self, q: float) -> float | None:
        if not self.process_ms:
            return None
        return float(np.percentile(np.fromiter(self.process_ms, float), q))

    def summary(self) -> dict[str, Any]:
        return {
            "received": self.received,
            "ok": self.ok,
            "no_face": self.no_face,
            "invalid": self.invalid,
            "dropped": self.dropped,
            "fps": round(self.fps(), 2),
            "latency_p50_ms": _round(self.percentile_ms(50)),
            "latency_p95_ms": _round(self.percentile_ms(95)),
        }


def _round(x: float | None) -> float | None:
    return None if x is None else round(x, 2)


@dataclass
class FrameOutcome:
    """What happened to one frame (sent back as the frame_ack)."""

    seq: int
    status: str
    """ok | no_face | invalid_frame | dropped"""
    reason: str = ""
    ms: float = 0.0
    features: np.ndarray | None = None


class FrameIntake:
    """Featurises one participant's frames, one at a time, and keeps the newest features.

    One frame at a time also means the participant's pipeline (and its face tracker) is
    never used by two pool threads at once."""

    def __init__(self, pipeline: Any, executor: Executor, max_bytes: int) -> None:
        self._pipeline = pipeline
        self._executor = executor
        self._max_bytes = max_bytes
        self._busy = False
        self._seq = 0
        self.stats = FrameStats()
        self.latest: np.ndarray | None = None
        """(128,) float32 features of the newest frame that had a face."""
        self.latest_at: float = -1e9
        """Monotonic time that frame was received."""
        self.latest_ms: float = 0.0
        """Server time (receive -> features) of that frame."""
        self.latest_status: str = "none"
        """Status of the newest processed frame (ok | no_face | invalid_frame)."""

    def age(self, now: float | None = None) -> float:
        """Seconds since the newest usable frame was received."""
        return (time.monotonic() if now is None else now) - self.latest_at

    def try_start(self, data: bytes) -> tuple[int, asyncio.Future | None, FrameOutcome | None]:
        """Accept a frame into work, or return an immediate outcome (dropped / invalid).

        Returns (seq, future of the featurisation or None, immediate outcome or None).
        """
        self._seq += 1
        seq = self._seq
        now = time.monotonic()
        self.stats.received += 1
        self.stats.arrivals.append(now)
        if self._busy:
            self.stats.dropped += 1
            return seq, None, FrameOutcome(seq, "dropped", "a frame was already being processed")
        if len(data) > self._max_bytes:
            self.stats.invalid += 1
            return (
                seq,
                None,
                FrameOutcome(
                    seq, "invalid_frame", f"frame of {len(data)} bytes exceeds {self._max_bytes}"
                ),
            )
        self._busy = True
        loop = asyncio.get_running_loop()
        fut = loop.run_in_executor(self._executor, self._pipeline.process, data)
        return seq, fut, None

    async def finish(self, seq: int, fut: asyncio.Future, received_at: float) -> FrameOutcome:
        """Wait for the featurisation of frame `seq` and record its result."""
        try:
            result = await fut
        except Exception as e:  # a featurizer bug must not kill the session
            result = None
            reason = f"featurizer error: {type(e).__name__}: {e}"
        finally:
            self._busy = False
        ms = (time.monotonic() - received_at) * 1000.0
        self.stats.process_ms.append(ms)
        if result is None:
            self.stats.invalid += 1
            self.latest_status = "invalid_frame"
            return FrameOutcome(seq, "invalid_frame", reason, ms)
        status = str(getattr(result, "status", "invalid_frame"))
        self.latest_status = status
        if status == "ok":
            feats = np.asarray(result.features, dtype=np.float32).reshape(-1)
            if not np.all(np.isfinite(feats)):
                self.stats.invalid += 1
                return FrameOutcome(seq, "invalid_frame", "features are not finite", ms)
            self.stats.ok += 1
            self.latest = feats
            self.latest_at = received_at
            self.latest_ms = ms
            return FrameOutcome(seq, "ok", "", ms, feats)
        if status == "no_face":
            self.stats.no_face += 1
        else:
            self.stats.invalid += 1
        return FrameOutcome(seq, status, str(getattr(result, "reason", "") or ""), ms)
