"""Load test of the live path: N simulated participants streaming real JPEG face frames.

    python benchmarks/load_test.py --participants 8 --minutes 5 --fps 15
        --out results/load/load_8x5.json

Starts `orbit serve` as a child process on a free loopback port with a temporary SQLite file,
registers N participants of a directional study, and runs them concurrently (one asyncio
client each, ONE frame in flight like the page, frames paced at --fps): calibration, then
episodes back to back until the time is up. Frames are real 320x240 JPEGs of gaze.testing's
face photo looking along the path to the goal.

Reports frame round-trip latency (send -> ack) and server processing time percentiles,
dropped frames (server drops + frames that left later than the --fps schedule), the achieved
control rate, and steps stored vs steps played for every completed episode (read back with
plain sqlite3). Bounded: loopback only, at most 32 participants x 30 minutes, stops by itself.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import secrets
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def pct(xs: list[float]) -> dict[str, float | None]:
    if not xs:
        return {"p50": None, "p95": None, "p99": None, "max": None, "n": 0}
    a = np.asarray(xs, float)
    return {
        "p50": round(float(np.percentile(a, 50)), 2),
        "p95": round(float(np.percentile(a, 95)), 2),
        "p99": round(float(np.percentile(a, 99)), 2),
        "max": round(float(a.max()), 2),
        "n": int(a.size),
    }


def protocol(max_steps: int) -> dict:
    return {
        "name": "load_test",
        "domain": "nav",
        "seed": 9,
        "max_steps": max_steps,
        "calibrate_at_start": True,
        "counterbalance": False,
        "calibration": {"frames_per_target": 5, "settle_s": 0.3},
        "phases": [{"id": "A", "interface": "directional", "episodes": 100_000, "survey": False}],
    }


async def run_all(
    base: str, token: str, n: int, seconds: float, fps: float, max_steps: int
) -> list[dict]:
    from server.recording.client import (
        GazeActor,
        ParticipantClient,
        ScriptedParticipant,
        add_participant,
        register_participant,
        ws_url,
    )

    first = await register_participant(base, token, "load", protocol(max_steps), "L00")
    regs = [first] + [
        await add_participant(base, token, first["study_id"], f"L{i:02d}") for i in range(1, n)
    ]
    deadline = time.monotonic() + seconds

    async def one(i: int, reg: dict) -> dict:
        c = await ParticipantClient(ws_url(base, reg["secret"])).connect()
        p = ScriptedParticipant(c, GazeActor(variants=8), fps=fps)
        stats = await p.run(deadline=deadline)
        await c.flush()
        await c.close()
        return {"code": f"L{i:02d}", "stats": stats, "log": c.log}

    return await asyncio.gather(*(one(i, r) for i, r in enumerate(regs)))


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--participants", type=int, default=8)
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--control-hz", type=float, default=5.5)
    ap.add_argument("--max-steps", type=int, default=60)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    if not (1 <= a.participants <= 32 and 0 < a.minutes <= 30 and 0 < a.fps <= 60):
        ap.error("bounded: 1..32 participants, (0, 30] minutes, (0, 60] fps")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from server.recording.robustness import integrity, stored_episodes
    from server.recording.serving import ServerProcess

    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="orbit-load-") as tmp:
        db = Path(tmp) / "load.db"
        token = secrets.token_urlsafe(18)
        srv = ServerProcess(
            db,
            Path(tmp) / "runs",
            token,
            log_path=Path(tmp) / "server.log",
            extra=["--control-hz", str(a.control_hz)],
        )
        t0 = time.monotonic()
        with srv:
            results = asyncio.run(
                run_all(srv.base_url, token, a.participants, a.minutes * 60, a.fps, a.max_steps)
            )
        wall = time.monotonic() - t0
        load1 = os.getloadavg()
        per, rtt, server_ms, intervals = [], [], [], []
        totals = {
            "frames_sent": 0,
            "dropped_by_server": 0,
            "late_frames": 0,
            "steps_played": 0,
            "steps_stored": 0,
            "episodes_complete": 0,
            "missing_episodes": 0,
            "wrong_steps": 0,
        }
        for r in results:
            log, stats = r["log"], r["stats"]
            rows = {e["id"]: e for e in stored_episodes(db, r["code"])}
            played, cur, last_state = {}, 0, None
            for m in log:
                k = m.get("type")
                if k == "frame_ack":
                    server_ms.append(float(m.get("ms", 0.0)))
                elif k == "episode_start":
                    cur, last_state = 0, None
                elif k == "state":
                    cur += 1
                    if last_state is not None:
                        intervals.append((m["_rx"] - last_state) * 1000.0)
                    last_state = m["_rx"]
                elif k == "episode_end" and m.get("status") == "complete":
                    played[int(m["episode_id"])] = cur
            stored = sum(rows[i]["steps_rows"] for i in played if i in rows)
            missing = [i for i in played if i not in rows]
            wrong = [i for i in played if i in rows and rows[i]["steps_rows"] != played[i]]
            sent = stats.frames
            expected_frames = int(a.fps * a.minutes * 60)
            rtt += stats.ack_ms
            p = {
                "code": r["code"],
                "frames_sent": sent,
                "acks": stats.acks,
                "late_frames": max(0, expected_frames - sent),
                "episodes_complete": len(played),
                "steps_played": sum(played.values()),
                "steps_stored": stored,
                "missing_episodes": missing,
                "episodes_with_wrong_steps": wrong,
                "errors": stats.errors[:5],
            }
            per.append(p)
            totals["frames_sent"] += sent
            totals["dropped_by_server"] += stats.acks.get("dropped", 0)
            totals["late_frames"] += p["late_frames"]
            totals["steps_played"] += p["steps_played"]
            totals["steps_stored"] += stored
            totals["episodes_complete"] += len(played)
            totals["missing_episodes"] += len(missing)
            totals["wrong_steps"] += len(wrong)
        integ = integrity(db)
    out = {
        "command": " ".join(["python", *sys.argv]),
        "config": {
            "participants": a.participants,
            "minutes": a.minutes,
            "fps": a.fps,
            "control_hz": a.control_hz,
            "max_steps": a.max_steps,
            "frame": "320x240 JPEG q60 (gaze.testing astronaut)",
            "server": "orbit serve child process, SQLite, loopback",
        },
        "machine": {
            "cpus": os.cpu_count(),
            "loadavg_1min_before": round(load0[0], 2),
            "loadavg_1min_after": round(load1[0], 2),
            "python": platform.python_version(),
            "note": "2 cores shared with other engineers' jobs: see the load averages",
        },
        "wall_seconds": round(wall, 1),
        "frame_round_trip_ms": pct(rtt),
        "server_frame_ms": pct(server_ms),
        "state_interval_ms": {**pct(intervals), "target": round(1000.0 / a.control_hz, 1)},
        "achieved_fps_per_participant": round(
            totals["frames_sent"] / a.participants / (a.minutes * 60), 2
        ),
        "totals": totals,
        "steps_stored_equals_played": totals["steps_stored"] == totals["steps_played"]
        and not totals["missing_episodes"],
        "integrity_check": integ,
        "participants": per,
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1, default=str))
    print(
        json.dumps(
            {
                k: out[k]
                for k in (
                    "frame_round_trip_ms",
                    "server_frame_ms",
                    "state_interval_ms",
                    "achieved_fps_per_participant",
                    "totals",
                    "steps_stored_equals_played",
                )
            }
        )
    )


if __name__ == "__main__":
    main()
