"""Issue 15 items 3, 4, 5, 7 (and the failed-token part of 8): what reaches the server over
HTTP before a route runs, and what its output and logs show. Real uvicorn servers on
loopback (in-process thread, or `orbit serve` as a child process), real sockets."""

from __future__ import annotations

import asyncio
import socket
import time
from pathlib import Path

import httpx
import pytest

from server.recording.client import (
    ParticipantClient,
    ScriptedParticipant,
    register_participant,
    ws_url,
)
from server.recording.robustness import drill_protocol
from server.recording.serving import ServerProcess, ServerThread
from server.settings import Settings

TOKEN = "http-hardening-" + "k" * 24
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("http")
    settings = Settings(
        db_url=f"sqlite:///{tmp / 'http.db'}",
        port=0,
        token=TOKEN,
        runs_dir=tmp / "runs",
        finetune_process=False,
    )
    with ServerThread(settings) as srv:
        yield srv


def _raw(port: int, request: bytes, wait_s: float = 3.0) -> tuple[bytes, float]:
    """Send `request` (headers, and only what body it holds) and read the answer."""
    t0 = time.monotonic()
    with socket.create_connection(("127.0.0.1", port), timeout=wait_s) as s:
        s.sendall(request)
        try:
            data = s.recv(65536)
        except TimeoutError:
            data = b""
    return data, time.monotonic() - t0


def test_token_is_checked_before_the_body_is_read(server):
    # Declares 900 KB and sends none of it: answered at once, the body never awaited.
    req = (
        b"POST /api/studies HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Content-Length: 900000\r\n\r\n"
    )
    data, dt = _raw(server.settings.port, req)
    assert data.startswith(b"HTTP/1.1 401"), data[:100]
    assert dt < 2.0


def test_body_over_the_cap_is_413_before_reading(server):
    req = (
        b"POST /api/studies HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Authorization: Bearer " + TOKEN.encode() + b"\r\nContent-Length: 5000000\r\n\r\n"
    )
    data, _ = _raw(server.settings.port, req)
    assert data.startswith(b"HTTP/1.1 413"), data[:100]

    def chunks():  # no Content-Length: the cap counts while streaming
        for _ in range(30):
            yield b" " * 65536

    r = httpx.post(server.base_url + "/api/studies", headers=AUTH, content=chunks())
    assert r.status_code == 413 and "exceeds 1000000" in r.json()["detail"]
    # normal requests are untouched
    assert httpx.get(server.base_url + "/api/studies", headers=AUTH).status_code == 200


def test_token_in_the_url_is_not_accepted(server):
    r = httpx.get(server.base_url + f"/api/studies?token={TOKEN}")
    assert r.status_code == 401
    sid = httpx.post(
        server.base_url + "/api/studies",
        headers=AUTH,
        json={"name": "exp", "protocol": drill_protocol(episodes=1)},
    ).json()["id"]
    assert (
        httpx.get(server.base_url + f"/api/studies/{sid}/export?token={TOKEN}").status_code == 401
    )
    # the export runs in a child process: allow for its start-up on a loaded machine
    r = httpx.get(server.base_url + f"/api/studies/{sid}/export", headers=AUTH, timeout=120)
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"


def test_security_headers_and_no_public_api_docs(server):
    for path in ("/", "/api/health", "/p/whatever", "/static/participant.js"):
        h = httpx.get(server.base_url + path).headers
        assert h["x-frame-options"] == "DENY", path
        assert "frame-ancestors 'none'" in h["content-security-policy"]
        assert h["x-content-type-options"] == "nosniff"
        assert h["referrer-policy"] == "no-referrer"
    assert httpx.get(server.base_url + "/docs").status_code == 404
    assert httpx.get(server.base_url + "/openapi.json").status_code == 404
    assert httpx.get(server.base_url + "/api/openapi.json").status_code == 401
    assert httpx.get(server.base_url + "/api/openapi.json", headers=AUTH).status_code == 200


def test_failed_tokens_are_slowed_and_rate_bounded_but_never_lock_out(tmp_path):
    settings = Settings(
        db_url=f"sqlite:///{tmp_path / 'f.db'}",
        port=0,
        token=TOKEN,
        runs_dir=tmp_path,
        auth_failure_delay_s=0.25,
    )
    with ServerThread(settings) as srv:

        async def timed(http: httpx.AsyncClient, token: str) -> tuple[int, float]:
            r = await http.get("/api/studies", headers={"Authorization": f"Bearer {token}"})
            return r.status_code, time.monotonic()

        async def burst(tokens: list[str]) -> tuple[list[tuple[int, float]], float]:
            async with httpx.AsyncClient(base_url=srv.base_url, timeout=60) as http:
                t0 = time.monotonic()
                return list(await asyncio.gather(*(timed(http, t) for t in tokens))), t0

        # 24 guesses at once: at most 4 answered per 0.25 s, so >= 1.5 s in all; past 20 a
        # minute from one address they are told 429 (after the same wait)
        res, t0 = asyncio.run(burst([f"x{i}" for i in range(24)]))
        assert sorted(c for c, _ in res) == [401] * 20 + [429] * 4, res
        assert max(t for _, t in res) - t0 >= 1.5
        # 12 more guesses and the right token at once: the right one is neither refused nor
        # queued behind them (they need >= 0.75 s; it is answered before the last of them)
        res, _ = asyncio.run(burst([f"y{i}" for i in range(12)] + [TOKEN]))
        right_code, right_t = res[-1]
        assert right_code == 200
        assert right_t < max(t for _, t in res[:-1])


def test_short_token_refused():
    with pytest.raises(ValueError, match="16"):
        Settings(token="12345678")


def test_serve_prints_no_password_and_no_given_token(tmp_path, postgres_url):
    """`orbit serve` on a PostgreSQL URL with a password (the test server trusts loopback,
    so the password is not needed, but it is in the URL like on a real deployment)."""
    import sqlalchemy as sa

    url = sa.engine.make_url(postgres_url).set(password="pg-Secret-9f1c")
    url_s = url.render_as_string(hide_password=False)
    log = tmp_path / "serve.log"
    with ServerProcess(url_s, tmp_path / "runs", TOKEN, log_path=log) as srv:
        httpx.get(srv.base_url + "/api/health")
    out = log.read_text()
    assert "ORBIT study server on" in out and "***" in out
    assert "pg-Secret-9f1c" not in out
    assert TOKEN not in out


def test_pretraining_child_gets_the_url_from_the_environment(tmp_path, monkeypatch):
    from server.live.jobs import JobRunner

    # The child fails fast (no such study), and a process that has exited shows an empty
    # /proc/<pid>/cmdline and environ. So the child's interpreter is held at start-up, by a
    # sitecustomize on its PYTHONPATH, until this test has read /proc and says go.
    gate = tmp_path / "gate"
    gate.mkdir()
    go = tmp_path / "go"
    (gate / "sitecustomize.py").write_text(
        "import pathlib, time\n"
        f"_go = pathlib.Path({str(go)!r})\n"
        "_t = time.monotonic()\n"
        "while not _go.exists() and time.monotonic() - _t < 120:\n"
        "    time.sleep(0.02)\n"
    )
    monkeypatch.setenv("PYTHONPATH", str(gate))
    url = "sqlite:///" + str(tmp_path / "p.db")
    secret_url = url + "?x-password=pw-Secret-77"  # a query no SQLite driver minds
    runner = JobRunner(tmp_path)
    job = runner.start_pretrain(1, secret_url, "nosuchstudy", tmp_path / "ck.pt", "tiny")
    try:
        deadline = time.monotonic() + 60
        cmdline = b""
        while b"server.live.pretrain_job" not in cmdline and time.monotonic() < deadline:
            time.sleep(0.02)  # `nice` execs the interpreter under the same pid
            cmdline = Path(f"/proc/{job.proc.pid}/cmdline").read_bytes()
        environ = Path(f"/proc/{job.proc.pid}/environ").read_bytes()
        assert job.proc.poll() is None  # still alive, so /proc was the child's own
    finally:
        go.touch()
        job.proc.wait(300)
    assert b"server.live.pretrain_job" in cmdline
    assert all("pw-Secret-77" not in a for a in job.args)
    assert b"pw-Secret-77" not in cmdline and b"pw-Secret-77" in environ
    assert job.status == "failed"  # no such study: the child said so ...
    assert "no study named 'nosuchstudy'" in "\n".join(job.tail())


def test_server_log_of_a_whole_study_has_no_secret_and_no_token(tmp_path):
    """`orbit serve --log-level debug` (access log on) while a scripted participant goes
    through a whole study (calibration, episodes) and the experimenter API is used; then the
    log must not contain the participant's secret, nor the token, anywhere."""
    log = tmp_path / "server.log"
    proto = drill_protocol(episodes=2, max_steps=8)
    with ServerProcess(
        tmp_path / "study.db",
        tmp_path / "runs",
        TOKEN,
        log_path=log,
        extra=["--log-level", "debug"],
    ) as srv:

        async def go() -> tuple[str, int]:
            reg = await register_participant(srv.base_url, TOKEN, "logged", proto)
            async with httpx.AsyncClient(base_url=srv.base_url) as http:
                assert (await http.get(f"/p/{reg['secret']}")).status_code == 200
                assert (await http.get(f"/api/participant/{reg['secret']}")).status_code == 200
                # a token in a URL (refused) is not logged either
                assert (await http.get(f"/api/studies?token={TOKEN}")).status_code == 401
                assert (await http.get("/api/live", headers=AUTH)).status_code == 200
            c = await ParticipantClient(ws_url(srv.base_url, reg["secret"])).connect()
            stats = await ScriptedParticipant(c, fps=30).run(deadline=time.monotonic() + 90)
            await c.close()
            return reg["secret"], len(stats.episodes)

        secret, episodes = asyncio.run(go())
    text = log.read_text()
    assert episodes == 2
    assert "/ws/participant/***" in text and "GET /p/***" in text  # the lines are there
    assert secret not in text and secret[:12] not in text
    assert TOKEN not in text


def test_redact_covers_every_secret_shape():
    from server.security import redact

    line = (
        '127.0.0.1:5 - "GET /p/AbC-12_x?token=tok123&y=1 HTTP/1.1" 200 '
        '"WebSocket /ws/participant/S3cr3t" /api/participant/zz9 Authorization: Bearer abc.def'
    )
    out = redact(line)
    for s in ("AbC-12_x", "tok123", "S3cr3t", "zz9", "abc.def"):
        assert s not in out
    assert "y=1" in out and "/api/participant/***" in out


def test_monitor_binds_loopback_even_when_the_server_is_public(tmp_path):
    """The viser monitor has no login: `--host 0.0.0.0` alone no longer exposes it."""
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.recording.serving import free_port

    port = free_port()
    settings = Settings(
        db_url=f"sqlite:///{tmp_path / 'm.db'}",
        host="0.0.0.0",
        token=TOKEN,
        runs_dir=tmp_path / "runs",
        monitor_port=port,
    )
    with TestClient(create_app(settings)) as client:
        mon = client.app.state.monitor
        assert mon.cfg.host == "127.0.0.1"
        listening = _listening_addresses(port)
        assert listening and set(listening) <= {"0100007F", "0" * 24 + "01000000"}, listening


def _listening_addresses(port: int) -> list[str]:
    """Hex local addresses (as /proc/net/tcp{,6} write them) listening on `port`."""
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, hexport = local.split(":")
            if state == "0A" and int(hexport, 16) == port:  # 0A = LISTEN
                out.append(addr)
    return out
