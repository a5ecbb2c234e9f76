"""Live-session parts on their own: the fine-tuning worker's failure path and atomic swap,
and frame dropping (one frame in work, later ones dropped, not queued)."""

from __future__ import annotations

import asyncio
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

from gaze import GazePipeline
from gaze import testing as frames
from interface.dataset import TrajectoryDataset
from interface.directional import DirectionalInterface
from interface.orbit.agent import OrbitAgent
from interface.orbit.config import make_config
from interface.orbit.pretrain import pretrain
from interface.rollout import rollout
from interface.users.command_model import CommandModelConfig
from interface.users.simulated import SimulatedUser
from server.live.finetune import OfflineSource, ParticipantPolicy, ProcessWorker
from server.live.frames import FrameIntake

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def agent_and_data(tmp_path_factory):
    rng = np.random.default_rng(1)
    user = SimulatedUser("nav", CommandModelConfig(projection_seed=5))
    iface = DirectionalInterface.calibrate("nav", user, rng, samples_per_direction=10)
    episodes = rollout("nav", iface, user, 8, rng)
    data = TrajectoryDataset.from_episodes(episodes)
    cfg = make_config("nav", "orbit", "tiny", encoder_steps=4, value_steps=4, policy_steps=4)
    ck = tmp_path_factory.mktemp("ck") / "base.pt"
    pretrain(data, cfg, seed=0, progress=False).save(ck)
    return ck, data, episodes


def test_failed_update_keeps_last_good_policy_and_a_good_one_swaps_atomically(
    tmp_path, agent_and_data
):
    """In-process worker (ThreadWorker) so the test can look inside; the server e2e test uses
    the default process worker."""
    ck, data, episodes = agent_and_data
    pool = ThreadPoolExecutor(1)
    part_ck = tmp_path / "p" / "orbit_latest.pt"

    async def scenario():
        pol = ParticipantPolicy(ck, part_ck, data, finetune=True, executor=pool)
        v0 = pol.interface_for_next_episode().version
        # A NaN command (e.g. a corrupt feature) makes the real update produce NaN.
        bad = episodes[0]
        bad = type(bad)(**{**bad.__dict__, "commands": np.full_like(bad.commands, np.nan)})
        rec = await pol.submit(bad)
        assert not rec.ok and "non-finite" in rec.error
        assert pol.updates_done == 0 and not part_ck.exists(), (
            "nothing checkpointed from a failed update"
        )
        assert pol.interface_for_next_episode().version == v0, "the acting policy is unchanged"
        w = pol.worker._trainers[pol.key].finetuner.agent.state_dict()
        assert all(torch.isfinite(t).all() for t in w.values() if t.is_floating_point()), (
            "rolled back"
        )
        # Finite but absurd features (1e30) make the real update itself overflow to NaN.
        huge = type(bad)(**{**bad.__dict__, "commands": np.full_like(bad.commands, 1e30)})
        rec = await pol.submit(huge)
        assert not rec.ok and "non-finite" in rec.error, rec
        assert pol.interface_for_next_episode().version == v0 and pol.updates_done == 0
        # A good update afterwards works: the fine-tuner was rebuilt without the bad episode.
        mid_episode = pol.interface  # an episode in progress keeps its policy until the next start
        rec = await pol.submit(episodes[1])
        assert rec.ok, rec.error
        assert mid_episode.version == v0, "no swap in the middle of an episode"
        v1 = pol.interface_for_next_episode().version
        assert v1 != v0 and pol.updates_done == 1
        return v1

    v1 = asyncio.run(scenario())
    assert OrbitAgent.load(part_ck).meta["finetune_updates"] == 1
    # A restart resumes from the participant's checkpoint, not the base one.
    resumed = ParticipantPolicy(
        ck, part_ck, data, finetune=True, executor=pool, online_history=episodes[1:2]
    )
    assert resumed.resumed_from == str(part_ck) and resumed.updates_done == 1
    assert resumed.interface_for_next_episode().version == v1
    assert resumed.n_online == 1
    pool.shutdown()


class GatedPipeline:
    """The real gaze pipeline, held at a gate so a frame is still 'in work' when the next
    arrives."""

    def __init__(self) -> None:
        self.inner = GazePipeline(featurizer="appearance")
        self.gate = threading.Event()

    def process(self, data):
        self.gate.wait(5)
        return self.inner.process(data)


def test_frames_arriving_during_processing_are_dropped_not_queued():
    pipe = GatedPipeline()
    pool = ThreadPoolExecutor(2)
    jpeg = frames.jpeg(gaze=(0.5, 0.0))

    async def scenario():
        intake = FrameIntake(pipe, pool, max_bytes=1_000_000)
        seq1, fut, out = intake.try_start(jpeg)
        assert fut is not None and out is None
        outcomes = [intake.try_start(jpeg)[2] for _ in range(3)]
        assert [o.status for o in outcomes] == ["dropped"] * 3
        pipe.gate.set()
        first = await intake.finish(seq1, fut, 0.0)
        assert first.status == "ok" and first.features.shape == (128,)
        big = intake.try_start(b"\xff" * 2_000_000)[2]
        assert big.status == "invalid_frame" and "exceeds" in big.reason
        seq, fut, out = intake.try_start(jpeg)  # free again after the first finished
        assert out is None and (await intake.finish(seq, fut, 0.0)).status == "ok"
        return intake.stats

    stats = asyncio.run(scenario())
    assert (stats.received, stats.dropped, stats.ok, stats.invalid) == (6, 3, 2, 1)
    pool.shutdown()


def test_process_worker_updates_and_checkpoints(tmp_path, agent_and_data):
    """The default worker: a separate nice'd process loading the offline data itself (npz)."""
    ck, data, episodes = agent_and_data
    npz = tmp_path / "offline.npz"
    data.save_npz(str(npz))
    pool = ThreadPoolExecutor(1)
    worker = ProcessWorker()
    try:

        async def scenario():
            pol = ParticipantPolicy(
                ck,
                tmp_path / "p.pt",
                OfflineSource(npz=str(npz)),
                finetune=True,
                executor=pool,
                worker=worker,
                key="p",
            )
            v0 = pol.interface_for_next_episode().version
            rec = await pol.submit(episodes[2])
            assert rec.ok and rec.index == 1 and np.isfinite(list(rec.losses.values())).all(), rec
            assert pol.interface_for_next_episode().version != v0

        asyncio.run(scenario())
        assert OrbitAgent.load(tmp_path / "p.pt").meta["finetune_updates"] == 1
    finally:
        worker.close()
        pool.shutdown()


def test_serve_with_monitor_pushes_every_live_state_into_the_viser_monitor(tmp_path):
    """`orbit serve --monitor-port` (Settings.monitor_port): the viser monitor runs in the
    server process, and one directional episode played over the participant WebSocket (real
    JPEG frames, real gaze pipeline) lands in the monitor's live feed point by point; its
    redraw puts the agent where the last state said. The episode's row was open while it ran."""
    import urllib.request

    from fastapi.testclient import TestClient
    from test_server import GAZE_FOR, TOKEN, Participant, register, tiny_protocol

    from server.app import create_app
    from server.recording.serving import free_port
    from server.settings import Settings

    jpegs = {
        d: frames.jpeg(dx=12, dy=-8, gaze=g, noise=2.0, seed=i)
        for i, (d, g) in enumerate(GAZE_FOR.items())
    }
    port = free_port()
    settings = Settings(
        db_url=f"sqlite:///{tmp_path / 'm.db'}",
        token=TOKEN,
        runs_dir=tmp_path / "runs",
        control_hz=40.0,
        monitor_port=port,
    )
    proto = tiny_protocol(
        offline_study=None,
        max_steps=10,
        phases=[{"id": "A", "interface": "directional", "episodes": 1, "survey": False}],
    )
    with TestClient(create_app(settings)) as client:
        mon = client.app.state.monitor
        assert mon is not None and mon.port == port
        assert (
            "<html"
            in urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10)
            .read()
            .decode()
            .lower()
        )
        mon.feed.clear()
        p = register(client, proto)
        with client.websocket_connect(f"/ws/participant/{p['secret']}") as ws:
            part = Participant(ws, jpegs)
            part.calibrate()
            part.until("progress")
            ws.send_json({"type": "start"})
            part.until("episode_start")
            store = client.app.state.ctx.store
            assert store.episode_ids(status="open"), "the episode's row is opened when it starts"
            end = part.stream_until("episode_end", lambda: "right")
        states = [m for m in part.log if m["type"] == "state"]
        assert end["status"] == "complete" and len(states) == end["steps"] >= 1
        # codes repeat across studies: the feed keys tracks by study and code
        key = f"study{client.app.state.ctx.records.study_by_name('tiny')['id']}-P01"
        track = mon.feed.snapshot().tracks[key]
        goal, points, done, success = track
        assert (
            done and success == end["success"] and goal == store.get_episode(end["episode_id"]).goal
        )
        assert np.allclose(points, [m["agent"] for m in states], atol=1e-6), "every state, in order"
        assert store.episode_ids(status="open") == [] and store.get_episode(
            end["episode_id"]
        ).length == len(states)
        mon._draw_live()
        agent = mon.server.scene._handle_from_node_name[f"/arena/live/feed-{key}/agent"]
        assert agent.position[:2] == pytest.approx(states[-1]["agent"], abs=1e-6)
    assert not mon._thread.is_alive(), "the monitor stops with the server"
