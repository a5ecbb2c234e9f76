"""`orbit replay`: play a recorded session back through the real server path and compare.

The recording's frames, messages and times go over a real WebSocket to a server whose
session runs with ``control_clock = "client"``: the replay sets the session clock before
each input and sends each control tick where the original had one, and the server
processes frames one at a time in the recorded order. Everything else is the live code:
gaze pipeline (decode, face tracking, features), calibration, interface, environment,
episode store. The replay then checks, step by step:

- every server message the original participant received (progress, calibration targets
  and results, episode starts, each ``state`` = step t, agent position, action, episode
  ends, errors) against what the replayed participant receives;
- (in-process replay) the rows the replay stored: each episode's status, length,
  actions and commands (the gaze features of every step) against the recording.

By default the server runs in this process on a fresh temporary SQLite database
(`--against URL` uses a running server started with ``--control-clock client``).
"""

from __future__ import annotations

import asyncio
import math
import secrets
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from server.recording.client import ParticipantClient, register_participant, ws_url
from server.recording.format import Recording, read_recording
from server.recording.recorder import features_from_b64

IGNORED_KINDS = frozenset({"policy", "loading", "pong", "frame_ack"})
"""Not compared: fine-tuning results arrive whenever the worker finishes (wall time)."""
IGNORED_FIELDS = frozenset(
    {"_rx", "v", "ms", "server_time", "episode_id", "calibration_id", "study_id"}
)
"""Database ids and timings differ between databases and machines by design."""
WELCOME_SETTINGS = ("control_hz", "inter_episode_s")
"""Server settings the welcome reports that do not change a client-clocked session's steps
(the replay sends the ticks; the page alone waits between episodes): a difference is a warning."""
FLOAT_TOL = 1e-6
FEATURE_TOL = 1e-4


@dataclass
class Mismatch:
    where: str
    what: str
    expected: Any = None
    got: Any = None

    def to_dict(self) -> dict[str, Any]:
        return {"where": self.where, "what": self.what, "expected": self.expected, "got": self.got}


@dataclass
class Segment:
    """One WebSocket connection of the recording: inputs to send, messages it received."""

    inputs: list[dict[str, Any]] = field(default_factory=list)
    expected: list[dict[str, Any]] = field(default_factory=list)
    after_close: list[dict[str, Any]] = field(default_factory=list)
    trailing: list[dict[str, Any]] = field(default_factory=list)
    """Frames received before the disconnect whose processing ended after it: they still moved
    the face tracker, so the replay sends them too (after comparing what was received)."""
    """Messages sent after the disconnect (e.g. the aborted episode's end): nobody received them."""


def split_segments(rec: Recording) -> list[Segment]:
    segs: list[Segment] = []
    cur: Segment | None = None
    closed = False
    for ev in rec.events:
        k = ev["kind"]
        if k == "connect":
            cur, closed = Segment(), False
            segs.append(cur)
        elif cur is None:
            continue
        elif k == "disconnect":
            closed = True
        elif k == "sent":
            (cur.after_close if closed else cur.expected).append(ev["msg"])
        elif k in ("frame", "text", "tick") and not closed:
            cur.inputs.append(ev)
        elif k == "frame":
            cur.trailing.append(ev)
    return segs


def expected_episodes(rec: Recording) -> list[dict[str, Any]]:
    """The episodes the original stored, from its messages, with each step's command (the
    features of the newest face frame when that tick ran)."""
    latest = None
    tick_feats = None
    out: list[dict[str, Any]] = []
    cur: dict[str, Any] | None = None
    for ev in rec.events:
        k = ev["kind"]
        if k == "frame" and ev["status"] == "ok":
            latest = features_from_b64(ev["features"])
        elif k == "tick":
            tick_feats = latest
        elif k == "sent":
            m = ev["msg"]
            if m["type"] == "episode_start":
                cur = {"actions": [], "commands": [], "agent": [], "start": m}
            elif m["type"] == "state" and cur is not None:
                cur["actions"].append(int(m["action"]))
                cur["agent"].append(m["agent"])
                cur["commands"].append(tick_feats)
            elif m["type"] == "episode_end" and cur is not None:
                cur.update(status=m["status"], steps=int(m["steps"]), success=bool(m["success"]))
                out.append(cur)
                cur = None
    return out


def _norm(msg: dict[str, Any]) -> dict[str, Any]:
    skip = IGNORED_FIELDS | (set(WELCOME_SETTINGS) if msg.get("type") == "welcome" else set())
    return {k: v for k, v in msg.items() if k not in skip}


def settings_differences(expected: list[dict], got: list[dict]) -> list[str]:
    e = next((m for m in expected if m.get("type") == "welcome"), {})
    g = next((m for m in got if m.get("type") == "welcome"), {})
    return [
        f"server setting {k}: recorded {e.get(k)!r}, replay server {g.get(k)!r} (does not change "
        "the steps)"
        for k in WELCOME_SETTINGS
        if e and g and e.get(k) != g.get(k)
    ]


def _diff(a: Any, b: Any, path: str = "") -> list[tuple[str, Any, Any]]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if k in IGNORED_FIELDS:
                continue
            out += _diff(a.get(k), b.get(k), f"{path}.{k}" if path else k)
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [(path, a, b)]
        out = []
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            out += _diff(x, y, f"{path}[{i}]")
        return out
    if isinstance(a, bool) or isinstance(b, bool):
        return [] if a == b else [(path, a, b)]
    if isinstance(a, int | float) and isinstance(b, int | float):
        ok = math.isclose(a, b, rel_tol=FLOAT_TOL, abs_tol=FLOAT_TOL)
        return [] if ok else [(path, a, b)]
    return [] if a == b else [(path, a, b)]


def _where(ctx: dict[str, Any], msg: dict[str, Any]) -> str:
    k = msg.get("type")
    if k == "episode_start":
        ctx["episode"] = ctx.get("episode", -1) + 1
    if k == "state":
        return f"episode {ctx.get('episode', 0)} step {msg.get('t')}"
    return f"{k} (episode {ctx.get('episode', '-')})"


def _signature(m: dict[str, Any]) -> tuple:
    """What must line up between two message streams (the rest is compared field by field)."""
    k = m.get("type")
    if k == "state":
        return (k, m.get("t"))
    if k in ("episode_start", "episode_end"):
        return (k, m.get("episode"))
    if k == "calibration_target":
        return (k, m.get("direction"))
    if k in ("progress", "error"):
        return (k, m.get("stage", m.get("code")))
    return (k,)


def compare_messages(
    expected: list[dict], got: list[dict], segment: int, limit: int
) -> tuple[list[Mismatch], int]:
    """Align the two streams (difflib on message signatures, so one extra or missing message
    does not shift every later one), then compare aligned messages field by field."""
    import difflib

    exp = [_norm(m) for m in expected if m.get("type") not in IGNORED_KINDS]
    rep = [_norm(m) for m in got if m.get("type") not in IGNORED_KINDS]
    out: list[Mismatch] = []
    total = 0
    ctx: dict[str, Any] = {}

    def note(i: int, m: Mismatch) -> None:
        nonlocal total
        total += 1
        if len(out) < limit:
            out.append(m)

    def where(i: int, msg: dict) -> str:
        return f"connection {segment} message {i}: " + _where(ctx, msg)

    sm = difflib.SequenceMatcher(
        None, [_signature(m) for m in exp], [_signature(m) for m in rep], autojunk=False
    )
    for op, i1, i2, j1, j2 in sm.get_opcodes():
        pairs = (
            list(zip(range(i1, i2), range(j1, j2), strict=False))
            if op in ("equal", "replace")
            else []
        )
        for i, j in pairs:
            diffs = _diff(exp[i], rep[j])
            w = where(i, exp[i])
            if diffs:
                note(
                    i,
                    Mismatch(
                        w,
                        ", ".join(p or "message" for p, _, _ in diffs[:6]),
                        {p: x for p, x, _ in diffs[:6]},
                        {p: y for p, _, y in diffs[:6]},
                    ),
                )
        for i in range(i1 + len(pairs), i2):
            note(i, Mismatch(where(i, exp[i]), "missing in replay", exp[i], None))
        for j in range(j1 + len(pairs), j2):
            note(
                j,
                Mismatch(
                    f"connection {segment} replay message {j}: " + _where(ctx, rep[j]),
                    "extra in replay",
                    None,
                    rep[j],
                ),
            )
    return out, total


def compare_store(
    db_url: str, code: str, expected: list[dict[str, Any]], limit: int, killed: bool = False
) -> dict[str, Any]:
    """The replay's stored episodes (status, length, actions, commands) vs the recording's.
    `killed`: the original server died mid-session (no final disconnect), so the episode it was
    running has no episode_end in the recording (its own store kept it as aborted, steps and
    all, at its restart); the replay's aborted copy of it is not a mismatch."""
    from studies.store import EpisodeStore
    from studies.store.listing import list_participants, list_sessions

    mismatches: list[Mismatch] = []
    total = 0
    with EpisodeStore(db_url) as store:
        pids = [
            p["id"] for p in list_participants(store) if p["label"] == code and p["kind"] == "human"
        ]
        sids = [s["id"] for s in list_sessions(store, participant_ids=pids)]
        ids = store.episode_ids(session_ids=sids, status=("complete", "aborted")) if sids else []
        stored = [(i, store.get_episode(i)) for i in sorted(ids)]
        n_cal = sum(len(store.calibrations(s)) for s in sids)
    if (
        killed
        and len(stored) == len(expected) + 1
        and stored[-1][1].meta.get("status") == "aborted"
    ):
        stored = stored[:-1]
    for k in range(max(len(stored), len(expected))):
        if k >= len(stored) or k >= len(expected):
            total += 1
            if len(mismatches) < limit:
                mismatches.append(
                    Mismatch(f"stored episode {k}", "missing" if k >= len(stored) else "extra")
                )
            continue
        _, ep = stored[k]
        exp = expected[k]
        status = ep.meta.get("status", exp["status"])
        checks = [
            ("length", exp["steps"], int(len(ep.actions))),
            ("success", exp["success"], bool(ep.success)),
            ("status", exp["status"], status),
        ]
        for what, a, b in checks:
            if a != b:
                total += 1
                if len(mismatches) < limit:
                    mismatches.append(Mismatch(f"stored episode {k}", what, a, b))
        n = min(len(ep.actions), len(exp["actions"]))
        for t in range(n):
            if int(ep.actions[t]) != exp["actions"][t]:
                total += 1
                if len(mismatches) < limit:
                    mismatches.append(
                        Mismatch(
                            f"stored episode {k} step {t}",
                            "action",
                            exp["actions"][t],
                            int(ep.actions[t]),
                        )
                    )
            c = exp["commands"][t]
            if c is not None:
                err = float(np.max(np.abs(np.asarray(ep.commands[t], np.float32) - c)))
                if err > FEATURE_TOL:
                    total += 1
                    if len(mismatches) < limit:
                        mismatches.append(
                            Mismatch(
                                f"stored episode {k} step {t}",
                                f"command (gaze features) max |diff| {err:.3g}",
                            )
                        )
    return {
        "episodes_expected": len(expected),
        "episodes_stored": len(stored),
        "calibrations_stored": n_cal,
        "steps_expected": sum(len(e["actions"]) for e in expected),
        "steps_stored": sum(len(ep.actions) for _, ep in stored),
        "mismatch_count": total,
        "mismatches": [m.to_dict() for m in mismatches],
    }


def replay_protocol(rec: Recording) -> dict[str, Any]:
    """The recorded protocol, made to give a new participant the recorded phase order."""
    proto = dict(rec.protocol)
    order = rec.header["participant"]["order"]
    by_id = {p["id"]: p for p in proto["phases"]}
    proto["phases"] = [by_id[i] for i in order]
    proto["counterbalance"] = False
    proto["record_frames"] = False
    return proto


async def _play(
    rec: Recording, base_url: str, token: str, speed: str, study_name: str
) -> dict[str, Any]:
    code = rec.header["participant"]["code"]
    reg = await register_participant(base_url, token, study_name, replay_protocol(rec), code=code)
    url = ws_url(base_url, reg["secret"])
    segments = split_segments(rec)
    logs: list[list[dict]] = []
    sent = {"frames": 0, "texts": 0, "ticks": 0}
    for seg in segments:
        client = await ParticipantClient(url).connect()
        try:
            await client.wait_type("progress")
            prev_t = None
            for ev in seg.inputs:
                if speed == "recorded" and prev_t is not None and ev["t"] > prev_t:
                    await asyncio.sleep(min(ev["t"] - prev_t, 5.0))
                prev_t = ev["t"]
                k = ev["kind"]
                if k == "frame":
                    await client.send_json({"type": "clock", "t": ev["t"], "done": ev["done"]})
                    ack = await client.frame(rec.frame_bytes(ev))
                    if ack.get("code") == "wrong_mode":
                        raise RuntimeError(ack["message"])
                    sent["frames"] += 1
                elif k == "text":
                    await client.send_json({"type": "clock", "t": ev["t"]})
                    await client.send_text(ev["text"])
                    sent["texts"] += 1
                elif k == "tick":
                    await client.send_json({"type": "tick", "t": ev["t"]})
                    sent["ticks"] += 1
            await client.flush()
            received = len(client.log)
            for ev in seg.trailing:
                await client.send_json({"type": "clock", "t": ev["t"], "done": ev["done"]})
                await client.frame(rec.frame_bytes(ev))
                sent["frames"] += 1
            wrong = [
                m for m in client.log if m.get("type") == "error" and m.get("code") == "wrong_mode"
            ]
            if wrong:
                raise RuntimeError(
                    f"the server at {base_url} does not run control_clock = 'client': "
                    f"{wrong[0]['message']}"
                )
        finally:
            await client.close()
        logs.append(client.log[:received])
    return {"participant": reg, "logs": logs, "segments": segments, "sent": sent}


def replay(
    path: str | Path,
    against: str | None = None,
    token: str | None = None,
    speed: str = "max",
    ckpt: Path | None = None,
    max_mismatches: int = 50,
    keep_dir: Path | None = None,
) -> dict[str, Any]:
    """Replay one recording; returns the report (``match`` is True when nothing differs)."""
    if speed not in ("max", "recorded"):
        raise ValueError(f"--speed must be 'recorded' or 'max', got {speed!r}")
    rec = read_recording(path)
    t0 = time.monotonic()
    study_name = f"replay-{Path(path).stem[:40]}-{secrets.token_hex(3)}"
    warnings: list[str] = []
    if rec.truncated:
        warnings.append(
            "the recording ends inside a record (server killed?): replaying what is complete"
        )
    first = next(
        (
            ev["msg"]
            for ev in rec.events
            if ev["kind"] == "sent" and ev["msg"]["type"] == "progress"
        ),
        None,
    )
    if first and (first.get("block", 0) != 0 or first.get("episodes_done", 0) != 0):
        warnings.append(
            "the recording starts mid-protocol (the participant had progress before): a fresh "
            "participant cannot reproduce its first messages"
        )
    store_report: dict[str, Any] | None = None
    if against is None:
        from server.recording.serving import ServerThread
        from server.settings import Settings

        rs = rec.header.get("settings", {})
        tmp = tempfile.TemporaryDirectory(prefix="orbit-replay-")
        root = Path(keep_dir) if keep_dir else Path(tmp.name)
        root.mkdir(parents=True, exist_ok=True)
        db_url = f"sqlite:///{root / 'replay.db'}"
        token = secrets.token_urlsafe(18)
        settings = Settings(
            db_url=db_url,
            token=token,
            port=0,
            runs_dir=root / "runs",
            ckpt=ckpt,
            control_clock="client",
            control_hz=float(rs.get("control_hz") or 5.5),
            stale_features_s=float(rs.get("stale_features_s") or 1.0),
            max_frame_bytes=int(rs.get("max_frame_bytes") or 2_000_000),
            featurizer=str(rs.get("featurizer") or "appearance"),
            inter_episode_s=float(rs.get("inter_episode_s", 1.5)),
        )
        try:
            with ServerThread(settings) as srv:
                played = asyncio.run(_play(rec, srv.base_url, token, speed, study_name))
            # The server died during the last connection if no disconnect follows its connect.
            marks = [e["kind"] for e in rec.events if e["kind"] in ("connect", "disconnect")]
            killed = bool(marks) and marks[-1] == "connect"
            store_report = compare_store(
                db_url,
                rec.header["participant"]["code"],
                expected_episodes(rec),
                max_mismatches,
                killed=killed,
            )
        finally:
            tmp.cleanup()
        target = "in-process server, fresh temporary SQLite database"
    else:
        if not token:
            raise ValueError("--against needs the server's experimenter --token")
        played = asyncio.run(_play(rec, against.rstrip("/"), token, speed, study_name))
        target = against
    mismatches: list[Mismatch] = []
    total = 0
    n_exp = n_got = 0
    for i, (seg, log) in enumerate(zip(played["segments"], played["logs"], strict=True)):
        found, count = compare_messages(seg.expected, log, i, max_mismatches - len(mismatches))
        warnings += [w for w in settings_differences(seg.expected, log) if w not in warnings]
        mismatches += found
        total += count
        n_exp += sum(m.get("type") not in IGNORED_KINDS for m in seg.expected)
        n_got += sum(m.get("type") not in IGNORED_KINDS for m in log)
    counts: dict[str, int] = {}
    for ev in rec.events:
        counts[ev["kind"]] = counts.get(ev["kind"], 0) + 1
    states_expected = sum(m.get("type") == "state" for s in played["segments"] for m in s.expected)
    states_got = sum(m.get("type") == "state" for log in played["logs"] for m in log)
    match = total == 0 and (store_report is None or store_report["mismatch_count"] == 0)
    return {
        "recording": str(path),
        "format_version": rec.header["format_version"],
        "protocol": rec.protocol.get("name"),
        "participant": rec.header["participant"]["code"],
        "target": target,
        "speed": speed,
        "events": counts,
        "connections": len(played["segments"]),
        "sent": played["sent"],
        "warnings": warnings,
        "messages": {
            "expected": n_exp,
            "replayed": n_got,
            "steps_expected": states_expected,
            "steps_replayed": states_got,
            "mismatch_count": total,
            "mismatches": [m.to_dict() for m in mismatches],
        },
        "store": store_report,
        "match": match,
        "seconds": round(time.monotonic() - t0, 2),
    }
