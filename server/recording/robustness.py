"""Robustness drills of the live path (tests/test_robustness.py runs small ones,
benchmarks/robustness.py the full ones that write results/robustness/*.json).

- `fuzz`: one client sends malformed messages (random bytes, truncated JPEGs, 20 MB frames,
  broken / wrong / unknown / out-of-order JSON) while a well-behaved participant streams real
  face frames next to it; every bad message must get a clear answer, the fuzzed session must
  go on, the server must stay up and the good participant must lose no step.
- `disconnects`: a scripted study with forced disconnects (TCP aborted mid-episode) and
  ``kill -9`` restarts of an `orbit serve` child process: every completed episode must be in
  the store exactly once, the database must pass ``PRAGMA integrity_check``, each
  reconnect must resume where the store says the participant is, and the episode in
  progress at each kill must be in the store as aborted with the steps the participant saw
  (at most the one step whose write was in flight may be missing).
"""

from __future__ import annotations

import asyncio
import json
import random
import secrets
import sqlite3
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

from server.recording.client import (
    GazeActor,
    ParticipantClient,
    ScriptedParticipant,
    add_participant,
    register_participant,
    ws_url,
)

BIG_FRAME_BYTES = 2_000_000 + 32 * 1024
"""Over the frame limit (2 MB), under the transport limit: answered in band, not closed."""


def drill_protocol(episodes: int = 1000, max_steps: int = 15) -> dict[str, Any]:
    return {
        "name": "robustness_drill",
        "domain": "nav",
        "seed": 5,
        "max_steps": max_steps,
        "calibrate_at_start": True,
        "counterbalance": False,
        "calibration": {"frames_per_target": 4, "settle_s": 0.1},
        "phases": [{"id": "A", "interface": "directional", "episodes": episodes, "survey": False}],
    }


# ---- malformed messages ----------------------------------------------------------------------
def malformed_messages(rng: random.Random, jpeg: bytes) -> list[tuple[str, str | bytes]]:
    """One of each kind of bad input, freshly randomised: (kind, message)."""
    cut = jpeg[: rng.randint(10, len(jpeg) - 10)]
    noise = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 3000)))
    deep = "[" * rng.randint(2_000, 50_000)
    texts = [
        ("random_text", "".join(chr(rng.randint(32, 0x2FFF)) for _ in range(rng.randint(1, 200)))),
        ("truncated_json", '{"type": "start"'[: rng.randint(1, 15)]),
        ("deep_json", deep),
        ("json_array", json.dumps([1, 2, {"type": "start"}])),
        ("json_number", str(rng.random())),
        ("json_null", "null"),
        (
            "unknown_type",
            json.dumps({"type": rng.choice(["jump", "admin", "drop_table", "", None, 7])}),
        ),
        ("missing_type", json.dumps({"phase": "A"})),
        ("wrong_version", json.dumps({"type": "start", "v": rng.choice([0, 2, "1", None])})),
        ("extra_field", json.dumps({"type": "start", "evil": True})),
        (
            "bad_fields",
            json.dumps({"type": "survey", "phase": "A", "likert": ["x", 99], "text": [1]}),
        ),
        ("bad_ping", json.dumps({"type": "ping", "t": "yesterday"})),
        ("nan_clock", '{"type": "clock", "t": NaN}'),
        ("clock_in_wall_mode", json.dumps({"type": "tick", "t": 1.0})),
        (
            "huge_text",
            json.dumps({"type": "survey", "phase": "A", "likert": [1], "text": ["x" * 200_000]}),
        ),
        (
            "out_of_order_survey",
            json.dumps({"type": "survey", "phase": "A", "likert": [1], "text": []}),
        ),
        ("out_of_order_reward", json.dumps({"type": "reward"})),
    ]
    binaries = [
        ("random_bytes", noise),
        ("truncated_jpeg", cut),
        ("jpeg_header_only", jpeg[:2] + bytes(rng.getrandbits(8) for _ in range(500))),
        ("empty_frame", b""),
    ]
    return texts + binaries


async def _expect_answer(
    c: ParticipantClient, n0: int, binary: bool, timeout: float
) -> dict[str, Any]:
    if binary:
        return (await c.wait_type("frame_ack", n0, timeout))[1]
    return (
        await c.wait_for(
            lambda m: (
                m.get("type")
                in (
                    "error",
                    "pong",
                    "progress",
                    "calibration_target",
                    "episode_start",
                    "survey_saved",
                )
            ),
            n0,
            timeout,
        )
    )[1]


async def fuzz_async(
    base_url: str,
    token: str,
    n_messages: int,
    seed: int = 0,
    big_every: int = 1000,
    good_fps: float = 15.0,
    min_good_episodes: int = 2,
    log: Any = print,
) -> dict[str, Any]:
    rng = random.Random(seed)
    reg = await register_participant(
        base_url, token, f"fuzz-{secrets.token_hex(3)}", drill_protocol(), "GOOD"
    )
    bad_reg = await add_participant(base_url, token, reg["study_id"], "FUZZ")
    actor = GazeActor()
    jpeg = actor.jpeg("right")

    good = await ParticipantClient(ws_url(base_url, reg["secret"])).connect()
    good_p = ScriptedParticipant(good, actor, fps=good_fps)
    stop = asyncio.Event()
    good_task = asyncio.create_task(good_p.run(stop=stop))

    bad_url = ws_url(base_url, bad_reg["secret"])
    bad = await ParticipantClient(bad_url).connect()
    await bad.wait_type("progress")
    answered: Counter = Counter()
    unanswered: Counter = Counter()
    answers: dict[str, Counter] = {}
    big = {"sent": 0, "outcome": Counter(), "reconnected": 0}
    examples: dict[str, str] = {}
    t0 = time.monotonic()
    sent = 0
    # Valid control messages interleaved at random make "out of protocol order" real: a start
    # during calibration, a calibrate during an episode, etc.
    valid = [json.dumps({"type": k}) for k in ("calibrate", "start", "start", "hello")]
    while sent < n_messages or len(good_p.stats.episodes) < min_good_episodes:
        if good_task.done():
            good_task.result()  # the good participant failed: raise its error
        if big_every and sent and sent % big_every == 0:
            big["sent"] += 1
            n0 = len(bad.log)
            try:
                await bad.send_bytes(b"\xff\xd8" + bytes(BIG_FRAME_BYTES))
            except Exception as e:  # noqa: BLE001 - over max_message_bytes the server closes with 1009
                examples.setdefault("big_frame_close", str(e)[:300])
            try:  # under max_message_bytes: an in-band invalid_frame ack, the connection stays open
                await asyncio.wait_for(bad.closed.wait(), 2)
                big["outcome"]["close:" + str(bad.close_code)] += 1
            except asyncio.TimeoutError:
                pass
            if bad.closed.is_set():
                bad = await ParticipantClient(bad_url).connect()
                await bad.wait_type("progress")
                big["reconnected"] += 1
            else:
                _, ack = await bad.wait_type("frame_ack", n0, 30)
                big["outcome"]["ack:" + ack["status"]] += 1
                examples.setdefault("big_frame_ack", str(ack.get("reason", ""))[:300])
            sent += 1
            continue
        if rng.random() < 0.1:
            await bad.send_text(rng.choice(valid))
            await bad.flush()  # its answers are in: what follows answers the bad message
        kind, msg = rng.choice(malformed_messages(rng, jpeg))
        n0 = len(bad.log)
        binary = isinstance(msg, bytes)
        if binary:
            await bad.send_bytes(msg)
        else:
            await bad.send_text(msg)
        sent += 1
        try:
            ans = await _expect_answer(bad, n0, binary, 20.0)
            answered[kind] += 1
            label = ans.get("status") if binary else ans.get("code", ans.get("type"))
            answers.setdefault(kind, Counter())[str(label)] += 1
            if kind not in examples:
                examples[kind] = (ans.get("reason") if binary else ans.get("message")) or str(label)
        except (TimeoutError, ConnectionError) as e:
            unanswered[kind] += 1
            examples.setdefault(f"{kind}:unanswered", str(e)[:300])
            if bad.closed.is_set():
                bad = await ParticipantClient(bad_url).connect()
                await bad.wait_type("progress")
        if sent % 2000 == 0:
            log(
                f"fuzz: {sent}/{n_messages} sent, {sum(unanswered.values())} unanswered, "
                f"good participant {len(good_p.stats.episodes)} episodes"
            )
    fuzz_s = time.monotonic() - t0
    # The fuzzed session goes on: it still answers a ping and reports its stage.
    await bad.flush()
    n0 = len(bad.log)
    await bad.send_json({"type": "hello"})
    _, prog = await bad.wait_type("progress", n0, 20)
    # ... and still works: the fuzzed participant now plays one whole episode.
    after = ScriptedParticipant(bad, actor, fps=good_fps)
    bad.log.append(prog)
    after_stats = await asyncio.wait_for(after.run(max_episodes=1), 120)
    stop.set()
    stats = await good_task
    await good.flush()
    await good.close()
    await bad.close()
    return {
        "messages": sent,
        "fuzz_seconds": round(fuzz_s, 2),
        "answered": dict(answered),
        "unanswered": dict(unanswered),
        "answers": {k: dict(v) for k, v in answers.items()},
        "examples": examples,
        "big_frames": {
            "sent": big["sent"],
            "outcome": dict(big["outcome"]),
            "reconnected": big["reconnected"],
        },
        "fuzzed_session_after": {
            "stage": prog.get("stage"),
            "episodes": [
                {k: e.get(k) for k in ("status", "steps", "success")} for e in after_stats.episodes
            ],
        },
        "good": {
            "code": "GOOD",
            "episodes_seen": [e for e in stats.episodes],
            "frames": stats.frames,
            "errors": stats.errors,
            "acks": stats.acks,
            "log": good.log,
        },
    }


def stored_episodes(db: Path, code: str) -> list[dict[str, Any]]:
    """Episode rows of one participant, read with plain sqlite3."""
    con = sqlite3.connect(db)
    try:
        rows = con.execute(
            "SELECT e.id, e.status, e.length, e.meta, (SELECT COUNT(*) FROM steps s WHERE "
            "s.episode_id = e.id) "
            "FROM episodes e JOIN sessions s ON s.id = e.session_id JOIN participants p ON p.id = "
            "s.participant_id "
            "WHERE p.label = ? ORDER BY e.id",
            (code,),
        ).fetchall()
    finally:
        con.close()
    out = []
    for eid, status, length, meta, nsteps in rows:
        m = json.loads(meta) if isinstance(meta, str) else (meta or {})
        out.append(
            {
                "id": eid,
                "status": status,
                "length": length,
                "steps_rows": nsteps,
                "block": m.get("block"),
                "episode_index": m.get("episode_index"),
                "seed": m.get("seed"),
                "abort_reason": m.get("abort_reason"),
            }
        )
    return out


def integrity(db: Path) -> str:
    con = sqlite3.connect(db)
    try:
        return str(con.execute("PRAGMA integrity_check").fetchone()[0])
    finally:
        con.close()


def steps_check(log: list[dict[str, Any]], rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per completed episode the participant saw: stored once, with as many steps as it played."""
    played: dict[int, int] = {}
    steps = 0
    for m in log:
        if m.get("type") == "episode_start":
            steps = 0
        elif m.get("type") == "state":
            steps += 1
        elif m.get("type") == "episode_end" and m.get("status") == "complete":
            played[int(m["episode_id"])] = steps
    by_id = {r["id"]: r for r in rows}
    missing = [i for i in played if i not in by_id]
    wrong = [
        i
        for i, n in played.items()
        if i in by_id and not (by_id[i]["length"] == by_id[i]["steps_rows"] == n)
    ]
    return {
        "episodes_completed_seen": len(played),
        "steps_played": sum(played.values()),
        "steps_stored": sum(by_id[i]["steps_rows"] for i in played if i in by_id),
        "missing_episodes": missing,
        "episodes_with_wrong_steps": wrong,
    }


def fuzz(
    n_messages: int,
    seed: int = 0,
    big_every: int = 1000,
    min_good_episodes: int = 2,
    log: Any = print,
) -> dict[str, Any]:
    """Fuzz an in-process server (real uvicorn, real sockets, same ws size limit as `orbit
    serve`)."""
    from server.recording.serving import ServerThread
    from server.settings import Settings

    with tempfile.TemporaryDirectory(prefix="orbit-fuzz-") as tmp:
        db = Path(tmp) / "fuzz.db"
        token = secrets.token_urlsafe(18)
        settings = Settings(
            db_url=f"sqlite:///{db}",
            token=token,
            port=0,
            runs_dir=Path(tmp) / "runs",
            inter_episode_s=0.0,
        )
        with ServerThread(settings) as srv:
            res = asyncio.run(
                fuzz_async(
                    srv.base_url,
                    token,
                    n_messages,
                    seed,
                    big_every,
                    min_good_episodes=min_good_episodes,
                    log=log,
                )
            )
            import httpx

            alive = httpx.get(srv.base_url + "/api/health", timeout=5).status_code == 200
        good_log = res["good"].pop("log")
        check = steps_check(good_log, stored_episodes(db, "GOOD"))
        res["good"]["episodes_seen"] = len(res["good"]["episodes_seen"])
        res.update(
            server_alive=alive,
            integrity_check=integrity(db),
            good_participant=check,
            lost_steps=check["steps_played"] - check["steps_stored"],
        )
    return res


# ---- disconnects and kill -9 --------------------------------------------------------------------
async def _session_until(
    url: str, actor: GazeActor, rng: random.Random, max_s: float, fps: float
) -> tuple[list[dict], int | None]:
    """Connect, check the resume point, play for up to max_s, then drop the TCP connection."""
    c = await ParticipantClient(url).connect()
    p = ScriptedParticipant(c, actor, fps=fps)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    loop.call_later(max_s, stop.set)
    try:
        await p.run(stop=stop)
    except (ConnectionError, TimeoutError, OSError):
        pass
    first = next((m for m in c.log if m.get("type") == "progress"), None)
    await c.abort()
    return c.log, (first or {}).get("episodes_done")


CRASH_REASON = "left open"
"""How store.abort_open_episodes (server start-up) marks the episodes a crash left open."""


def killed_episode_check(
    cycle: int, log: list[dict[str, Any]], before: list[dict[str, Any]], after: list[dict[str, Any]]
) -> dict[str, Any]:
    """The episode a kill -9 interrupted: after the restart it must be stored as aborted
    (crash reason) with contiguous steps, at least as many as the participant saw but one."""
    known = {r["id"] for r in before}
    crashed = [
        r
        for r in after
        if r["id"] not in known
        and r["status"] == "aborted"
        and str(r.get("abort_reason") or "").startswith(CRASH_REASON)
    ]
    starts = [i for i, m in enumerate(log) if m.get("type") == "episode_start"]
    ends = [i for i, m in enumerate(log) if m.get("type") == "episode_end"]
    in_episode = bool(starts) and (not ends or starts[-1] > ends[-1])
    seen = sum(m.get("type") == "state" for m in log[starts[-1] :]) if in_episode else 0
    if in_episode:
        ok = len(crashed) == 1 and crashed[0]["length"] == crashed[0]["steps_rows"] >= seen - 1
    else:  # killed between episodes (or before the page saw episode_start): at most one, empty-ish
        ok = len(crashed) <= 1
    return {
        "cycle": cycle,
        "in_episode": in_episode,
        "steps_seen": seen,
        "aborted_rows": [{k: r[k] for k in ("id", "length", "steps_rows")} for r in crashed],
        "ok": bool(ok),
    }


def settled_episodes(db: Path, code: str, timeout_s: float = 2.0) -> list[dict[str, Any]]:
    """The participant's rows once none is "open": the server has written the end of the episode
    the last (dropped) connection was running, so the count is the one a reconnect resumes from.
    Capped: a row still open after that is one whose dropped connection the server has not
    noticed yet; the reconnect replaces that connection and stores the episode as aborted,
    which leaves the count of complete episodes as it is."""
    deadline = time.monotonic() + timeout_s
    while True:
        rows = stored_episodes(db, code)
        if not any(r["status"] == "open" for r in rows) or time.monotonic() > deadline:
            return rows
        time.sleep(0.05)


def disconnects(
    n_disconnects: int,
    n_kills: int,
    seed: int = 0,
    fps: float = 20.0,
    control_hz: float = 20.0,
    workdir: Path | None = None,
    log: Any = print,
) -> dict[str, Any]:
    from server.recording.serving import ServerProcess, free_port

    rng = random.Random(seed)
    tmp = tempfile.TemporaryDirectory(prefix="orbit-drill-")
    root = Path(workdir) if workdir else Path(tmp.name)
    root.mkdir(parents=True, exist_ok=True)
    db = root / "drill.db"
    token = secrets.token_urlsafe(18)
    port = free_port()
    srv = ServerProcess(
        db,
        root / "runs",
        token,
        port=port,
        log_path=root / "server.log",
        extra=["--control-hz", str(control_hz)],
    )
    srv.start()
    reg = asyncio.run(register_participant(srv.base_url, token, "drill", drill_protocol(), "D01"))
    url = ws_url(srv.base_url, reg["secret"])
    actor = GazeActor()
    kill_at = sorted(rng.sample(range(1, n_disconnects + n_kills), n_kills)) if n_kills else []
    logs: list[dict] = []
    resume_checks = {"ok": 0, "wrong": []}
    restarts = []
    integrity_after_kill = []
    killed_episodes: list[dict[str, Any]] = []
    t0 = time.monotonic()
    cycles = n_disconnects + n_kills
    forced = 0
    for i in range(cycles):
        rows_before = settled_episodes(db, "D01")
        before = [r for r in rows_before if r["status"] == "complete"]
        if i in kill_at:
            # kill -9 somewhere in the middle of this connection's play.
            async def play_and_kill() -> list[dict]:
                task = asyncio.create_task(_session_until(url, actor, rng, 30.0, fps))
                await asyncio.sleep(rng.uniform(0.5, 2.5))
                srv.kill9()
                log_, done = await task
                return log_, done

            lg, done = asyncio.run(play_and_kill())
            ok = integrity(db)
            integrity_after_kill.append(ok)
            t_r = time.monotonic()
            srv.start()
            restarts.append(round(time.monotonic() - t_r, 2))
            killed_episodes.append(
                killed_episode_check(i, lg, rows_before, stored_episodes(db, "D01"))
            )
            log(
                f"drill: kill -9 #{len(restarts)} after cycle {i}; integrity {ok}; restarted in "
                f"{restarts[-1]} s"
            )
        else:
            lg, done = asyncio.run(_session_until(url, actor, rng, rng.uniform(0.4, 2.0), fps))
            forced += 1
        if done is not None:
            if done == len(before):
                resume_checks["ok"] += 1
            else:
                resume_checks["wrong"].append(
                    {"cycle": i, "progress_episodes_done": done, "stored": len(before)}
                )
        logs.extend(lg)
        if (i + 1) % 20 == 0:
            log(f"drill: {i + 1}/{cycles} connections, {len(before)} complete episodes stored")
    # A last clean connection: the participant resumes and plays one more episode to the end.
    final_log, done = asyncio.run(_session_until(url, actor, rng, 6.0, fps))
    logs.extend(final_log)
    srv.stop()
    rows = stored_episodes(db, "D01")
    complete = [r for r in rows if r["status"] == "complete"]
    keys = Counter((r["block"], r["episode_index"]) for r in complete)
    dup = [list(k) for k, n in keys.items() if n > 1]
    check = steps_check(logs, rows)
    cal = sqlite3.connect(db).execute("SELECT COUNT(*) FROM calibrations").fetchone()[0]
    res = {
        "forced_disconnects": forced,
        "kill9_restarts": len(restarts),
        "restart_seconds": restarts,
        "integrity_after_each_kill": integrity_after_kill,
        "integrity_final": integrity(db),
        "episodes_complete_stored": len(complete),
        "episodes_aborted_stored": sum(r["status"] == "aborted" for r in rows),
        "calibrations_stored": cal,
        "duplicates": dup,
        "complete_episode_indices_contiguous": sorted(r["episode_index"] for r in complete)
        == list(range(len(complete))),
        "resume_checks": resume_checks,
        "completed_seen_by_participant": check,
        "killed_episodes": killed_episodes,
        "killed_episodes_kept_as_aborted": all(k["ok"] for k in killed_episodes),
        "steps_seen_in_killed_episodes": sum(k["steps_seen"] for k in killed_episodes),
        "steps_stored_of_killed_episodes": sum(
            r["steps_rows"] for k in killed_episodes for r in k["aborted_rows"]
        ),
        "seconds": round(time.monotonic() - t0, 1),
    }
    tmp.cleanup()
    return res
