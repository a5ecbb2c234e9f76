"""Gaze pipelines in child processes, so that featurising frames is not bound to the server's
one interpreter (settings.frame_processes > 0).

With threads (the default) decode, tracking and featurisation share the GIL with the event
loop, the store's appends and the control ticks; results/server's capacity curve shows the
server never keeping more than ~1.35 of its 2 cores busy. Here each participant's pipeline
(its face tracker keeps per-stream state) lives in one of N spawned worker processes, chosen
round-robin when the session starts; a frame thread sends the JPEG bytes down that worker's
pipe and blocks (without the GIL) until the GazeResult comes back.

A worker that dies (killed, or a crash in native code) is replaced on the next frame sent to
it, and one that does not answer within `REPLY_TIMEOUT_S` is killed and replaced the same way:
the pipelines it held are made afresh there, so those participants' trackers re-acquire their
faces. The frame in work when a worker dies or hangs answers `invalid_frame` (the session
says why); a worker killed between frames costs no frame. Nothing recorded is affected: frames
are never stored.
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing as mp
import os
import sys
import threading
from pathlib import Path
from typing import Any

log = logging.getLogger("orbit.server")

REPLY_TIMEOUT_S = 10.0
"""A worker that takes longer than this over one frame (~2-5 ms normally; a first frame waits
for the worker's imports, well under a second) is taken for hung: killed and replaced, so that
it cannot hold the frame threads every participant shares."""


def process_cpu_s(pid: int | None) -> float:
    """CPU seconds (user + system) of process `pid` so far, from /proc (0 if none or gone)."""
    if pid is None:
        return 0.0
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def _worker_main(conn: Any, featurizer: str, max_pixels: int | None) -> None:
    """Child: pipelines by id, made on first use; ("process", pipe_id, bytes) -> GazeResult."""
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
        if msg[0] == "stop":
            return
        _, pipe_id, data = msg
        pipe = pipelines.get(pipe_id)
        if pipe is None:
            config = PipelineConfig()
            if max_pixels is not None:
                config.limits = FrameLimits(max_pixels=max_pixels)
            pipe = pipelines[pipe_id] = GazePipeline(featurizer=shared, config=config)
        conn.send(pipe.process(data))  # process() never raises (a bad frame is a result)


class _Worker:
    """One child process and its pipe; one request at a time (the lock)."""

    def __init__(self, index: int, featurizer: str, max_pixels: int | None) -> None:
        self.index = index
        self._args = (featurizer, max_pixels)
        self._lock = threading.Lock()
        self._conn: Any = None
        self._proc: Any = None
        self._closed = False
        self.respawns = 0

    def start(self) -> None:
        """Spawn the child now (it imports gaze while the server starts up)."""
        with self._lock:
            if self._proc is None and not self._closed:
                self._spawn()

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

    def _discard(self) -> None:
        """Kill the child (dead, hung or unwanted) and forget it; the lock is held."""
        if self._proc is not None:
            if self._proc.is_alive():
                self._proc.kill()
            self._proc.join(5.0)
        if self._conn is not None:
            self._conn.close()
        self._proc = self._conn = None

    def process(self, pipe_id: int, data: bytes) -> Any:
        """The GazeResult of pipeline `pipe_id` on one frame. A worker found dead is replaced
        first; one that dies or hangs on this frame is discarded (the next frame starts its
        replacement) and this call raises RuntimeError (the frame intake answers
        invalid_frame)."""
        with self._lock:
            if self._closed:
                raise RuntimeError("the gaze workers are shut down")
            if self._proc is not None and not self._proc.is_alive():
                self.respawns += 1
                log.warning("gaze worker %d died; starting a new one", self.index)
                self._discard()
            if self._proc is None:
                self._spawn()
            try:
                self._conn.send(("process", pipe_id, data))
                if not self._conn.poll(REPLY_TIMEOUT_S):
                    raise TimeoutError(f"no answer in {REPLY_TIMEOUT_S:.0f} s")
                return self._conn.recv()
            except (EOFError, OSError) as e:  # OSError: BrokenPipeError, TimeoutError, ...
                log.warning("gaze worker %d failed on a frame (%s); discarding it", self.index, e)
                self.respawns += 1
                self._discard()
                raise RuntimeError(f"gaze worker {self.index} failed: {e}") from e

    def cpu_s(self) -> float:
        """CPU seconds (user + system) of the current child so far (0 when none); Linux."""
        with self._lock:
            pid = self._proc.pid if self._proc is not None else None
        return process_cpu_s(pid)

    def stop(self) -> None:
        """Stop the child (asked first, killed if it does not go) and refuse later frames. A
        request in flight holds the lock for at most REPLY_TIMEOUT_S."""
        with self._lock:
            self._closed = True
            if self._proc is None:
                return
            try:
                self._conn.send(("stop",))
                self._proc.join(5.0)
            except OSError:
                pass
            self._discard()


class RemotePipeline:
    """What a participant's FrameIntake holds instead of a GazePipeline: the same `process`."""

    def __init__(self, worker: _Worker, pipe_id: int) -> None:
        self._worker = worker
        self.pipe_id = pipe_id

    def process(self, frame: bytes | bytearray | memoryview) -> Any:
        return self._worker.process(self.pipe_id, bytes(frame))


class GazeProcesses:
    """N gaze worker processes (spawned at construction) and the participants' pipelines."""

    def __init__(self, n: int, featurizer: str, max_pixels: int | None = None) -> None:
        if n < 1:
            raise ValueError(f"frame_processes must be at least 1 here, got {n}")
        self.workers = [_Worker(i, featurizer, max_pixels) for i in range(n)]
        self._ids = itertools.count()
        self._lock = threading.Lock()
        for w in self.workers:
            w.start()

    def new(self) -> RemotePipeline:
        """A pipeline for one participant, in the next worker round-robin."""
        with self._lock:
            pipe_id = next(self._ids)
        return RemotePipeline(self.workers[pipe_id % len(self.workers)], pipe_id)

    @property
    def respawns(self) -> int:
        """Workers replaced so far (dead, or hung on a frame)."""
        return sum(w.respawns for w in self.workers)

    def cpu_s(self) -> float:
        """CPU seconds of the current workers so far (benchmarks/bench_server.py)."""
        return sum(w.cpu_s() for w in self.workers)

    def close(self) -> None:
        for w in self.workers:
            w.stop()
