"""Recording and replay of live sessions (server/recording): real JPEG face frames
(gaze.testing) through the real server path, compared step by step.

The fixtures in tests/fixtures/*.orbitrec were recorded from a wall-clock server by
`python -m server.recording.scripted --out ...` (see docs/recording.md). A deliberate change
of the gaze pipeline, interface or environment changes what a replay produces: regenerate
them then (the replay of a fresh recording below must still match).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from server.recording.format import MAGIC, RecordingError, RecordingWriter, read_recording
from server.recording.recorder import open_recorder
from server.recording.replay import replay
from server.recording.scripted import record_scripted_session, tiny_protocol
from server.settings import Settings
from studies.protocol import parse_protocol

torch.set_num_threads(1)
FIXTURES = Path(__file__).parent / "fixtures"
REGENERATE = (
    "regenerate with: python -m server.recording.scripted --out <fixture> (docs/recording.md)"
)


def _explain(report: dict) -> str:
    lines = [
        f"{m['where']}: {m['what']} expected={m['expected']} got={m['got']}"
        for m in report["messages"]["mismatches"]
        + ((report["store"] or {}).get("mismatches") or [])
    ]
    return "\n".join(lines[:20])


@pytest.mark.parametrize("name", ["replay_directional.orbitrec", "replay_disconnect.orbitrec"])
def test_fixture_replays_exactly(name):
    path = FIXTURES / name
    assert path.stat().st_size < 1_000_000
    report = replay(path)
    assert report["match"], f"{name} no longer replays exactly ({REGENERATE}):\n{_explain(report)}"
    m, store = report["messages"], report["store"]
    assert m["steps_expected"] == m["steps_replayed"] > 20
    assert store["episodes_stored"] == store["episodes_expected"] >= 2
    assert store["steps_stored"] == store["steps_expected"] and store["calibrations_stored"] == 1
    if name == "replay_disconnect.orbitrec":
        assert report["connections"] == 2
        rec = read_recording(path)
        ends = [
            e["msg"]
            for e in rec.events
            if e["kind"] == "sent" and e["msg"]["type"] == "episode_end"
        ]
        assert ends[0]["status"] == "aborted" and all(e["status"] == "complete" for e in ends[1:])


def test_fresh_recording_replays_and_tampering_is_located(tmp_path):
    """Record a wall-clock session now (face lost for a while in episode 2: 'paused'), replay
    it exactly; then swap one frame mid-episode for a look the other way and the replay names
    the first step that differs."""
    info = record_scripted_session(tmp_path / "fresh.orbitrec", tiny_protocol(), away_every=2)
    rec = read_recording(info["path"])
    sent = [e["msg"]["type"] for e in rec.events if e["kind"] == "sent"]
    assert "paused" in sent and "resumed" in sent and sent.count("episode_end") == 2
    report = replay(info["path"])
    assert report["match"], _explain(report)

    # Tamper: from the 5th tick of the first episode on, every frame looks the opposite way.
    from server.recording.client import GazeActor

    actor = GazeActor()
    flip = {"right": "left", "left": "right", "top": "bottom", "bottom": "top"}
    ticks, tampered = 0, 0
    in_episode = False
    out = tmp_path / "tampered.orbitrec"
    w = RecordingWriter(
        out, {k: v for k, v in rec.header.items() if k not in ("kind", "format_version")}
    )
    for ev in rec.events:
        ev = dict(ev)
        if ev["kind"] == "sent" and ev["msg"]["type"] in ("episode_start", "episode_end"):
            in_episode = ev["msg"]["type"] == "episode_start"
        if ev["kind"] == "tick" and in_episode:
            ticks += 1
        payload = None
        if ev["kind"] == "frame":
            payload = rec.frame_bytes(ev)
            if in_episode and ticks >= 5 and ev["status"] == "ok" and tampered < 200:
                payload = actor.jpeg(flip[_look_of(rec, ev)])
                tampered += 1
            ev.pop("sha", None)
            ev.pop("nbytes", None)
        w.write(ev, payload)
    w.close()
    bad = replay(out)
    assert not bad["match"] and tampered > 0
    first = (bad["messages"]["mismatches"] + bad["store"]["mismatches"])[0]
    assert "episode 0 step" in first["where"], first


def _look_of(rec, ev) -> str:
    """Which way a fixture frame looks (nearest of the four rendered looks, by features)."""
    import numpy as np

    from server.recording.client import GazeActor
    from server.recording.recorder import features_from_b64

    cache = getattr(_look_of, "cache", None)
    if cache is None:
        from gaze import GazePipeline

        pipe, actor = GazePipeline(featurizer="appearance"), GazeActor()
        cache = {
            d: pipe.process(actor.jpeg(d)).features for d in ("right", "left", "top", "bottom")
        }
        _look_of.cache = cache
    f = features_from_b64(ev["features"])
    return min(cache, key=lambda d: float(np.linalg.norm(cache[d] - f)))


def test_bad_recordings_give_clear_errors(tmp_path):
    good = (FIXTURES / "replay_directional.orbitrec").read_bytes()
    cut = tmp_path / "cut.orbitrec"
    cut.write_bytes(good[: len(good) // 2])
    rec = read_recording(cut)
    assert rec.truncated and rec.events, (
        "a file cut mid-record (kill -9) keeps its complete records"
    )
    # ... and replays: the steps up to the cut match, the episode the dead server never stored is no
    # mismatch
    cut_mid_episode = tmp_path / "cut70.orbitrec"
    cut_mid_episode.write_bytes(good[: int(len(good) * 0.7)])
    report = replay(cut_mid_episode)
    assert report["match"] and report["messages"]["steps_replayed"] > 0, _explain(report)
    assert any("server killed" in w for w in report["warnings"])
    (tmp_path / "junk.orbitrec").write_bytes(b"not a recording")
    with pytest.raises(RecordingError, match="bad magic"):
        read_recording(tmp_path / "junk.orbitrec")
    (tmp_path / "v9.orbitrec").write_bytes(b"ORBITREC9\n" + good[len(MAGIC) :])
    with pytest.raises(RecordingError, match="not supported"):
        read_recording(tmp_path / "v9.orbitrec")
    with pytest.raises(RecordingError, match="cannot read"):
        read_recording(tmp_path / "missing.orbitrec")
    r = subprocess.run(
        [
            str(Path(sys.executable).with_name("orbit")),
            "replay",
            str(tmp_path / "junk.orbitrec"),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "not an ORBIT recording" in r.stderr


def test_cli_replay_json(tmp_path):
    out = tmp_path / "report.json"
    r = subprocess.run(
        [
            str(Path(sys.executable).with_name("orbit")),
            "replay",
            str(FIXTURES / "replay_directional.orbitrec"),
            "--json",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert json.loads(r.stdout)["match"] is True and json.loads(out.read_text())["match"] is True


def test_raw_frames_are_not_recorded_by_default(tmp_path):
    proto = parse_protocol({**tiny_protocol(), "record_frames": False})
    ref = SimpleNamespace(code="P1", study_id=1, index=0, order=("A",))
    ctx = SimpleNamespace(settings=Settings(runs_dir=tmp_path, token="x" * 16))
    assert open_recorder(ctx, ref, proto) is None
    assert not any(tmp_path.rglob("*.orbitrec"))
    rec = open_recorder(ctx, ref, parse_protocol(tiny_protocol()))
    assert rec is not None and rec.path.is_file()
    rec.close()
    ctx2 = SimpleNamespace(settings=Settings(runs_dir=tmp_path, token="x" * 16, record_frames=True))
    assert open_recorder(ctx2, ref, proto) is not None


def test_replay_against_a_running_server(tmp_path):
    """`orbit replay --against URL` drives an `orbit serve --control-clock client` child process;
    a wall-clock server is refused with a clear message."""
    import secrets

    from server.recording.serving import ServerProcess

    token = secrets.token_urlsafe(18)
    fixture = FIXTURES / "replay_directional.orbitrec"
    with ServerProcess(
        tmp_path / "a.db", tmp_path / "runs", token, extra=["--control-clock", "client"]
    ) as srv:
        report = replay(fixture, against=srv.base_url, token=token)
    assert report["match"], _explain(report)
    assert (
        report["store"] is None
        and report["messages"]["steps_replayed"] == report["messages"]["steps_expected"]
    )
    with ServerProcess(tmp_path / "b.db", tmp_path / "runs", token) as srv:
        r = subprocess.run(
            [
                str(Path(sys.executable).with_name("orbit")),
                "replay",
                str(fixture),
                "--against",
                srv.base_url,
                "--token",
                token,
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert r.returncode == 2 and "control_clock" in r.stderr, r.stderr[-2000:]


def test_replay_at_recorded_speed_matches_too():
    """--speed recorded keeps the original pacing (real-time load on the server); same steps."""
    path = FIXTURES / "replay_directional.orbitrec"
    rec = read_recording(path)
    span = max(e["t"] for e in rec.events) - min(e["t"] for e in rec.events)
    report = replay(path, speed="recorded")
    assert report["match"], _explain(report)
    assert report["seconds"] >= 0.8 * span


def test_orbit_phase_replays_exactly(tmp_path):
    """An ORBIT-policy phase (sampled actions from a seeded interface, no fine-tuning) is as
    deterministic as the directional one given the same checkpoint."""
    import numpy as np

    from interface.dataset import TrajectoryDataset
    from interface.directional import DirectionalInterface
    from interface.orbit.config import make_config
    from interface.orbit.pretrain import pretrain
    from interface.rollout import rollout
    from interface.users.command_model import CommandModelConfig
    from interface.users.simulated import SimulatedUser

    rng = np.random.default_rng(0)
    user = SimulatedUser("nav", CommandModelConfig(sigma=1.0, lag_prob=0.75, projection_seed=3))
    iface = DirectionalInterface.calibrate("nav", user, rng, samples_per_direction=10)
    cfg = make_config("nav", "orbit", "tiny", encoder_steps=2, value_steps=2, policy_steps=2)
    agent = pretrain(
        TrajectoryDataset.from_episodes(rollout("nav", iface, user, 4, rng)),
        cfg,
        seed=0,
        progress=False,
    )
    ckpt = tmp_path / "pretrained.pt"
    agent.save(ckpt)
    proto = tiny_protocol(
        max_steps=15,
        calibrate_at_start=False,
        survey={"likert": ["ok"], "free_text": []},
        phases=[
            {"id": "B", "interface": "orbit", "episodes": 2, "calibrate": "never", "survey": False}
        ],
    )
    info = record_scripted_session(tmp_path / "orbit.orbitrec", proto, ckpt=ckpt)
    assert len(info["episodes"]) == 2
    report = replay(info["path"], ckpt=ckpt)
    assert report["match"], _explain(report)
    assert report["store"]["steps_stored"] == report["store"]["steps_expected"] >= 2


def test_message_comparison_aligns_and_names_the_step():
    from server.recording.replay import compare_messages

    states = [{"type": "state", "t": t, "agent": [0.1 * t, 0.0], "action": 0} for t in range(1, 6)]
    exp = [
        {"type": "episode_start", "episode": 0},
        *states,
        {"type": "episode_end", "episode": 0, "steps": 5},
    ]
    got = [dict(m) for m in exp]
    got.insert(3, {"type": "paused", "reason": "face not found"})  # one extra message
    got[5] = {**got[5], "action": 2}  # step 4 acted differently
    found, total = compare_messages(exp, got, 0, 50)
    assert total == 2
    assert found[0].what == "extra in replay" or found[1].what == "extra in replay"
    step = next(m for m in found if m.what == "action")
    assert step.where.endswith("episode 0 step 4") and (step.expected, step.got) == (
        {"action": 0},
        {"action": 2},
    )
    assert compare_messages(exp, [dict(m) for m in exp], 0, 50) == ([], 0)
