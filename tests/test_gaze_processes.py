"""settings.frame_processes: gaze pipelines in spawned worker processes
(server/live/gaze_processes.py) give the features the in-process pipeline gives, frame for
frame; a killed worker is replaced and its participants' trackers start afresh; and the live
server runs a participant's frames through them."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from gaze import GazePipeline, testing
from server.live.frames import PipelineFactory
from server.live.gaze_processes import GazeProcesses


@pytest.fixture(scope="module")
def frames() -> list[bytes]:
    # a face that moves and looks around, then a frame without one, then the face again
    out = [
        testing.jpeg(dx=4.0 * i, dy=-2.0 * i, gaze=(0.3 * (i % 3) - 0.3, 0.2), noise=3.0, seed=i)
        for i in range(6)
    ]
    out.append(testing.encode_jpeg(testing.blank_frame()))
    out.append(testing.jpeg(dx=10.0, noise=3.0, seed=9))
    return out


@pytest.fixture(scope="module")
def pool():
    procs = GazeProcesses(2, "appearance")
    yield procs
    procs.close()


def test_worker_processes_give_the_in_process_features(pool, frames):
    local = [GazePipeline("appearance"), GazePipeline("appearance")]
    remote = [pool.new(), pool.new()]  # round-robin: one pipeline in each worker
    assert remote[0]._worker is not remote[1]._worker
    for frame in frames:
        for here, there in zip(local, remote, strict=True):
            a, b = here.process(frame), there.process(frame)
            assert a.status == b.status and a.reason == b.reason
            assert a.event == b.event and a.face_box == b.face_box
            if a.ok:
                np.testing.assert_array_equal(a.features, b.features)
    assert [r.status for r in map(remote[0].process, frames[-2:])] == ["no_face", "ok"]
    # a bad frame is a result, as in process: never an exception
    bad = remote[1].process(b"\xff\xd8 not a jpeg")
    assert bad.status == "invalid_frame" and bad.reason


def test_a_killed_worker_is_replaced_and_the_tracker_starts_again(pool, frames):
    pipe = pool.new()
    assert pipe.process(frames[0]).event == "acquired"
    assert pipe.process(frames[1]).event == "tracked"
    worker = pipe._worker
    os.kill(worker._proc.pid, signal.SIGKILL)
    worker._proc.join(10)
    before = pool.respawns
    res = pipe.process(frames[2])  # the next frame starts a new worker
    assert pool.respawns == before + 1
    assert res.ok and res.event == "acquired"  # a new tracker: the face is found again
    np.testing.assert_array_equal(
        res.features, GazePipeline("appearance").process(frames[2]).features
    )


def test_a_hung_worker_is_killed_and_replaced_not_waited_on(frames, monkeypatch):
    import server.live.gaze_processes as gp

    monkeypatch.setattr(gp, "REPLY_TIMEOUT_S", 1.0)
    procs = GazeProcesses(1, "appearance")
    try:
        pipe = procs.new()
        assert pipe.process(frames[0]).ok
        hung = procs.workers[0]._proc
        os.kill(hung.pid, signal.SIGSTOP)  # alive, but never answers
        with pytest.raises(RuntimeError, match="failed"):
            pipe.process(frames[1])
        hung.join(10)
        assert not hung.is_alive() and procs.respawns == 1  # killed, not left behind
        res = pipe.process(frames[2])  # a fresh worker, a fresh tracker
        assert res.ok and res.event == "acquired"
    finally:
        procs.close()
    # closed: frames are refused, and no worker is started for them
    with pytest.raises(RuntimeError, match="shut down"):
        pipe.process(frames[0])
    assert procs.workers[0]._proc is None


def test_the_factory_uses_processes_only_for_the_shipped_pipelines():
    custom = PipelineFactory("appearance", make=lambda: "mine", processes=2)
    assert custom.processes is None and custom.new() == "mine"
    threads = PipelineFactory("appearance")
    assert threads.processes is None and isinstance(threads.new(), GazePipeline)
    procs = PipelineFactory("appearance", processes=1)
    try:
        assert procs.processes is not None
        assert procs.new().process(testing.jpeg()).ok
    finally:
        procs.close()
    assert all(w._proc is None for w in procs.processes.workers)
