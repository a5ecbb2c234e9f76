"""The study server end to end: FastAPI TestClient over the participant WebSocket, real JPEG
frames of a real face photo (gaze.testing), the real gaze pipeline, a real SQLite file.

Covers a full calibration, a directional episode, an ORBIT phase-B episode followed by a
fine-tuning update (and its checkpoint), the survey, resuming a link after a reconnect,
malformed messages, auth, and the rows that land in SQLite.
"""

from __future__ import annotations

import io
import json
import sqlite3
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from gaze import testing as frames
from interface.directional import DirectionalInterface
from interface.orbit.config import make_config
from interface.orbit.pretrain import pretrain
from interface.rollout import rollout
from interface.users.command_model import CommandModelConfig
from interface.users.simulated import SimulatedUser
from server.app import create_app
from server.settings import Settings
from studies.store import EpisodeStore

torch.set_num_threads(1)
TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}

# Where the irises go (image x right, y down) when the participant looks at each target.
GAZE_FOR = {"left": (-1.0, 0.0), "right": (1.0, 0.0), "top": (0.0, -1.0), "bottom": (0.0, 1.0)}


def tiny_protocol(**over) -> dict:
    """The user_study shape with tiny counts: 1 directional + 1 ORBIT fine-tuned episode."""
    proto = {
        "name": "tiny_study",
        "domain": "nav",
        "seed": 7,
        "max_steps": 12,
        "calibrate_at_start": True,
        "counterbalance": False,
        "offline_study": "offline",
        "calibration": {"frames_per_target": 3, "settle_s": 0.0},
        "phases": [
            {"id": "A", "interface": "directional", "episodes": 1, "survey": True},
            {
                "id": "B",
                "interface": "orbit",
                "episodes": 1,
                "finetune": True,
                "calibrate": "never",
                "survey": True,
            },
        ],
    }
    proto.update(over)
    return proto


@pytest.fixture(scope="module")
def jpegs() -> dict[str, bytes]:
    """One real webcam-like JPEG per gaze direction (slight head offset, sensor noise)."""
    return {
        d: frames.jpeg(dx=12, dy=-8, gaze=g, noise=2.0, seed=i)
        for i, (d, g) in enumerate(GAZE_FOR.items())
    }


@pytest.fixture(scope="module")
def offline_assets(tmp_path_factory) -> tuple[Path, list]:
    """A tiny pretrained ORBIT checkpoint and the offline episodes it was trained on."""
    rng = np.random.default_rng(0)
    user = SimulatedUser("nav", CommandModelConfig(sigma=1.0, lag_prob=0.75, projection_seed=3))
    iface = DirectionalInterface.calibrate("nav", user, rng, samples_per_direction=10)
    episodes = rollout("nav", iface, user, 8, rng)
    from interface.dataset import TrajectoryDataset

    cfg = make_config("nav", "orbit", "tiny", encoder_steps=4, value_steps=4, policy_steps=4)
    agent = pretrain(TrajectoryDataset.from_episodes(episodes), cfg, seed=0, progress=False)
    ck = tmp_path_factory.mktemp("ckpt") / "pretrained.pt"
    agent.save(ck)
    return ck, episodes


def make_client(tmp_path: Path, ckpt: Path | None, **settings) -> TestClient:
    s = Settings(
        db_url=f"sqlite:///{tmp_path / 'study.db'}",
        token=TOKEN,
        runs_dir=tmp_path / "runs",
        ckpt=ckpt,
        control_hz=40.0,
        **settings,
    )
    return TestClient(create_app(s))


def seed_offline_study(db: Path, episodes: list) -> None:
    """The expert's offline data, stored the way a live offline_collection study stores it."""
    with EpisodeStore(f"sqlite:///{db}") as store:
        from server.live.records import StudyRecords
        from studies.protocol import load_protocol

        rec = StudyRecords(store)
        proto = load_protocol("offline_collection")
        sid = store.add_study("offline", proto.model_dump(mode="json"))
        ref, _ = rec.register_participant(sid, "expert", proto)
        session = rec.ensure_block_session(ref, proto.plan(ref.order)[0])
        store.add_episodes(episodes, session)


class Participant:
    """Drives one participant WebSocket like the page does: one frame in flight."""

    def __init__(self, ws, jpegs: dict[str, bytes]) -> None:
        self.ws, self.jpegs, self.log = ws, jpegs, []
        self.pending: list[dict] = []  # received, not yet consumed by until()

    def recv(self) -> dict:
        msg = self.ws.receive_json()
        self.log.append(msg)
        self.pending.append(msg)
        return msg

    def until(self, kind: str, limit: int = 2000) -> dict:
        """The next unconsumed message of `kind` (earlier unconsumed messages are skipped)."""
        for _ in range(limit):
            for i, msg in enumerate(self.pending):
                if msg["type"] == kind:
                    del self.pending[: i + 1]
                    return msg
            self.recv()
        raise AssertionError(f"no {kind!r} message; last: {self.log[-5:]}")

    def frame(self, direction: str) -> list[dict]:
        """Send one frame and read until its ack; returns every message seen on the way."""
        self.ws.send_bytes(self.jpegs[direction])
        seen = []
        while True:
            msg = self.recv()
            seen.append(msg)
            if msg["type"] == "frame_ack":
                return seen

    def stream_until(
        self, kind: str, direction_of, limit: int = 3000, fps: float | None = None
    ) -> dict:
        """Stream frames (direction chosen per frame) until a message of `kind` arrives.

        fps paces the frames like the page does (~15/s); unpaced, the featurisation of a flood of
        frames can keep both cores busy and starve the idle-priority fine-tuning worker."""
        for _ in range(limit):
            if any(m["type"] == kind for m in self.frame(direction_of())):
                return self.until(kind)
            if fps:
                time.sleep(1.0 / fps)
        raise AssertionError(f"streamed {limit} frames without a {kind!r} message")

    def calibrate(self) -> dict:
        self.ws.send_json({"type": "calibrate"})
        target = self.until("calibration_target")["direction"]
        for _ in range(500):
            for msg in self.frame(target):
                if msg["type"] == "calibration_target":
                    target = msg["direction"]
                elif msg["type"] == "calibration_done":
                    return self.until("calibration_done")
        raise AssertionError("calibration did not finish")


def register(client: TestClient, protocol: dict, code: str = "P01") -> dict:
    r = client.post("/api/studies", json={"name": "tiny", "protocol": protocol}, headers=AUTH)
    assert r.status_code == 201, r.text
    r = client.post(
        f"/api/studies/{r.json()['id']}/participants", json={"code": code}, headers=AUTH
    )
    assert r.status_code == 201, r.text
    return r.json()


def test_full_protocol_over_websocket(tmp_path, jpegs, offline_assets):
    ckpt, offline = offline_assets
    seed_offline_study(tmp_path / "study.db", offline)
    with make_client(tmp_path, ckpt) as client:
        p = register(client, tiny_protocol())
        assert p["order"] == ["A", "B"] and p["link"].endswith(f"/p/{p['secret']}")
        with client.websocket_connect(f"/ws/participant/{p['secret']}") as ws:
            part = Participant(ws, jpegs)
            welcome = part.until("welcome")
            assert welcome["v"] == 1 and welcome["participant"] == "P01"
            assert part.until("progress")["stage"] == "calibrate"

            # 1. calibration: 4 targets x 3 face frames
            done = part.calibrate()
            assert done["n_samples"] == 12
            assert done["train_accuracy"] == 1.0  # 4 distinct gazes are separable by the ridge map
            assert part.until("progress")["stage"] == "ready"

            # 2. one directional episode, looking right all the time. One "right" frame first, so
            # the newest features are not the last calibration target's when the first tick runs.
            part.frame("right")
            ws.send_json({"type": "start"})
            start = part.until("episode_start")
            assert start["interface"] == "directional" and start["scene"]["walls"]
            end = part.stream_until("episode_end", lambda: "right")
            assert end["status"] == "complete" and 1 <= end["steps"] <= 12
            states = [m for m in part.log if m["type"] == "state"]
            assert {m["action"] for m in states} == {0}, "looking right must drive action 0 (right)"
            prog = part.until("progress")
            assert prog["stage"] == "survey" and len(prog["survey"]["likert"]) == 8

            # survey after phase A (Table III items + strategy text)
            ws.send_json(
                {
                    "type": "survey",
                    "phase": "A",
                    "likert": [4, 5, 3, 4, 2, 5, 1, 6],
                    "text": ["looked at the edges"],
                }
            )
            assert part.until("survey_saved")["phase"] == "A"
            prog = part.until("progress")
            assert prog["stage"] == "ready" and prog["phase"] == "B"

            # 3. a phase-B ORBIT episode, then a fine-tuning update in the worker
            ws.send_json({"type": "start"})
            start = part.until("episode_start")
            assert start["interface"] == "orbit"
            version0 = start["policy_version"]
            end = part.stream_until("episode_end", lambda: "top")
            assert end["status"] == "complete"
            upd = part.stream_until("policy", lambda: "top", limit=1500, fps=15)
            assert upd["ok"] is True and upd["updates"] == 1, upd
            assert all(np.isfinite(v) for v in upd["losses"].values())
            ws.send_json(
                {
                    "type": "survey",
                    "phase": "B",
                    "likert": [5, 4, 4, 5, 6, 5, 2, 5],
                    "text": ["looked at the goal"],
                }
            )
            part.until("survey_saved")
            assert part.until("progress")["stage"] == "done"
        ck = tmp_path / "runs" / "study-2" / "participant-P01" / "orbit_latest.pt"
        assert ck.is_file(), "the fine-tuned policy must be checkpointed after the update"
        from interface.orbit.agent import OrbitAgent

        tuned = OrbitAgent.load(ck)
        assert tuned.meta["finetune_updates"] == 1 and tuned.fingerprint() != version0

    # The rows in the SQLite file (read with plain sqlite3, not through our code).
    con = sqlite3.connect(tmp_path / "study.db")
    q = lambda sql: con.execute(sql).fetchall()  # noqa: E731
    sessions = q(
        "SELECT s.id, s.phase, s.interface_kind FROM sessions s JOIN participants p "
        "ON p.id = s.participant_id WHERE p.label = 'P01' ORDER BY s.id"
    )
    assert [(ph, kind) for _, ph, kind in sessions] == [("A", "directional"), ("B", "orbit")]
    ((cal_n,),) = q(
        "SELECT COUNT(*) FROM calibration_samples cs JOIN calibrations c ON c.id = "
        "cs.calibration_id "
        f"WHERE c.session_id = {sessions[0][0]}"
    )
    assert cal_n == 12
    eps = q(
        "SELECT e.session_id, e.status, e.length, e.interface_kind, "
        "(SELECT COUNT(*) FROM steps st WHERE st.episode_id = e.id) FROM episodes e "
        f"WHERE e.session_id IN ({sessions[0][0]}, {sessions[1][0]}) ORDER BY e.id"
    )
    assert [(e[1], e[3]) for e in eps] == [("complete", "directional"), ("complete", "orbit")]
    assert all(e[2] == e[4] and e[2] >= 1 for e in eps), "every step of every episode is stored"
    ((n_survey,),) = q("SELECT COUNT(*) FROM survey_responses")
    assert n_survey == 2 * 9
    ((strategy,),) = q(
        "SELECT text FROM survey_responses WHERE item LIKE 'Please describe%' ORDER BY id LIMIT 1"
    )
    assert strategy == "looked at the edges"
    # each step's command is the 128-D float32 gaze feature
    ((blob,),) = q("SELECT command FROM steps LIMIT 1")
    assert len(blob) == 4 * 128


def calibrated_client(tmp_path, jpegs, protocol=None, ckpt=None, **settings):
    """A client, a registered participant and an open, calibrated WebSocket (context managers)."""
    client = make_client(tmp_path, ckpt, **settings)
    client.__enter__()
    p = register(
        client,
        protocol
        or tiny_protocol(
            phases=[{"id": "A", "interface": "directional", "episodes": 2, "survey": False}]
        ),
    )
    return client, p


def test_reconnect_resumes_and_keeps_interrupted_episode_as_aborted(tmp_path, jpegs):
    client, p = calibrated_client(tmp_path, jpegs)
    try:
        url = f"/ws/participant/{p['secret']}"
        with client.websocket_connect(url) as ws:
            part = Participant(ws, jpegs)
            part.calibrate()
            ws.send_json({"type": "start"})
            part.until("episode_start")
            for _ in range(3):  # a few steps, then the browser goes away mid-episode
                part.stream_until("state", lambda: "left")
        with client.websocket_connect(url) as ws:  # the same link again
            part = Participant(ws, jpegs)
            prog = part.until("progress")
            # resumes in block A with nothing lost: calibration kept, no complete episode yet
            assert prog["stage"] == "ready" and prog["phase"] == "A" and prog["episodes_done"] == 0
            ws.send_json({"type": "start"})
            start = part.until("episode_start")
            assert start["episode"] == 0
            assert part.stream_until("episode_end", lambda: "bottom")["status"] == "complete"
            assert part.until("progress")["episodes_done"] == 1
    finally:
        client.__exit__(None, None, None)
    con = sqlite3.connect(tmp_path / "study.db")
    rows = con.execute(
        "SELECT status, length, seed, (SELECT COUNT(*) FROM steps s WHERE s.episode_id = e.id) "
        "FROM episodes e ORDER BY id"
    ).fetchall()
    assert [r[0] for r in rows] == ["aborted", "complete"]
    assert rows[0][1] >= 3 and rows[0][1] == rows[0][3], (
        "the aborted episode keeps the steps it had"
    )
    assert rows[0][2] != rows[1][2], "a re-run episode gets a fresh seed (attempt index)"
    ((n_cal,),) = con.execute("SELECT COUNT(*) FROM calibrations").fetchall()
    assert n_cal == 1


@pytest.mark.parametrize("frame_processes", [0, 1], ids=["frame-threads", "gaze-process"])
def test_malformed_messages_get_clear_errors_and_the_session_survives(
    tmp_path, jpegs, frame_processes
):
    # frame_processes=1: the frames (bad, empty, the calibration's) go through a gaze worker
    client, p = calibrated_client(tmp_path, jpegs, frame_processes=frame_processes)
    try:
        with client.websocket_connect(f"/ws/participant/{p['secret']}") as ws:
            part = Participant(ws, jpegs)
            part.until("progress")
            cases = [
                ("not json at all", "bad_json"),
                ("[1, 2]", "bad_message"),
                ('{"type": "launch"}', "unknown_type"),
                ('{"type": "survey", "phase": "A"}', "bad_fields"),
                ('{"type": "start", "v": 99}', "bad_version"),
                ('{"type": "start"}', "wrong_stage"),  # not calibrated yet
                ('{"type": "survey", "phase": "A", "likert": [1], "text": []}', "wrong_stage"),
                ('{"type": "reward"}', "wrong_stage"),  # automatic rewards
            ]
            for text, code in cases:
                ws.send_text(text)
                err = part.until("error")
                assert err["code"] == code, (text, err)
                assert err["message"]
            ws.send_bytes(b"\xff\xd8 this is not a jpeg")
            ack = part.until("frame_ack")
            assert ack["status"] == "invalid_frame" and ack["reason"]
            ws.send_bytes(frames.encode_jpeg(frames.blank_frame()))
            assert part.until("frame_ack")["status"] == "no_face"
            ws.send_json({"type": "ping", "t": 42})
            assert part.until("pong")["t"] == 42  # still alive and answering
            done = part.calibrate()
            assert done["n_samples"] == 12
        # the participant's frames went through a gaze worker, or the server's own pipeline
        session = client.app.state.registry.get(p["participant_id"])
        pipeline = type(session.intake._pipeline).__name__
        assert pipeline == ("RemotePipeline" if frame_processes else "GazePipeline")
        assert (client.app.state.ctx.pipelines.processes is not None) == bool(frame_processes)
    finally:
        client.__exit__(None, None, None)


def test_no_face_pauses_the_agent_and_logs_no_steps(tmp_path, jpegs):
    client, p = calibrated_client(tmp_path, jpegs, stale_features_s=0.2)
    jpegs = {**jpegs, "none": frames.encode_jpeg(frames.blank_frame())}
    try:
        with client.websocket_connect(f"/ws/participant/{p['secret']}") as ws:
            part = Participant(ws, jpegs)
            part.calibrate()
            ws.send_json({"type": "start"})
            part.until("episode_start")
            paused = part.stream_until("paused", lambda: "none")
            if "face" not in paused["reason"]:  # under load the stale timer can fire first
                assert paused["reason"] == "waiting for camera frames", paused
                part.frame("none")  # the no-face frame then tells the real cause
                paused = part.until("paused")
            assert "face" in paused["reason"], paused
            n_states = sum(m["type"] == "state" for m in part.log)
            time.sleep(0.3)
            part.frame("none")
            assert sum(m["type"] == "state" for m in part.log) == n_states, (
                "no steps while the face is lost"
            )
            part.stream_until("resumed", lambda: "right")
    finally:
        client.__exit__(None, None, None)


def test_auth_token_and_participant_links(tmp_path):
    with make_client(tmp_path, None) as client:
        assert client.get("/api/health").json()["ok"] is True
        assert client.get("/api/studies").status_code == 401
        assert (
            client.get(
                "/api/studies", headers={"Authorization": "Bearer wrong-token-xx"}
            ).status_code
            == 401
        )
        # a token in the URL is refused (it would land in logs; issue 15 item 4)
        assert client.get(f"/api/studies?token={TOKEN}").status_code == 401
        assert client.get("/api/studies", headers=AUTH).status_code == 200
        p = register(client, tiny_protocol())
        # the participant secret is no experimenter token
        assert (
            client.get(
                "/api/studies", headers={"Authorization": f"Bearer {p['secret']}"}
            ).status_code
            == 401
        )
        assert client.get(f"/api/participant/{p['secret']}").json()["code"] == "P01"
        assert client.get("/api/participant/not-a-secret").status_code == 404
        assert client.get(f"/p/{p['secret']}").status_code == 200
        with client.websocket_connect("/ws/participant/not-a-secret") as ws:
            msg = ws.receive_json()
            assert msg["type"] == "error" and msg["code"] == "unknown_link"
        # duplicate participant codes and bad protocols are refused with reasons
        sid = client.get("/api/studies", headers=AUTH).json()[0]["id"]
        r = client.post(f"/api/studies/{sid}/participants", json={"code": "P01"}, headers=AUTH)
        assert r.status_code == 409 and "already registered" in r.json()["detail"]
        r = client.post(
            "/api/studies",
            json={"name": "bad", "protocol": tiny_protocol(max_steps=-1)},
            headers=AUTH,
        )
        assert r.status_code == 422 and "max_steps" in r.json()["detail"]
        # counterbalancing: the second participant of a counterbalanced study gets B then A
        r = client.post(
            "/api/studies", json={"name": "cb", "protocol": "user_study"}, headers=AUTH
        ).json()
        orders = [
            client.post(
                f"/api/studies/{r['id']}/participants", json={"code": c}, headers=AUTH
            ).json()["order"]
            for c in ("P1", "P2", "P3")
        ]
        assert orders == [["A", "B"], ["B", "A"], ["A", "B"]]
        assert {x["name"] for x in client.get("/api/protocols", headers=AUTH).json()} >= {
            "user_study",
            "offline_collection",
        }


def test_export_contains_every_row(tmp_path, jpegs):
    client, p = calibrated_client(tmp_path, jpegs)
    try:
        with client.websocket_connect(f"/ws/participant/{p['secret']}") as ws:
            part = Participant(ws, jpegs)
            part.calibrate()
            ws.send_json({"type": "start"})
            part.until("episode_start")
            end = part.stream_until("episode_end", lambda: "left")
        sid = client.get("/api/studies", headers=AUTH).json()[0]["id"]
        live = client.get("/api/live", headers=AUTH).json()
        assert (
            live[0]["code"] == "P01"
            and live[0]["frames"]["ok"] > 12
            and live[0]["episodes_done"] == 1
        )
        r = client.get(f"/api/studies/{sid}/export", headers=AUTH)
        assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    finally:
        client.__exit__(None, None, None)
    z = zipfile.ZipFile(io.BytesIO(r.content))
    assert set(z.namelist()) >= {
        "study.json",
        "episodes.csv",
        "steps.csv",
        "surveys.csv",
        "episodes.npz",
        "calibrations.npz",
    }
    summary = json.loads(z.read("study.json"))
    assert (
        summary["participants"][0]["code"] == "P01" and summary["counts"]["steps"] == end["steps"]
    )
    steps = z.read("steps.csv").decode().strip().splitlines()
    assert len(steps) == 1 + end["steps"] and len(steps[1].split(",")) == 8 + 128
    npz = np.load(io.BytesIO(z.read("episodes.npz")))
    assert int(npz["lengths"][0]) == end["steps"]
    cal = np.load(io.BytesIO(z.read("calibrations.npz")))
    assert next(v for k, v in cal.items() if k.endswith("_features")).shape == (12, 128)


def test_key_press_rewards_end_the_episode_with_the_users_label(tmp_path, jpegs):
    proto = tiny_protocol(
        rewards={"mode": "key", "key": " "},
        max_steps=200,
        phases=[{"id": "A", "interface": "directional", "episodes": 1, "survey": False}],
    )
    client, p = calibrated_client(tmp_path, jpegs, protocol=proto)
    try:
        with client.websocket_connect(f"/ws/participant/{p['secret']}") as ws:
            part = Participant(ws, jpegs)
            part.calibrate()
            assert part.until("progress")["reward_mode"] == "key"
            ws.send_json({"type": "start"})
            part.until("episode_start")
            for _ in range(4):
                part.stream_until("state", lambda: "top")
            ws.send_json({"type": "reward"})  # the participant presses the key: "that was it"
            end = part.until("episode_end")
            assert end["success"] is True and end["status"] == "complete" and end["steps"] >= 4
            assert part.until("progress")["stage"] == "done"
    finally:
        client.__exit__(None, None, None)
    con = sqlite3.connect(tmp_path / "study.db")
    ((eid, success, length),) = con.execute("SELECT id, success, length FROM episodes").fetchall()
    rewards = [
        r for (r,) in con.execute(f"SELECT reward FROM steps WHERE episode_id = {eid} ORDER BY t")
    ]
    assert success == 1 and rewards[-1] == 1.0 and sum(rewards) == 1.0 and len(rewards) == length


@pytest.mark.slow
def test_pretraining_job_from_the_api_writes_the_study_checkpoint(tmp_path, offline_assets):
    _, offline = offline_assets
    seed_offline_study(tmp_path / "study.db", offline)
    with make_client(tmp_path, None) as client:
        sid = client.post(
            "/api/studies", json={"name": "us", "protocol": tiny_protocol()}, headers=AUTH
        ).json()["id"]
        r = client.post(f"/api/studies/{sid}/pretrain", json={"scale": "tiny"}, headers=AUTH)
        assert r.status_code == 202, r.text
        assert (
            client.post(
                f"/api/studies/{sid}/pretrain", json={"scale": "tiny"}, headers=AUTH
            ).status_code
            == 409
        )
        deadline = time.time() + 240
        while time.time() < deadline:
            job = client.get("/api/jobs", headers=AUTH).json()[0]
            if job["status"] != "running":
                break
            time.sleep(1.0)
        assert job["status"] == "done", job["log_tail"]
        ck = Path(job["out"])
        from interface.orbit.agent import OrbitAgent

        agent = OrbitAgent.load(ck)
        assert agent.meta["source_study"] == "offline" and agent.meta["n_episodes"] == len(offline)
        assert client.app.state.ctx.base_checkpoint(sid) == ck  # orbit phases of the study use it
