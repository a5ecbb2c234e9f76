"""The viser monitor: live feed, scene geometry, projections, a running monitor over a real
SQLite store (HTTP + scene graph), and a headless-Chromium screenshot of its WebGL canvas."""

from __future__ import annotations

import shutil
import urllib.request

import numpy as np
import pytest
from typer.testing import CliRunner

from interface.domains import navigation as nav
from server.monitor import scene
from server.monitor.feed import LiveFeed

# ---------------------------------------------------------------------------- feed


def test_live_feed_tracks_episodes_per_session_and_rejects_bad_values():
    feed = LiveFeed(max_points=4)
    for t in range(6):
        feed.push(1, (0.1 * t, 0.0), t=t, goal=2, latency_ms=10.0 + t)
    feed.push(2, (0.0, 0.5), t=0)
    snap = feed.snapshot()
    goal, points, done, _ = snap.tracks[1]
    assert goal == 2 and not done
    assert [p[0] for p in points] == pytest.approx([0.2, 0.3, 0.4, 0.5])  # bounded: oldest dropped
    assert len(snap.latencies_ms) == 6 and snap.latencies_ms[-1][1] == 15.0
    feed.push(1, (0.6, 0.0), t=6, done=True, success=True)
    assert feed.snapshot().tracks[1][2:] == (True, True)
    feed.push(1, (-0.3, -0.3), t=0)  # next episode starts a fresh track
    assert feed.snapshot().tracks[1][1] == ((-0.3, -0.3),)
    version = feed.snapshot().version
    for bad in (dict(agent=(np.nan, 0.0)), dict(agent=(0.0,)), dict(agent=(0, 0), latency_ms=-1.0)):
        with pytest.raises(ValueError):
            feed.push(1, bad.pop("agent"), **bad)
    assert feed.snapshot().version == version  # nothing changed


# ---------------------------------------------------------------------------- scene


def test_wall_boxes_cover_the_navigation_wall_segments():
    boxes = scene.wall_boxes()
    assert len(boxes) == len(nav.WALL_SEGMENTS) + 4  # segments + arena border
    for b, (x1, y1, x2, y2) in zip(boxes[: len(nav.WALL_SEGMENTS)], nav.WALL_SEGMENTS, strict=True):
        cx, cy, _ = b.centre
        dx, dy, _ = b.dimensions
        assert cx - dx / 2 == pytest.approx(min(x1, x2) - nav.WALL_RADIUS)
        assert cx + dx / 2 == pytest.approx(max(x1, x2) + nav.WALL_RADIUS)
        assert cy - dy / 2 == pytest.approx(min(y1, y2) - nav.WALL_RADIUS)
        assert cy + dy / 2 == pytest.approx(max(y1, y2) + nav.WALL_RADIUS)


def test_pca_recovers_the_dominant_direction_of_128d_commands():
    rng = np.random.default_rng(0)
    direction = rng.normal(size=128)
    direction /= np.linalg.norm(direction)
    x = rng.normal(size=(500, 1)) * 5.0 * direction + rng.normal(size=(500, 128)) * 0.1
    scores, ratio = scene.pca(x, 3)
    assert scores.shape == (500, 3) and ratio[0] > 0.9 and ratio[0] >= ratio[1] >= ratio[2]
    proj = (x - x.mean(0)) @ direction
    assert abs(np.corrcoef(scores[:, 0], proj)[0, 1]) > 0.999
    cube = scene.fit_into_cube(scores, 0.5)
    assert np.abs(cube).max() == pytest.approx(0.5)
    with pytest.raises(ValueError):
        scene.pca(x[:1], 2)


def _directional_episodes(n: int, seed: int = 0):
    from interface.directional import DirectionalInterface
    from interface.rollout import rollout
    from interface.users import RecordedGazeUser

    rng = np.random.default_rng(seed)
    user = RecordedGazeUser("nav", 3, session="default")
    itf = DirectionalInterface.calibrate("nav", user, rng, samples_per_direction=20)
    return rollout("nav", itf, user, n, rng)


def test_trajectory_segments_follow_the_stored_states():
    eps = _directional_episodes(4)
    pts, cols = scene.trajectories_segments(eps, colour_by="success", time_as_height=0.5)
    assert pts.shape == (sum(e.length for e in eps), 2, 3) and cols.shape == pts.shape
    first = eps[0]
    np.testing.assert_allclose(pts[: first.length, 0, :2], first.states[:, :2])
    np.testing.assert_allclose(pts[: first.length, 1, :2], first.next_states[:, :2])
    assert np.all(np.diff(pts[: first.length, 0, 2]) > 0)  # time as height rises
    want = scene.SUCCESS_COLOUR if first.success else scene.FAILURE_COLOUR
    assert np.all(cols[0] == want)


@pytest.fixture(scope="module")
def tiny_agent(tmp_path_factory):
    import torch

    from interface.dataset import TrajectoryDataset
    from interface.orbit.config import make_config
    from interface.orbit.pretrain import pretrain

    torch.manual_seed(0)
    data = TrajectoryDataset.from_episodes(_directional_episodes(12, seed=1))
    cfg = make_config("nav", "orbit", "tiny", encoder_steps=10, value_steps=10, policy_steps=10)
    agent = pretrain(data, cfg, seed=0, progress=False)
    path = tmp_path_factory.mktemp("ckpt") / "agent.pt"
    agent.save(path)
    return agent, path


def test_episode_latents_equal_the_encoder_run_on_each_unpadded_episode(tiny_agent):
    import torch

    agent, _ = tiny_agent
    eps = _directional_episodes(5, seed=2)
    lat = scene.episode_latents(agent, eps, chunk=2)  # chunks of 2: padding differs per chunk
    assert lat.shape == (5, agent.cfg.latent_dim)
    agent.eval()
    with torch.no_grad():
        for i, e in enumerate(eps):
            mu, _, _ = agent.traj_encoder(
                torch.as_tensor(e.states)[None],
                torch.as_tensor(e.commands)[None],
                torch.as_tensor(e.rewards)[None],
            )
            np.testing.assert_allclose(lat[i], mu[0, -1].numpy(), rtol=1e-4, atol=1e-5)


# ---------------------------------------------------------------------------- running monitor


@pytest.fixture
def nav_store(tmp_path):
    from studies.store import EpisodeStore

    path = tmp_path / "m.db"
    with EpisodeStore(path) as store:
        pid = store.add_participant("recorded", "x2t-P3")
        sid = store.start_session(pid, "A", "directional")
        store.add_episodes(_directional_episodes(8), sid)
    return path


def test_monitor_serves_the_scene_and_shows_live_states(nav_store, tiny_agent):
    import numpy as np

    from server.monitor.app import Monitor, MonitorConfig
    from studies.store import EpisodeStore

    _, ckpt = tiny_agent
    feed = LiveFeed()
    mon = Monitor(
        MonitorConfig(db_url=str(nav_store), port=0, ckpt=ckpt, poll_s=60.0), feed=feed
    ).start()
    try:
        html = urllib.request.urlopen(f"http://127.0.0.1:{mon.port}/", timeout=10).read().decode()
        assert "<html" in html.lower()
        nodes = mon.server.scene._handle_from_node_name
        for name in (
            "/arena/walls/0",
            "/arena/goals/3",
            "/arena/history",
            "/commands/points",
            "/latents/points",
        ):
            assert name in nodes, name
        assert len(mon.episodes) == 8
        assert nodes["/latents/points"].points.shape == (8, 3)
        n_steps = sum(e.length for e in mon.episodes)
        assert len(nodes["/commands/points"].points) == min(n_steps, mon.cfg.max_command_points)
        assert "directional: 8 episodes" in mon._summary.content
        # Live, in-process: the server pushes states into the feed.
        for t in range(5):
            feed.push("s1", (-0.4 + 0.05 * t, 0.2), t=t, goal=0, latency_ms=40.0)
        mon._draw_live()
        assert nodes["/arena/live/feed-s1/agent"].position[:2] == pytest.approx(
            (-0.2, 0.2), abs=1e-6
        )
        # Live, other process: an episode the server is recording (status "open") in the store.
        with EpisodeStore(nav_store) as store:
            eid = store.open_episode(1, "nav", 1, 2, 128, interface_kind="directional")
            s = np.array([[0.1, 0.1], [0.15, 0.1]], np.float32)
            store.append_steps(
                eid,
                0,
                s,
                s + [0.05, 0.0],
                np.zeros((2, 128), np.float32),
                np.array([0, 0]),
                np.zeros(2, np.float32),
            )
        mon.refresh()
        assert nodes[f"/arena/live/store-{eid}/agent"].position[:2] == pytest.approx(
            (0.2, 0.1), abs=1e-6
        )
    finally:
        mon.stop()


def test_monitor_cli_rejects_missing_inputs(tmp_path):
    from server.cli import app

    res = CliRunner().invoke(app, ["monitor", "--db", str(tmp_path / "none.db"), "--seconds", "1"])
    assert res.exit_code == 2 and "no database" in res.output
    assert not (tmp_path / "none.db").exists()
    res = CliRunner().invoke(
        app, ["monitor", "--db", str(tmp_path / "none.db"), "--ckpt", str(tmp_path / "x.pt")]
    )
    assert res.exit_code == 2 and "not found" in res.output


@pytest.mark.browser
@pytest.mark.skipif(
    shutil.which("chromium") is None and not __import__("os").path.exists("/usr/bin/chromium"),
    reason="needs /usr/bin/chromium",
)
def test_monitor_renders_in_headless_chromium(nav_store, tmp_path):
    from PIL import Image

    from server.monitor.app import Monitor, MonitorConfig
    from server.monitor.screenshot import capture

    mon = Monitor(
        MonitorConfig(db_url=str(nav_store), port=0, poll_s=60.0), feed=LiveFeed()
    ).start()
    try:
        info = capture(
            f"http://127.0.0.1:{mon.port}/",
            tmp_path / "shot.png",
            width=1200,
            height=800,
            settle_s=4.0,
        )
    finally:
        mon.stop()
    assert info["webgl"] and info["canvas"][0] > 0 and info["canvas"][1] > 0
    img = np.asarray(Image.open(info["path"]).convert("RGB")).astype(np.int32)
    scene_part = img[:, : int(img.shape[1] * 0.6)]  # left of the GUI panel: the WebGL scene
    # The walls are drawn in (70, 70, 80): dark pixels in the scene mean WebGL really rendered.
    dark = np.all(np.abs(scene_part - [70, 70, 80]) < 40, axis=-1).mean()
    assert dark > 0.002, f"no wall pixels in the canvas ({dark:.4f})"
    assert scene_part.std() > 10


def test_command_projection_switches_between_3d_and_2d(nav_store):
    from server.monitor.app import Monitor, MonitorConfig

    mon = Monitor(
        MonitorConfig(db_url=str(nav_store), port=0, poll_s=60.0), feed=LiveFeed()
    ).start()
    try:
        pts3 = mon.server.scene._handle_from_node_name["/commands/points"].points.copy()
        assert np.ptp(pts3[:, 2]) > 0.1
        mon._pca_dims.value = "2-D"  # what the GUI dropdown does
        mon._draw_commands()
        pts2 = mon.server.scene._handle_from_node_name["/commands/points"].points
        assert np.ptp(pts2[:, 2]) == pytest.approx(0.0, abs=1e-3)
        assert "PCA to 2-D" in mon._command_note.content
    finally:
        mon.stop()


def test_pushing_latents_coloured_by_success_for_the_discriminator_diagnostic(tmp_path):
    """Another domain: no arena, but the latent panel embeds the episodes with a pushing
    checkpoint's encoder and colours them by success (green) / failure (red)."""
    import torch

    from interface.dataset import TrajectoryDataset
    from interface.directional import DirectionalInterface
    from interface.orbit.config import make_config
    from interface.orbit.pretrain import pretrain
    from interface.rollout import rollout
    from interface.users import SimulatedUser, paper_command_config
    from server.monitor.app import Monitor, MonitorConfig
    from studies.store import EpisodeStore

    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    user = SimulatedUser("pushing", paper_command_config("pushing", projection_seed=0))
    eps = rollout("pushing", DirectionalInterface.calibrate("pushing", user, rng), user, 6, rng)
    agent = pretrain(
        TrajectoryDataset.from_episodes(eps),
        make_config("pushing", "orbit", "tiny", encoder_steps=4, value_steps=4, policy_steps=4),
        seed=0,
        progress=False,
    )
    agent.save(tmp_path / "push.pt")
    with EpisodeStore(tmp_path / "p.db") as store:
        sid = store.start_session(
            store.add_participant("simulated", "sim"), "offline", "directional"
        )
        store.add_episodes(eps, sid)
    mon = Monitor(
        MonitorConfig(
            db_url=str(tmp_path / "p.db"),
            port=0,
            ckpt=tmp_path / "push.pt",
            domain="pushing",
            poll_s=60.0,
        ),
        feed=LiveFeed(),
    ).start()
    try:
        nodes = mon.server.scene._handle_from_node_name
        assert "/arena/walls/0" not in nodes and "/arena/history" not in nodes
        mon._latent_colour.value = "success"
        mon._draw_latents()
        cols = nodes["/latents/points"].colors
        want = np.where(
            np.array([e.success for e in eps])[:, None], scene.SUCCESS_COLOUR, scene.FAILURE_COLOUR
        )
        np.testing.assert_array_equal(cols, want)
    finally:
        mon.stop()
    with pytest.raises(ValueError, match="domain"):  # a pushing checkpoint on navigation episodes
        Monitor(MonitorConfig(db_url=str(tmp_path / "p.db"), port=0, ckpt=tmp_path / "push.pt"))
