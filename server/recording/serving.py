"""Run the study server for replays, tests and benchmarks: in this process (a uvicorn
thread) or as a child process (`orbit serve`), on a free loopback port."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_healthy(
    base_url: str, timeout: float = 60.0, proc: subprocess.Popen | None = None
) -> dict:
    deadline = time.monotonic() + timeout
    last = ""
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"server exited with code {proc.returncode} before it was healthy")
        try:
            r = httpx.get(base_url + "/api/health", timeout=2.0)
            if r.status_code == 200:
                return r.json()
            last = f"{r.status_code} {r.text[:200]}"
        except httpx.HTTPError as e:
            last = str(e)
        time.sleep(0.1)
    raise TimeoutError(f"server at {base_url} not healthy after {timeout} s ({last})")


class ServerThread:
    """`create_app(settings)` served by uvicorn in a daemon thread (one process, real sockets)."""

    def __init__(self, settings: Any, pipeline_factory: Any = None) -> None:
        import uvicorn

        from server.app import create_app, uvicorn_options

        if not settings.port:
            settings.port = free_port()
        self.settings = settings
        self.base_url = f"http://127.0.0.1:{settings.port}"
        cfg = uvicorn.Config(
            create_app(settings, pipeline_factory),
            host="127.0.0.1",
            port=settings.port,
            log_level="warning",
            lifespan="on",
            **uvicorn_options(settings),  # as `orbit serve`
        )
        self.server = uvicorn.Server(cfg)
        self._thread = threading.Thread(target=self.server.run, name="orbit-server", daemon=True)

    def __enter__(self) -> ServerThread:
        self._thread.start()
        wait_healthy(self.base_url)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self._thread.join(30)


class ServerProcess:
    """`orbit serve` as a child process (so a test can kill -9 it)."""

    def __init__(
        self,
        db: Path,
        runs_dir: Path,
        token: str,
        port: int | None = None,
        extra: list[str] | None = None,
        log_path: Path | None = None,
        env: dict[str, str] | None = None,
    ) -> None:
        self.port = port or free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.cmd = [
            str(Path(sys.executable).with_name("orbit")),
            "serve",
            "--db",
            str(db),
            "--port",
            str(self.port),
            "--host",
            "127.0.0.1",
            "--token",
            token,
            "--runs-dir",
            str(runs_dir),
            *(extra or []),
        ]
        self.log_path = log_path
        self.env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 90.0) -> ServerProcess:
        out = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL  # noqa: SIM115
        self.proc = subprocess.Popen(
            self.cmd, stdout=out, stderr=subprocess.STDOUT, env=self.env, start_new_session=True
        )
        wait_healthy(self.base_url, timeout, self.proc)
        return self

    def kill9(self) -> None:
        """SIGKILL: no shutdown code runs (a power cut, the OOM killer)."""
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.kill9()

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        with contextlib.suppress(Exception):
            self.stop()
