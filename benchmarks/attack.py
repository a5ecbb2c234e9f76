"""Attacks of issue 15 against a real `orbit serve` on loopback; one line per attack.

    python benchmarks/attack.py [--out results/server/attack.json]

Starts `orbit serve` (child process, temp SQLite file, 127.0.0.1 only), registers a study
and participants, then runs each attack in turn while a probe thread calls /healthz every
20 ms and samples the server's resident memory (/proc/PID/status). Per attack: the time
until the server answered it, the worst /healthz latency while it ran, and the server's
memory growth (peak during the attack minus before it, children included). A second probe
calls a plain `python -m http.server` at the same time: its worst latency is what the
machine's own load (other jobs on the same cores) adds. Bounded: fixed counts and sizes,
loopback only, stops by itself (about a minute). At the end the server log is searched
for every participant secret and the token.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import secrets
import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import websockets  # noqa: E402

from gaze import testing  # noqa: E402
from server.recording.client import register_participant, ws_url  # noqa: E402
from server.recording.serving import ServerProcess  # noqa: E402

PROTOCOL = {
    "name": "attack_target",
    "calibrate_at_start": False,
    "phases": [
        {"id": "A", "interface": "orbit", "episodes": 5, "calibrate": "never", "survey": True}
    ],
}


def rss_kb(pid: int) -> int:
    """Resident memory of `pid` and its children (the fine-tune worker), in KiB."""
    total = 0
    for p in [pid, *_children(pid)]:
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except OSError:
            pass
    return total


def _children(pid: int) -> list[int]:
    """Child processes of every thread of `pid` (the export child is started by a thread)."""
    out: list[int] = []
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return out
    for task in tasks:
        try:
            out += [int(k) for k in (task / "children").read_text().split()]
        except OSError:
            pass
    for k in list(out):
        out += _children(k)
    return out


def _probe_main(base_url: str, pid: int, conn: Any) -> None:
    """The probe process: /healthz every 20 ms and the server's memory, until told to stop.
    A process of its own, so the attacker's own CPU and GIL use cannot delay its requests."""
    lat: list[float] = []
    rss: list[int] = []
    with httpx.Client(base_url=base_url, timeout=10.0) as http:
        while True:
            while conn.poll():
                cmd = conn.recv()
                if cmd == "stop":
                    return
                conn.send((lat, rss))
                lat, rss = [], []
            t0 = time.perf_counter()
            try:
                http.get("/healthz")
                lat.append((time.perf_counter() - t0) * 1000.0)
            except httpx.HTTPError:
                lat.append(10_000.0)
            rss.append(rss_kb(pid))
            time.sleep(0.02)


class Probe:
    """Runs `_probe_main` in a child process; `window()` gives the figures since last call."""

    def __init__(self, base_url: str, pid: int) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_probe_main, args=(base_url, pid, child), daemon=True)

    def start(self) -> None:
        self._proc.start()

    def window(self) -> dict[str, Any]:
        self._conn.send("window")
        lat, rss = self._conn.recv()
        return {
            "healthz_worst_ms": round(max(lat), 1) if lat else None,
            "healthz_p50_ms": round(float(np.median(lat)), 1) if lat else None,
            "healthz_samples": len(lat),
            "rss_peak_mb": round(max(rss) / 1024, 1) if rss else None,
        }

    def stop(self) -> None:
        self._conn.send("stop")
        self._proc.join(10)


# ---- attacks: each returns (seconds until answered, what the answer was) -------------------
async def _greeted(url: str, **kw: Any) -> Any:
    ws = await websockets.connect(url, max_size=2**24, **kw)
    while json.loads(await ws.recv())["type"] != "progress":
        pass
    return ws


async def _answer(ws: Any, payload: str | bytes, kinds: tuple[str, ...]) -> tuple[float, dict]:
    t0 = time.perf_counter()
    await ws.send(payload)
    while True:
        m = json.loads(await asyncio.wait_for(ws.recv(), 300))
        if m["type"] in kinds:
            return time.perf_counter() - t0, m


async def jpeg_bomb(url: str) -> tuple[float, str]:
    bomb = testing.progressive_bomb(extra_scans=120_000)  # ~1.9 MB: minutes of libjpeg work
    async with await _greeted(url) as ws:
        dt, ack = await _answer(ws, bomb, ("frame_ack",))
    return dt, f"{ack['status']} ({len(bomb)} B): {ack['reason'][:60]}"


async def biggest_baseline_frame(url: str) -> tuple[float, str]:
    """The costliest frame still accepted: 640x480 noise, baseline, quality 95 (~360 KB)."""
    import cv2

    img = np.random.default_rng(0).integers(0, 255, (480, 640, 3), np.uint8)
    data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    async with await _greeted(url) as ws:
        dt, ack = await _answer(ws, data, ("frame_ack",))
    return dt, f"{ack['status']} ({len(data)} B)"


async def huge_text(url: str) -> tuple[float, str]:
    text = json.dumps({"type": "survey", "phase": "A", "likert": [1] * 900_000})  # ~2.7 MB
    async with await _greeted(url) as ws:
        t0 = time.perf_counter()
        await ws.send(text)
        try:
            while True:
                await asyncio.wait_for(ws.recv(), 60)
        except websockets.ConnectionClosed as e:
            return time.perf_counter() - t0, f"closed {e.rcvd.code if e.rcvd else None}"


async def big_text_under_transport(url: str) -> tuple[float, str]:
    text = json.dumps({"type": "survey", "phase": "A", "likert": [1] * 600_000})  # ~1.8 MB
    async with await _greeted(url) as ws:
        dt, err = await _answer(ws, text, ("error",))
    return dt, f"error {err['code']}, reply {len(json.dumps(err))} B"


async def long_lists(url: str) -> tuple[float, str]:
    text = json.dumps({"type": "survey", "phase": "A", "likert": [1] * 20_000})  # ~60 KB
    async with await _greeted(url) as ws:
        dt, err = await _answer(ws, text, ("error",))
    return dt, f"error {err['code']}: {err['message'][:50]}"


async def echo_bait(url: str) -> tuple[float, str]:
    async with await _greeted(url) as ws:
        dt, err = await _answer(ws, json.dumps({"type": "x" * 60_000}), ("error",))
    return dt, f"error {err['code']}, reply {len(json.dumps(err))} B for a 60 KB type"


async def nan_ping(url: str) -> tuple[float, str]:
    async with await _greeted(url) as ws:
        dt, m = await _answer(ws, '{"type": "ping", "t": NaN}', ("error", "pong"))
    return dt, f"{m['type']} {m.get('code', '')}"


async def not_reading(url: str) -> tuple[float, str]:
    """20 000 hellos (each wants a ~260 B progress reply) from a client that reads nothing."""
    ws = await websockets.connect(url, max_size=2**24, max_queue=1)
    t0 = time.perf_counter()
    hello = json.dumps({"type": "hello"})
    sent = 0
    try:
        while sent < 20_000:
            await asyncio.wait_for(ws.send(hello), 15)
            sent += 1
        await asyncio.sleep(1.0)
        outcome = "still open after 20000 sends"
    except websockets.ConnectionClosed as e:
        outcome = f"closed {e.rcvd.code if e.rcvd else None} after {sent} sends"
    except asyncio.TimeoutError:
        outcome = f"send blocked after {sent} (TCP backpressure)"
    dt = time.perf_counter() - t0
    await ws.close()
    return dt, outcome


def body_before_token(port: int) -> tuple[float, str]:
    """50 connections each declaring a 900 KB body with no token, sending none of it."""
    t0 = time.perf_counter()
    answers = []
    socks = []
    for _ in range(50):
        s = socket.create_connection(("127.0.0.1", port), timeout=10)
        s.sendall(
            b"POST /api/studies HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: 900000\r\n\r\n"
        )
        socks.append(s)
    for s in socks:
        try:
            answers.append(s.recv(64).split(b"\r\n")[0].decode())
        except TimeoutError:
            answers.append("no answer in 10 s")
        s.close()
    n401 = answers.count("HTTP/1.1 401 Unauthorized")
    n429 = answers.count("HTTP/1.1 429 Too Many Requests")
    return time.perf_counter() - t0, f"{n401} x 401, {n429} x 429 (past 20 failures a minute)"


def big_body(base_url: str, token: str) -> tuple[float, str]:
    def chunks():
        for _ in range(800):  # 50 MB, chunked (no Content-Length)
            yield b" " * 65536

    t0 = time.perf_counter()
    r = httpx.post(
        base_url + "/api/studies",
        headers={"Authorization": f"Bearer {token}"},
        content=chunks(),
        timeout=60,
    )
    return time.perf_counter() - t0, f"HTTP {r.status_code}"


def token_guessing(base_url: str) -> tuple[float, str]:
    t0 = time.perf_counter()
    codes = []
    with httpx.Client(base_url=base_url, timeout=30) as http:
        for i in range(40):
            codes.append(
                http.get("/api/studies", headers={"Authorization": f"Bearer guess{i}"}).status_code
            )
    return time.perf_counter() - t0, f"{codes.count(401)}x401 then {codes.count(429)}x429"


def protocol_bombs(base_url: str, token: str) -> tuple[float, str]:
    auth = {"Authorization": f"Bearer {token}"}
    phases = [
        {"id": f"P{i}", "interface": "orbit", "episodes": 1, "calibrate": "never"}
        for i in range(12)
    ]
    t0 = time.perf_counter()
    with httpx.Client(base_url=base_url, headers=auth, timeout=60) as http:
        a = http.post(
            "/api/studies",
            json={
                "name": "bomb",
                "protocol": {"name": "b", "counterbalance": True, "phases": phases},
            },
        ).status_code
        b = http.post(
            "/api/studies", json={"name": "path", "protocol": "/etc/hostname.json"}
        ).status_code
    return time.perf_counter() - t0, f"12 phases: {a}; path: {b}"


def export_while_serving(base_url: str, token: str, study_id: int) -> tuple[float, str]:
    t0 = time.perf_counter()
    r = httpx.get(
        base_url + f"/api/studies/{study_id}/export",
        headers={"Authorization": f"Bearer {token}"},
        timeout=300,
    )
    return time.perf_counter() - t0, f"HTTP {r.status_code}, {len(r.content) / 1e6:.1f} MB zip"


def seed_steps(db: Path, token: str, n_episodes: int, steps: int) -> dict:
    """A study with `n_episodes` x `steps` stored steps (the export's input), written before
    the server starts."""
    from interface.dataset import Episode
    from server.live.records import StudyRecords
    from studies.protocol import parse_protocol
    from studies.store import EpisodeStore

    rng = np.random.default_rng(0)
    with EpisodeStore(f"sqlite:///{db}") as store:
        rec = StudyRecords(store)
        proto = parse_protocol({**PROTOCOL, "name": "export_source"})
        sid = rec.create_study("export_source", proto)
        ref, secret = rec.register_participant(sid, "E01", proto)
        session = rec.ensure_block_session(ref, proto.plan(ref.order)[0])
        eps = [
            Episode(
                "nav",
                k % 4,
                rng.normal(size=(steps, 4)).astype(np.float32),
                rng.normal(size=(steps, 4)).astype(np.float32),
                rng.normal(size=(steps, 128)).astype(np.float32),
                rng.integers(0, 4, steps),
                np.zeros(steps, np.float32),
                True,
            )
            for k in range(n_episodes)
        ]
        store.add_episodes(eps, session)
    return {"study_id": sid, "secret": secret}


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="results/server/attack.json")
    ap.add_argument("--export-episodes", type=int, default=300, help="x 100 steps")
    a = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="orbit-attack-"))
    token = secrets.token_urlsafe(24)
    seeded = seed_steps(tmp / "attack.db", token, a.export_episodes, 100)
    log_path = tmp / "server.log"
    srv = ServerProcess(
        tmp / "attack.db", tmp / "runs", token, log_path=log_path, extra=["--log-level", "info"]
    )
    srv.start()
    probe = Probe(srv.base_url, srv.proc.pid)
    probe.start()
    import subprocess

    from server.recording.serving import free_port

    cport = free_port()
    control = subprocess.Popen(
        [sys.executable, "-m", "http.server", str(cport), "--bind", "127.0.0.1"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    time.sleep(1.0)
    control_probe = Probe(f"http://127.0.0.1:{cport}", control.pid)
    control_probe.start()
    results: list[dict[str, Any]] = []
    secrets_seen = [seeded["secret"]]
    try:

        async def link(code: str) -> str:
            reg = await register_participant(
                srv.base_url, token, f"attack-{code}-{secrets.token_hex(2)}", PROTOCOL, code
            )
            secrets_seen.append(reg["secret"])
            return ws_url(srv.base_url, reg["secret"])

        def run(name: str, fn: Any, *args: Any) -> None:
            time.sleep(0.3)
            probe.window()  # the figures from here on belong to this attack
            control_probe.window()
            before = rss_kb(srv.proc.pid)
            out = asyncio.run(fn(*args)) if asyncio.iscoroutinefunction(fn) else fn(*args)
            time.sleep(0.2)
            w = probe.window()
            c = control_probe.window()
            dt, what = out
            row = {
                "attack": name,
                "answered_s": round(dt, 4),
                "answer": what,
                **w,
                "control_worst_ms": c["healthz_worst_ms"],
                "rss_growth_mb": round(max(0.0, (w["rss_peak_mb"] or 0) - before / 1024), 1),
            }
            results.append(row)
            print(
                f"{name:26s} answered in {dt * 1000:9.1f} ms | healthz worst "
                f"{w['healthz_worst_ms']:7.1f} ms (p50 {w['healthz_p50_ms']}, plain server "
                f"{c['healthz_worst_ms']}) | memory "
                f"+{row['rss_growth_mb']:6.1f} MB | {what}",
                flush=True,
            )

        async def warm_up(url: str) -> None:  # the first frame of a process loads the featurizer
            async with await _greeted(url) as ws:
                await _answer(ws, testing.jpeg(), ("frame_ack",))

        asyncio.run(warm_up(asyncio.run(link("W1"))))
        run("jpeg_bomb_progressive", jpeg_bomb, asyncio.run(link("J1")))
        run("biggest_accepted_frame", biggest_baseline_frame, asyncio.run(link("J2")))
        run("ws_message_8x_transport", huge_text, asyncio.run(link("T1")))
        run("ws_text_1.8MB", big_text_under_transport, asyncio.run(link("T2")))
        run("ws_list_20000_items", long_lists, asyncio.run(link("T3")))
        run("ws_error_echo_60KB", echo_bait, asyncio.run(link("T4")))
        run("ws_nan_ping", nan_ping, asyncio.run(link("T5")))
        run("ws_client_not_reading", not_reading, asyncio.run(link("T6")))
        run("http_body_before_token_x50", body_before_token, srv.port)
        run("http_body_50MB_chunked", big_body, srv.base_url, token)
        run("http_token_guessing_x40", token_guessing, srv.base_url)
        run("protocol_bomb_and_path", protocol_bombs, srv.base_url, token)
        run(
            f"export_{a.export_episodes * 100}_steps",
            export_while_serving,
            srv.base_url,
            token,
            seeded["study_id"],
        )
    finally:
        probe.stop()
        control_probe.stop()
        control.terminate()
        srv.stop()
    log = log_path.read_text(errors="replace")
    leaks = {
        "secrets_in_log": sum(log.count(s) for s in secrets_seen),
        "token_in_log": log.count(token),
        "log_lines": log.count("\n"),
    }
    print(
        f"{'server_log_secrets':26s} {leaks['secrets_in_log']} participant secrets and "
        f"{leaks['token_in_log']} tokens in {leaks['log_lines']} log lines",
        flush=True,
    )
    out = {
        "command": "python benchmarks/attack.py",
        "machine": {
            "cpus": os.cpu_count(),
            "loadavg_1min_at_end": round(os.getloadavg()[0], 2),
            "python": platform.python_version(),
        },
        "healthz_probe_interval_ms": 20,
        "attacks": results,
        "log": leaks,
        "healthz_worst_ms_over_all": max(r["healthz_worst_ms"] or 0 for r in results),
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
