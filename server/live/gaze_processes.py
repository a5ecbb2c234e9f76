"""Gaze pipelines in child processes, so that featurising frames is not bound to the server's
one interpreter (settings.frame_processes > 0).

With threads (the default) decode, tracking and featurisation share the GIL with the event
loop, the store's appends and the control ticks; results/server's capacity curve shows the
server never keeping more than ~1.35 of its 2 cores busy. Here each participant's pipeline
(its face tracker keeps per-stream state) lives in one of N spawned worker processes, chosen
round-robin when the session starts; a frame thread sends the JPEG bytes down that worker's
pipe and blocks (without the GIL) until the GazeResult comes back.

A worker that dies (killed, or a crash in native code) is replaced on the next frame sent to
it; the pipelines it held are made afresh there, so those participants' trackers re-acquire
their faces (one frame answers `invalid_frame`, saying so). Nothing recorded is affected:
frames are never stored.
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing as mp
import sys
import threading
from typing import Any

log = logging.getLogger("orbit.server")


def _worker_main(conn: Any, featurizer: str, max_pixels: int | None) -> None:
    """Child: pipelines by id, made on first use; ("process", id, bytes) -> GazeResult."""
    from gaze import GazePipeline, make_featurizer
    from gaze.frames import FrameLimits
    from gaze.pipeline import PipelineConfig

    try:  # one core's worth of work per worker: no intra-op threads beside the others
        import cv2

        cv2.setNumThreads(1)
    except Exception:  # noqa: BLE001 - only a hint
        pass
    shared = make_featurizer(featurizer)
    if "torch" in sys.modules:  # a torch featurizer (itracker): one thread, as the server sets
        sys.modules["torch"].set_num_threads(1)
    pipelines: dict[int, Any] = {}
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        op = msg[0]
        if op == "stop":
            return
        if op == "drop":
            pipelines.pop(msg[1], None)
            continue
        _, pid, data = msg
        pipe = pipelines.get(pid)
        if pipe is None:
            config = PipelineConfig()
            if max_pixels is not None:
                config.limits = FrameLimits(max_pixels=max_pixels)
            pipe = pipelines[pid] = GazePipeline(featurizer=shared, config=config)
        conn.send(pipe.process(data))  # process() never raises (a bad frame is a result)


class _Worker:
    """One child process and its pipe; one request at a time (the lock)."""

    def __init__(self, index: int, featurizer: str, max_pixels: int | None) -> None:
        self.index = index
        self._args = (featurizer, max_pixels)
        self._lock = threading.Lock()
        self._conn: Any = None
        self._proc: Any = None
        self.respawns = 0

    def _spawn(self) -> None:
        ctx = mp.get_context("spawn")  # fork is unsafe in a threaded server
        parent, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_worker_main,
            args=(child, *self._args),
            daemon=True,
            name=f"orbit-gaze-{self.index}",
        )
        self._proc.start()
        child.close()
        self._conn = parent

    def request(self, msg: tuple) -> Any:
        """Send `msg`, return the reply (None for drop); a dead worker is replaced first, and
        one that dies on this request raises RuntimeError (after its replacement starts)."""
        with self._lock:
            if self._proc is None or not self._proc.is_alive():
                if self._proc is not None:
                    self.respawns += 1
                    log.warning("gaze worker %d died; starting a new one", self.index)
                self._spawn()
            try:
                self._conn.send(msg)
                return self._conn.recv() if msg[0] == "process" else None
            except (EOFError, OSError, BrokenPipeError) as e:
                self._proc.join(1.0)
                self._proc = None if not self._proc.is_alive() else self._proc
                raise RuntimeError(f"gaze worker {self.index} died: {e}") from e

    def stop(self) -> None:
        with self._lock:
            if self._proc is None:
                return
            try:
                self._conn.send(("stop",))
            except (OSError, BrokenPipeError):
                pass
            self._proc.join(5.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(5.0)
            self._conn.close()
            self._proc = None


class RemotePipeline:
    """What a participant's FrameIntake holds instead of a GazePipeline: the same `process`."""

    def __init__(self, worker: _Worker, pid: int) -> None:
        self._worker = worker
        self._pid = pid

    def process(self, frame: bytes | bytearray | memoryview) -> Any:
        return self._worker.request(("process", self._pid, bytes(frame)))

    def close(self) -> None:
        """Free this pipeline in its worker (the session ended)."""
        try:
            self._worker.request(("drop", self._pid))
        except RuntimeError:
            pass


class GazeProcesses:
    """N gaze worker processes (started on a participant's first frame) and their pipelines."""

    def __init__(self, n: int, featurizer: str, max_pixels: int | None = None) -> None:
        if n < 1:
            raise ValueError(f"frame_processes must be at least 1 here, got {n}")
        self.workers = [_Worker(i, featurizer, max_pixels) for i in range(n)]
        self._ids = itertools.count()
        self._lock = threading.Lock()

    def new(self) -> RemotePipeline:
        with self._lock:
            pid = next(self._ids)
        return RemotePipeline(self.workers[pid % len(self.workers)], pid)

    @property
    def respawns(self) -> int:
        return sum(w.respawns for w in self.workers)

    def close(self) -> None:
        for w in self.workers:
            w.stop()
