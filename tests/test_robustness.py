"""The live path under bad input, disconnects, kill -9 and broken checkpoints.

Real uvicorn servers on loopback (in-process thread, or `orbit serve` as a child process
for kill -9), real sockets, real JPEG face frames (gaze.testing), real SQLite files read
back with plain sqlite3. Small versions of benchmarks/robustness.py's full drills.
"""

from __future__ import annotations

import asyncio
import secrets
from pathlib import Path

import numpy as np
import pytest
import torch

from server.recording.client import (
    GazeActor,
    ParticipantClient,
    ScriptedParticipant,
    add_participant,
    register_participant,
    ws_url,
)
from server.recording.robustness import disconnects, drill_protocol, fuzz
from server.recording.serving import ServerThread
from server.settings import Settings

torch.set_num_threads(1)


def test_fuzz_every_bad_message_answered_and_good_participant_loses_nothing():
    res = fuzz(400, seed=1, big_every=200, min_good_episodes=2, log=lambda m: None)
    assert res["server_alive"] and res["integrity_check"] == "ok"
    assert res["unanswered"] == {}, res["examples"]
    assert sum(res["answered"].values()) >= 390
    # every kind of bad input got its own clear error code or invalid_frame ack
    codes = {k: set(v) for k, v in res["answers"].items()}
    assert codes["deep_json"] >= {"bad_json"} and codes["unknown_type"] >= {"unknown_type"}
    assert codes["random_bytes"] == {"invalid_frame"} and codes["truncated_jpeg"] == {
        "invalid_frame"
    }
    # a 20 MB frame gets an in-band error naming the limit; the connection stays open
    assert "exceeds 2000000" in res["examples"]["big_frame_ack"]
    assert (
        res["big_frames"]["outcome"] == {"ack:invalid_frame": res["big_frames"]["sent"]}
        and res["big_frames"]["sent"] >= 2
    )
    assert res["big_frames"]["reconnected"] == 0
    # the fuzzed session goes on (a whole episode afterwards); the neighbour saw no error, lost no
    # step
    assert [e["status"] for e in res["fuzzed_session_after"]["episodes"]] == ["complete"]
    assert res["good"]["errors"] == [] and res["good"]["episodes_seen"] >= 2
    g = res["good_participant"]
    assert (
        res["lost_steps"] == 0
        and g["missing_episodes"] == []
        and g["episodes_with_wrong_steps"] == []
    )
    assert g["steps_played"] == g["steps_stored"] > 0


def test_disconnects_and_kill9_restart_keep_every_episode_once(tmp_path):
    res = disconnects(n_disconnects=6, n_kills=1, seed=3, workdir=tmp_path, log=lambda m: None)
    assert res["kill9_restarts"] == 1 and res["forced_disconnects"] == 6
    assert res["integrity_after_each_kill"] == ["ok"] and res["integrity_final"] == "ok"
    assert res["duplicates"] == [] and res["complete_episode_indices_contiguous"]
    seen = res["completed_seen_by_participant"]
    assert seen["missing_episodes"] == [] and seen["episodes_with_wrong_steps"] == []
    assert res["episodes_complete_stored"] >= seen["episodes_completed_seen"] >= 1
    assert res["episodes_aborted_stored"] >= 1, (
        "a connection dropped mid-episode stores it as aborted"
    )
    assert res["resume_checks"]["wrong"] == [] and res["resume_checks"]["ok"] >= 5
    assert res["calibrations_stored"] == 1, (
        "the calibration survived kill -9 and was not asked again"
    )
    assert res["killed_episodes_kept_as_aborted"], res["killed_episodes"]
    assert len(res["killed_episodes"]) == 1


async def progress_on_reconnect(base_url: str, secret: str) -> dict:
    """Connect with a participant link and return the first progress message (where it resumes)."""
    c = await ParticipantClient(ws_url(base_url, secret)).connect()
    _, prog = await c.wait_type("progress")
    await c.close()
    return prog


def _orbit_protocol() -> dict:
    return {
        "name": "orbit_only",
        "domain": "nav",
        "seed": 3,
        "max_steps": 10,
        "calibrate_at_start": False,
        "phases": [
            {"id": "B", "interface": "orbit", "episodes": 2, "calibrate": "never", "survey": False}
        ],
    }


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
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
    path = tmp_path_factory.mktemp("ck") / "pretrained.pt"
    agent.save(path)
    return path


# An unreadable *participant* checkpoint is no error any more: the session falls back to the
# base checkpoint with a warning (issue 15 item 13, tests/test_hardening_finetune.py).
@pytest.mark.parametrize("case", ["missing", "corrupt_base", "absent_file"])
def test_bad_checkpoint_clear_error_others_unaffected(tmp_path, tiny_ckpt, case):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x80\x02 not a torch file" + bytes(300))
    absent = tmp_path / "absent.pt"  # --ckpt naming a file that is not there
    ckpt = {"missing": None, "corrupt_base": garbage, "absent_file": absent}[case]
    token = secrets.token_urlsafe(18)
    settings = Settings(
        db_url=f"sqlite:///{tmp_path / 's.db'}",
        token=token,
        port=0,
        runs_dir=tmp_path / "runs",
        ckpt=ckpt,
        control_hz=20.0,
        inter_episode_s=0.0,
    )

    async def scenario(base: str) -> tuple[dict, list, list]:
        orbit = await register_participant(base, token, "orbit", _orbit_protocol(), "O1")
        direc = await register_participant(base, token, "dir", drill_protocol(episodes=1), "D1")
        a = await ParticipantClient(ws_url(base, orbit["secret"])).connect()
        b = await ParticipantClient(ws_url(base, direc["secret"])).connect()
        good = asyncio.create_task(ScriptedParticipant(b, GazeActor(), fps=20).run(max_episodes=1))
        await a.wait_type("progress")
        n0 = len(a.log)
        await a.send_json({"type": "start"})
        _, err = await a.wait_type("error", n0, 60)
        await a.send_json({"type": "hello"})  # the session is still there and says where it is
        _, prog = await a.wait_type("progress", n0, 30)
        stats = await asyncio.wait_for(good, 120)
        await a.close()
        await b.close()
        return {"error": err, "progress": prog}, stats.episodes, stats.errors

    with ServerThread(settings) as srv:
        out, episodes, errors = asyncio.run(scenario(srv.base_url))
    msg = out["error"]["message"]
    if case == "missing":
        assert "no ORBIT checkpoint" in msg and "--ckpt" in msg
    elif case == "absent_file":
        assert str(absent) in msg, msg
    else:
        assert str(garbage) in msg and "not a readable torch checkpoint" in msg
    assert out["progress"]["stage"] == "ready"
    assert [e["status"] for e in episodes] == ["complete"] and errors == []


def test_clock_messages_refused_by_a_live_server(tmp_path):
    token = secrets.token_urlsafe(18)
    settings = Settings(
        db_url=f"sqlite:///{tmp_path / 's.db'}", token=token, port=0, runs_dir=tmp_path / "runs"
    )

    async def go(base: str) -> dict:
        reg = await register_participant(base, token, "s", drill_protocol(), "C1")
        c = await ParticipantClient(ws_url(base, reg["secret"])).connect()
        await c.wait_type("progress")
        await c.send_json({"type": "tick", "t": 5.0})
        _, err = await c.wait_type("error")
        other = await add_participant(base, token, reg["study_id"], "C2")
        await c.close()
        return {"err": err, "other": other}

    with ServerThread(settings) as srv:
        out = asyncio.run(go(srv.base_url))
    assert out["err"]["code"] == "wrong_mode" and "control_clock" in out["err"]["message"]


def test_graceful_stop_mid_episode_stores_it_aborted_and_resumes(tmp_path):
    """SIGINT (Ctrl-C, docker stop) while an episode runs: it is written as aborted before the
    store closes; after a restart the same link resumes and the episode is played again."""
    import signal

    from server.recording.robustness import stored_episodes
    from server.recording.serving import ServerProcess

    token = secrets.token_urlsafe(18)
    db = tmp_path / "g.db"
    srv = ServerProcess(db, tmp_path / "runs", token, log_path=tmp_path / "server.log")
    srv.start()

    async def play_then_stop() -> dict:
        reg = await register_participant(
            srv.base_url, token, "g", drill_protocol(max_steps=200), "G1"
        )
        c = await ParticipantClient(ws_url(srv.base_url, reg["secret"])).connect()
        task = asyncio.create_task(ScriptedParticipant(c, GazeActor(), fps=15).run())
        await c.wait_for(lambda m: m.get("type") == "state" and m.get("t", 0) >= 5, timeout=60)
        srv.proc.send_signal(signal.SIGINT)
        with pytest.raises(ConnectionError):
            await asyncio.wait_for(task, 30)
        return reg

    try:
        reg = asyncio.run(play_then_stop())
        assert srv.proc.wait(30) == 0
        rows = stored_episodes(db, "G1")
        assert [r["status"] for r in rows] == ["aborted"] and rows[0]["length"] == rows[0][
            "steps_rows"
        ] >= 5
        srv.start()

        prog = asyncio.run(progress_on_reconnect(srv.base_url, reg["secret"]))
        assert prog["stage"] == "ready" and prog["episodes_done"] == 0, prog
    finally:
        srv.stop()


def test_kill9_mid_episode_keeps_the_episode_as_aborted_with_its_steps(tmp_path):
    """kill -9 while an episode runs: its row was opened at the start and its steps appended as
    they happened, so the SQLite file already holds them (status "open"); the restarted server
    marks it aborted, keeping the steps; the participant resumes and plays it again with the
    next attempt's seed; the dataset (complete only) does not include it."""
    from server.recording.robustness import stored_episodes
    from server.recording.serving import ServerProcess
    from studies.store import EpisodeStore, StoreError

    token = secrets.token_urlsafe(18)
    db = tmp_path / "k.db"
    srv = ServerProcess(db, tmp_path / "runs", token, log_path=tmp_path / "server.log")
    srv.start()

    async def play_then_kill() -> tuple[dict, list[dict]]:
        reg = await register_participant(
            srv.base_url, token, "k", drill_protocol(max_steps=200), "K1"
        )
        c = await ParticipantClient(ws_url(srv.base_url, reg["secret"])).connect()
        task = asyncio.create_task(ScriptedParticipant(c, GazeActor(), fps=15).run())
        await c.wait_for(lambda m: m.get("type") == "state" and m.get("t", 0) >= 6, timeout=60)
        srv.kill9()
        with pytest.raises((ConnectionError, OSError)):
            await asyncio.wait_for(task, 30)
        return reg, list(c.log)

    try:
        reg, log = asyncio.run(play_then_kill())
        start = max(i for i, m in enumerate(log) if m.get("type") == "episode_start")
        seen = [m for m in log[start:] if m.get("type") == "state"]
        rows = stored_episodes(db, "K1")
        assert [r["status"] for r in rows] == ["open"], rows  # on disk before any restart
        # At most the step whose write was in flight at the kill is missing.
        assert rows[0]["steps_rows"] >= len(seen) - 1 >= 5, (rows, len(seen))
        srv.start()
        rows = stored_episodes(db, "K1")
        assert [r["status"] for r in rows] == ["aborted"], rows
        assert rows[0]["length"] == rows[0]["steps_rows"] >= len(seen) - 1
        with EpisodeStore(f"sqlite:///{db}") as store:
            ep = store.get_episode(rows[0]["id"])
            assert ep.meta["abort_reason"].startswith("left open") and ep.meta["attempt"] == 0
            assert ep.meta["episode_index"] == 0 and ep.meta["block"] == 0
            # The stored steps are the ones the participant saw: agent position after each step.
            n = min(len(seen), ep.length)
            np.testing.assert_allclose(
                ep.next_states[:n, :2], [m["agent"] for m in seen[:n]], atol=1e-6
            )
            assert [int(a) for a in ep.actions[:n]] == [m["action"] for m in seen[:n]]
            assert not ep.rewards.any() and not ep.success
            with pytest.raises(StoreError, match="no complete episodes"):
                store.load_dataset("nav")  # the default (complete) leaves it out
            assert store.load_dataset("nav", status=None).lengths.tolist() == [ep.length]

        prog = asyncio.run(progress_on_reconnect(srv.base_url, reg["secret"]))
        assert prog["stage"] == "ready" and prog["episodes_done"] == 0, prog
    finally:
        srv.stop()


def test_reconnect_resumes_at_the_right_place_of_a_multi_phase_protocol(tmp_path):
    """Drop the connection during calibration, mid-episode, at the survey and in phase 2: each
    reconnect with the same link lands where the store says the participant is."""
    token = secrets.token_urlsafe(18)
    settings = Settings(
        db_url=f"sqlite:///{tmp_path / 'm.db'}",
        token=token,
        port=0,
        runs_dir=tmp_path / "runs",
        control_hz=20.0,
        inter_episode_s=0.0,
    )
    proto = {
        "name": "two_phases",
        "domain": "nav",
        "seed": 8,
        "max_steps": 12,
        "calibrate_at_start": True,
        "calibration": {"frames_per_target": 4, "settle_s": 0.1},
        "survey": {"likert": ["I felt in control"], "free_text": []},
        "phases": [
            {"id": "A", "interface": "directional", "episodes": 2, "survey": True},
            {
                "id": "B",
                "interface": "directional",
                "episodes": 1,
                "calibrate": "each_session",
                "survey": False,
            },
        ],
    }
    actor = GazeActor()

    async def go(base: str) -> list[dict]:
        reg = await register_participant(base, token, "multi", proto, "M1")
        url = ws_url(base, reg["secret"])
        seen = []

        async def connect() -> tuple[ParticipantClient, dict]:
            c = await ParticipantClient(url).connect()
            _, prog = await c.wait_type("progress")
            seen.append({k: prog.get(k) for k in ("stage", "phase", "block", "episodes_done")})
            return c, prog

        async def drop_when(c: ParticipantClient, pred) -> None:
            await ScriptedParticipant(c, actor, fps=20).run(stop_on=pred)
            await c.abort()

        c, _ = await connect()  # calibrate, drop mid-calibration
        await drop_when(c, lambda m: m.get("type") == "calibration_target" and m.get("index") == 2)
        c, _ = await connect()  # calibrate again, drop mid-episode 1
        await drop_when(c, lambda m: m.get("type") == "state" and m.get("t") == 3)
        c, _ = await connect()  # episode 1 again; drop at the survey
        await drop_when(c, lambda m: m.get("type") == "progress" and m.get("stage") == "survey")
        c, _ = await connect()  # the survey; then B needs its own calibration
        await drop_when(c, lambda m: m.get("type") == "progress" and m.get("phase") == "B")
        c, _ = await connect()
        await ScriptedParticipant(c, actor, fps=20).run()  # finish the protocol
        await c.close()
        c, _ = await connect()
        await c.close()
        return seen

    with ServerThread(settings) as srv:
        seen = asyncio.run(go(srv.base_url))
    assert seen == [
        {"stage": "calibrate", "phase": "A", "block": 0, "episodes_done": 0},
        {
            "stage": "calibrate",
            "phase": "A",
            "block": 0,
            "episodes_done": 0,
        },  # half a calibration is none
        {
            "stage": "ready",
            "phase": "A",
            "block": 0,
            "episodes_done": 0,
        },  # the dropped episode runs again
        {"stage": "survey", "phase": "A", "block": 0, "episodes_done": 2},
        {"stage": "calibrate", "phase": "B", "block": 1, "episodes_done": 0},
        {"stage": "done", "phase": None, "block": None, "episodes_done": None},
    ], seen
    from server.recording.robustness import stored_episodes

    rows = stored_episodes(tmp_path / "m.db", "M1")
    assert [r["status"] for r in rows].count("complete") == 3 and [r["status"] for r in rows].count(
        "aborted"
    ) == 1
