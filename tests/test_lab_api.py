"""What the experimenter and participant pages of issue 16 rely on, through the real app
(FastAPI TestClient, real SQLite, real gaze pipeline on webcam-like JPEGs): pretraining from
an offline study of any name, phase B without a policy, calibration validation, custom
protocols, and the small defects (empty export, /p/, favicon, server stop reason).
The pages themselves are walked in a real browser in tests/test_browser_lab.py."""

from __future__ import annotations

import io
import re
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from gaze import testing as frames
from interface.dataset import TrajectoryDataset
from server.app import create_app
from server.settings import Settings
from studies.protocol import ProtocolError, parse_protocol, parse_protocol_text

TOKEN = "lab-api-token-0123"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
GAZE_FOR = {"left": (-1.0, 0.0), "right": (1.0, 0.0), "top": (0.0, 1.0), "bottom": (0.0, -1.0)}
EXCEPTION_NAME = re.compile(r"\b[A-Z][A-Za-z]*(Error|Exception)\b|Traceback")
CLASS_PREFIX = re.compile(r"[A-Z][A-Za-z]*(Error|Exception):")


@pytest.fixture(scope="module")
def jpegs() -> dict[str, bytes]:
    """One webcam-like JPEG per gaze direction (the real featuriser reads them)."""
    return {
        d: frames.jpeg(dx=12, dy=-8, gaze=frames.image_gaze(g), noise=2.0, seed=i)
        for i, (d, g) in enumerate(GAZE_FOR.items())
    }


def client_for(tmp_path: Path, **settings) -> TestClient:
    s = Settings(
        db_url=f"sqlite:///{tmp_path / 'lab.db'}",
        token=TOKEN,
        runs_dir=tmp_path / "runs",
        control_hz=40.0,
        inter_episode_s=0.0,
        finetune_process=False,
        **settings,
    )
    return TestClient(create_app(s))


def protocol(**over) -> dict:
    p = {
        "name": "lab_api",
        "max_steps": 8,
        "calibration": {"frames_per_target": 2, "settle_s": 0.0},
        "phases": [{"id": "A", "interface": "directional", "episodes": 1, "survey": False}],
    }
    p.update(over)
    return p


def orbit_protocol() -> dict:
    return protocol(
        phases=[
            {"id": "A", "interface": "directional", "episodes": 1, "survey": False},
            {"id": "B", "interface": "orbit", "episodes": 1, "finetune": True, "survey": False},
        ]
    )


def register(client: TestClient, name: str, proto: dict | str, code: str = "P1") -> dict:
    r = client.post("/api/studies", json={"name": name, "protocol": proto}, headers=AUTH)
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    r = client.post(f"/api/studies/{sid}/participants", json={"code": code}, headers=AUTH)
    assert r.status_code == 201, r.text
    return {**r.json(), "study_id": sid}


class Page:
    """The participant page's side of the WebSocket: one frame in flight, gaze on request."""

    def __init__(self, ws, jpegs: dict[str, bytes]) -> None:
        self.ws, self.jpegs, self.log = ws, jpegs, []

    def recv(self) -> dict:
        m = self.ws.receive_json()
        self.log.append(m)
        return m

    def until(self, pred, look: str = "right", limit: int = 3000) -> dict:
        """Stream frames looking at `look` (or at the shown calibration target) until a message
        for which pred(message) holds."""
        target = None
        for _ in range(limit):
            self.ws.send_bytes(self.jpegs[target or look])
            while True:
                m = self.recv()
                if m["type"] == "calibration_target":
                    target = m["direction"]
                if m["type"] == "calibration_done":
                    target = None
                if pred(m):
                    return m
                if m["type"] == "frame_ack":
                    break
        raise AssertionError(f"no such message; last: {self.log[-5:]}")

    def wait(self, pred, limit: int = 200) -> dict:
        """Read (sending nothing) until pred holds."""
        for _ in range(limit):
            m = self.recv()
            if pred(m):
                return m
        raise AssertionError(f"no such message; last: {self.log[-5:]}")


def kind(k: str, **fields):
    return lambda m: m["type"] == k and all(m.get(f) == v for f, v in fields.items())


def play_offline(client: TestClient, jpegs, name: str, episodes: int) -> None:
    """An offline study of `name` (no magic name) with `episodes` complete episodes."""
    reg = register(
        client,
        name,
        protocol(
            name="lab_offline",
            phases=[
                {"id": "collect", "interface": "directional", "episodes": episodes, "survey": False}
            ],
        ),
        code="E1",
    )
    with client.websocket_connect(f"/ws/participant/{reg['secret']}") as ws:
        page = Page(ws, jpegs)
        page.wait(kind("progress"))
        ws.send_json({"type": "calibrate"})
        page.until(kind("calibration_done"))
        for _ in range(episodes):
            page.until(kind("progress", stage="ready"))
            ws.send_json({"type": "start"})
            page.until(kind("episode_end", status="complete"))
        page.until(kind("progress", stage="done"))


# ---- defect 1: pretraining from a source study of any name -------------------------------------
def test_pretraining_takes_the_source_study_from_the_request_and_counts_its_episodes(
    tmp_path, jpegs
):
    with client_for(tmp_path) as client:
        play_offline(client, jpegs, "expert_pool_7", episodes=2)
        sid = client.post(
            "/api/studies", json={"name": "main_b", "protocol": orbit_protocol()}, headers=AUTH
        ).json()["id"]
        studies = {s["name"]: s for s in client.get("/api/studies", headers=AUTH).json()}
        assert studies["expert_pool_7"]["complete_episodes"] == 2
        assert studies["expert_pool_7"]["complete_steps"] > 0
        assert studies["main_b"]["complete_episodes"] == 0
        # No source named and none in the protocol: says what to do (no magic study name).
        r = client.post(f"/api/studies/{sid}/pretrain", json={"scale": "tiny"}, headers=AUTH)
        assert r.status_code == 422 and "source_study" in r.json()["detail"]
        # A study without complete episodes is refused before any job starts.
        r = client.post(
            f"/api/studies/{sid}/pretrain",
            json={"scale": "tiny", "source_study": "main_b"},
            headers=AUTH,
        )
        assert r.status_code == 422 and "no complete episodes" in r.json()["detail"]
        assert client.get("/api/jobs", headers=AUTH).json() == []
        detail = client.get(f"/api/studies/{sid}", headers=AUTH).json()
        assert detail["policy"]["needed"] and not detail["policy"]["ready"]
        assert "no ORBIT checkpoint" in detail["policy"]["problem"]


# ---- defect 2: phase B without a policy ----------------------------------------------------------
def test_phase_b_without_a_policy_waits_for_the_experimenter_then_resumes(
    tmp_path, jpegs, tiny_checkpoint
):
    with client_for(tmp_path) as client:
        play_offline(client, jpegs, "any_offline_name", episodes=1)
        reg = register(client, "needs_policy", orbit_protocol())
        with client.websocket_connect(f"/ws/participant/{reg['secret']}") as ws:
            page = Page(ws, jpegs)
            page.wait(kind("progress"))
            ws.send_json({"type": "calibrate"})
            page.until(kind("calibration_done"))
            page.until(kind("progress", stage="ready"))
            ws.send_json({"type": "start"})
            page.until(kind("episode_end", status="complete"))
            prog = page.until(kind("progress", stage="ready", phase="B"))
            assert prog["blocked"] is True  # the page shows "please wait for the experimenter"
            live = client.get("/api/live", headers=AUTH).json()
            (me,) = [s for s in live if s["code"] == "P1"]
            assert "no ORBIT checkpoint" in me["blocked"]  # the experimenter is told why
            ws.send_json({"type": "start"})  # a start anyway: refused in plain words
            err = page.wait(kind("error"))
            assert err["code"] == "policy_unavailable" and not EXCEPTION_NAME.search(err["message"])
            # The experimenter's pretraining job puts the checkpoint (and what it was trained
            # on) where the study looks; the page's next hello finds the policy ready.
            out = tmp_path / "runs" / f"study-{reg['study_id']}"
            out.mkdir(parents=True, exist_ok=True)
            (out / "pretrained.pt").write_bytes(tiny_checkpoint.read_bytes())
            (out / "pretrained.json").write_text('{"source_study": "any_offline_name"}')
            ws.send_json({"type": "hello"})
            prog = page.wait(kind("progress"))
            assert prog["stage"] == "ready" and "blocked" not in prog
            ws.send_json({"type": "start"})
            start = page.wait(kind("episode_start"), limit=500)
            assert start["interface"] == "orbit"
            page.until(kind("episode_end", status="complete"))
            # Fine-tuning found its offline half in the study the policy was pretrained on.
            upd = page.until(kind("policy"))
            assert upd["ok"], upd


def test_server_errors_reach_the_participant_without_exception_class_names(tmp_path, jpegs):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x80\x02 not a torch file" + bytes(300))
    with client_for(tmp_path, ckpt=garbage) as client:
        reg = register(
            client,
            "corrupt",
            protocol(phases=[{"id": "B", "interface": "orbit", "episodes": 1, "survey": False}]),
        )
        with client.websocket_connect(f"/ws/participant/{reg['secret']}") as ws:
            page = Page(ws, jpegs)
            page.wait(kind("progress"))
            ws.send_json({"type": "calibrate"})
            page.until(kind("calibration_done"))
            page.until(kind("progress", stage="ready"))
            ws.send_json({"type": "start"})
            err = page.until(kind("error"))
            assert (
                err["code"] == "policy_unavailable"
                and "not a readable torch checkpoint" in (err["message"])
            )
            ws.send_json({"type": "hello"})
            prog = page.wait(kind("progress"))
            assert prog["blocked"] is True  # waits until the checkpoint file changes
            live = client.get("/api/live", headers=AUTH).json()
            assert (
                "not a readable torch checkpoint" in live[0]["blocked"]
            )  # said to the experimenter
        # The detail is for the experimenter's console: no message is "SomeError: ..." any more
        # (the page shows participants a plain text for these codes, tests/test_browser_lab.py).
        assert not [m for m in page.log if CLASS_PREFIX.match(m.get("message", ""))]


def test_a_second_start_while_the_first_is_starting_is_busy_not_an_error_over_the_episode(
    tmp_path, jpegs
):
    with client_for(tmp_path) as client:
        reg = register(client, "double", protocol(max_steps=200))
        with client.websocket_connect(f"/ws/participant/{reg['secret']}") as ws:
            page = Page(ws, jpegs)
            page.wait(kind("progress"))
            ws.send_json({"type": "calibrate"})
            page.until(kind("calibration_done"))
            page.until(kind("progress", stage="ready"))
            ws.send_json({"type": "start"})
            ws.send_json({"type": "start"})
            page.until(kind("episode_start"))
            err = page.until(kind("error"))
            assert err["code"] in ("busy", "wrong_stage"), err
            assert sum(m["type"] == "episode_start" for m in page.log) == 1


# ---- calibration validation ----------------------------------------------------------------------
def validated(min_accuracy: float | None) -> dict:
    return protocol(
        calibration={
            "frames_per_target": 2,
            "settle_s": 0.0,
            "validation": ["left", "right", "top", "bottom"],
            "validation_frames": 2,
            "min_accuracy": min_accuracy,
        }
    )


def test_calibration_validation_records_the_decoded_accuracy(tmp_path, jpegs):
    """Looking at each validation target (the page's real JPEGs, the real featuriser): the
    decoded accuracy is sent, stored with the calibration and shown in Live sessions."""
    with client_for(tmp_path) as client:
        reg = register(client, "val", validated(0.75))
        with client.websocket_connect(f"/ws/participant/{reg['secret']}") as ws:
            page = Page(ws, jpegs)
            page.wait(kind("progress"))
            ws.send_json({"type": "calibrate"})
            done = page.until(kind("calibration_done"))
            targets = [m for m in page.log if m["type"] == "calibration_target"]
            assert [t.get("validation", False) for t in targets] == [False] * 4 + [True] * 4
            assert done["accepted"] and done["validation_accuracy"] >= 0.75, done
            page.until(kind("progress", stage="ready"))
        live = client.get("/api/live", headers=AUTH).json()[0]
        assert live["calibration"]["validation"]["accuracy"] == done["validation_accuracy"]
        rec = client.app.state.ctx.store.get_calibration(done["calibration_id"])
        assert rec.params["validation"]["accuracy"] == done["validation_accuracy"]
        assert rec.params["validation"]["n_samples"] == 8 and len(rec.features) == 8


def test_calibration_below_min_accuracy_is_stored_rejected_and_asks_again(tmp_path, jpegs):
    """The participant looks right throughout the validation: 1 of 4 targets decodes right,
    below min_accuracy, so the calibration is kept as rejected and the stage stays calibrate."""
    with client_for(tmp_path) as client:
        reg = register(client, "val_low", validated(0.9))
        with client.websocket_connect(f"/ws/participant/{reg['secret']}") as ws:
            page = Page(ws, jpegs)
            page.wait(kind("progress"))
            ws.send_json({"type": "calibrate"})
            target = None
            for _ in range(400):  # calibration targets followed, validation targets not
                look = target if target and not in_validation(page) else "right"
                ws.send_bytes(jpegs[look])
                m = None
                while m is None or m["type"] != "frame_ack":
                    m = page.recv()
                    if m["type"] == "calibration_target":
                        target = m["direction"]
                if any(x["type"] == "calibration_done" for x in page.log):
                    break
            i = next(i for i, x in enumerate(page.log) if x["type"] == "calibration_done")
            done = page.log[i]
            assert done["accepted"] is False and done["validation_accuracy"] < 0.9, done
            # (the progress that follows came before the frame's ack)
            prog = next(x for x in page.log[i:] if x["type"] == "progress")
            assert prog["stage"] == "calibrate"
            ws.send_json({"type": "start"})
            assert page.wait(kind("error"))["code"] == "wrong_stage"
        store = client.app.state.ctx.store
        from studies.store.models import Calibration

        with store.engine.connect() as conn:
            kinds = [r[0] for r in conn.execute(Calibration.__table__.select()).all()]
        assert len(kinds) == 1
        live = client.get("/api/live", headers=AUTH).json()[0]
        assert live["calibration"]["accepted"] is False


def in_validation(page: Page) -> bool:
    last = [m for m in page.log if m["type"] == "calibration_target"]
    return bool(last) and bool(last[-1].get("validation"))


def test_a_cancelled_calibration_stores_nothing(tmp_path, jpegs):
    with client_for(tmp_path) as client:
        reg = register(client, "cancel", protocol())
        with client.websocket_connect(f"/ws/participant/{reg['secret']}") as ws:
            page = Page(ws, jpegs)
            page.wait(kind("progress"))
            ws.send_json({"type": "calibrate"})
            page.wait(kind("calibration_target"))
            ws.send_json({"type": "cancel"})
            page.wait(kind("calibration_cancelled"))
            assert page.wait(kind("progress"))["stage"] == "calibrate"
            ws.send_json({"type": "cancel"})
            assert page.wait(kind("error"))["code"] == "wrong_stage"
        assert client.app.state.ctx.records.latest_calibration_id(reg["participant_id"]) is None


def test_min_accuracy_needs_validation_targets():
    with pytest.raises(ProtocolError, match="min_accuracy needs validation targets"):
        parse_protocol(protocol(calibration={"min_accuracy": 0.5}))


# ---- custom protocols ----------------------------------------------------------------------------
GOOD_TOML = """
name = "pasted_one"
title = "Pasted"
max_steps = 10
[[phases]]
id = "A"
interface = "directional"
episodes = 2
"""


def test_protocol_text_is_checked_with_the_same_errors_as_the_api(tmp_path):
    with client_for(tmp_path) as client:
        r = client.post("/api/protocols/check", json={"text": GOOD_TOML}, headers=AUTH)
        assert r.status_code == 200, r.text
        assert r.json()["name"] == "pasted_one" and r.json()["total_episodes"] == 2
        # What the page then posts creates the study.
        doc = r.json()["protocol"]
        assert (
            client.post(
                "/api/studies", json={"name": "from_paste", "protocol": doc}, headers=AUTH
            ).status_code
            == 201
        )
        bad = GOOD_TOML.replace("episodes = 2", "episodes = 0")
        r = client.post("/api/protocols/check", json={"text": bad}, headers=AUTH)
        posted = client.post(
            "/api/studies",
            json={"name": "x", "protocol": parse_toml_loosely(bad)},
            headers=AUTH,
        )
        assert r.status_code == posted.status_code == 422
        assert r.json()["detail"] == posted.json()["detail"]
        # One problem, said once (no extra "should have at least 1 item").
        assert r.json()["detail"].splitlines()[1:] == [
            "  - phases.0.episodes: Input should be greater than or equal to 1"
        ]
        r = client.post("/api/protocols/check", json={"text": "name = "}, headers=AUTH)
        assert r.status_code == 422 and "not valid TOML" in r.json()["detail"]
        assert client.post("/api/protocols/check", json={"text": GOOD_TOML}).status_code == 401


def parse_toml_loosely(text: str) -> dict:
    import tomllib

    return tomllib.loads(text)


def test_parse_protocol_text_reads_json_too():
    p = parse_protocol_text(
        '{"name": "j", "phases": [{"id": "A", "interface": "orbit", "episodes": 1}]}', "json"
    )
    assert p.name == "j"


def test_serve_protocols_folder_is_listed_and_creatable_by_name(tmp_path):
    folder = tmp_path / "lab_protocols"
    folder.mkdir()
    (folder / "pasted_one.toml").write_text(GOOD_TOML)
    (folder / "broken.toml").write_text("name = 'broken'\n")
    with client_for(tmp_path, extra_protocol_dirs=[folder]) as client:
        listed = {p["name"]: p for p in client.get("/api/protocols", headers=AUTH).json()}
        assert {"user_study", "offline_collection", "pasted_one", "broken"} <= set(listed)
        assert listed["pasted_one"]["folder"] == str(folder) and "error" in listed["broken"]
        r = client.post(
            "/api/studies", json={"name": "by_name", "protocol": "pasted_one"}, headers=AUTH
        )
        assert r.status_code == 201, r.text
    with pytest.raises(ValueError, match="protocol folder not found"):
        Settings(token=TOKEN, extra_protocol_dirs=[tmp_path / "missing"])


def test_orbit_serve_has_a_protocols_option():
    from typer.testing import CliRunner

    from server.cli import app

    out = CliRunner().invoke(app, ["serve", "--help"], env={"COLUMNS": "200"})
    assert "--protocols" in out.output


# ---- defect 8 ------------------------------------------------------------------------------------
def test_empty_study_export_has_an_empty_episodes_npz(tmp_path):
    with client_for(tmp_path) as client:
        sid = client.post(
            "/api/studies", json={"name": "empty", "protocol": protocol()}, headers=AUTH
        ).json()["id"]
        z = zipfile.ZipFile(
            io.BytesIO(client.get(f"/api/studies/{sid}/export", headers=AUTH).content)
        )
        assert "episodes.npz" in z.namelist()
        data = TrajectoryDataset.load_npz(io.BytesIO(z.read("episodes.npz")))
        assert data.n_episodes == 0 and data.commands.shape[-1] == 128


def test_favicon_and_the_bare_participant_path_answer_pages(tmp_path):
    with client_for(tmp_path) as client:
        r = client.get("/favicon.ico")
        assert r.status_code == 200 and r.headers["content-type"].startswith("image/svg")
        for path in ("/p/", "/p"):
            r = client.get(path)
            assert r.status_code == 200 and "text/html" in r.headers["content-type"], path


def test_server_stop_is_recorded_as_server_stopped_not_a_participant_disconnect(tmp_path, jpegs):
    """uvicorn's shutdown closes sockets with 1012: the aborted episode says the server stopped."""
    import asyncio

    from server.recording.client import ParticipantClient, ws_url
    from server.recording.serving import ServerThread

    settings = Settings(
        db_url=f"sqlite:///{tmp_path / 'stop.db'}",
        token=TOKEN,
        port=0,
        runs_dir=tmp_path / "runs",
        control_hz=20.0,
        finetune_process=False,
    )
    srv = ServerThread(settings)
    srv.__enter__()
    try:
        import httpx

        api = httpx.Client(base_url=srv.base_url, headers=AUTH)
        sid = api.post(
            "/api/studies", json={"name": "s", "protocol": protocol(max_steps=400)}
        ).json()["id"]
        reg = api.post(f"/api/studies/{sid}/participants", json={"code": "S1"}).json()

        async def run() -> None:
            c = await ParticipantClient(ws_url(srv.base_url, reg["secret"])).connect()
            await c.wait_type("progress")
            await c.send_json({"type": "calibrate"})
            target = (await c.wait_type("calibration_target"))[1]["direction"]
            while not any(m["type"] == "calibration_done" for m in c.log):
                await c.frame(jpegs[target])
                t = [m for m in c.log if m["type"] == "calibration_target"]
                target = t[-1]["direction"]
            await c.send_json({"type": "start"})
            scene = (await c.wait_type("episode_start"))[1]["scene"]
            # Steer away from the goal: the episode must still be running when the server
            # stops (a start two steps from the goal once ended it before the stop).
            away = jpegs["left" if scene["goal"][0] > scene["agent"][0] else "right"]
            deadline = time.monotonic() + 60  # fail, never hang, if no state comes
            while sum(m["type"] == "state" for m in c.log) < 3:
                assert time.monotonic() < deadline, [m["type"] for m in c.log][-20:]
                await c.frame(away)
            assert not any(m["type"] == "episode_end" for m in c.log), "ended before the stop"
            srv.server.should_exit = True  # what Ctrl-C / docker stop do
            for _ in range(100):
                try:
                    await c.frame(away)
                except (ConnectionError, OSError, asyncio.TimeoutError):
                    return
                await asyncio.sleep(0.05)

        asyncio.run(run())
    finally:
        srv.__exit__(None, None, None)
    from studies.store import EpisodeStore

    with EpisodeStore(settings.db_url) as store:
        (ep,) = list(store.iter_episodes(None, status="aborted"))
        assert ep.meta["abort_reason"] == "server stopped"


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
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
    path = tmp_path_factory.mktemp("ck") / "pretrained.pt"
    agent.save(path)
    return path
