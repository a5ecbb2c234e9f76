"""Background jobs started from the experimenter page (pretraining ORBIT on a study's data).

A job is a child process (`nice`d, output to a log file), not a thread: pretraining is
minutes to hours of CPU work and must not compete for the server's GIL with the live
frame loop. Its checkpoint lands at runs/server/study-<id>/pretrained.pt, where orbit
phases of that study look first (LiveContext.base_checkpoint).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DB_URL_ENV = "ORBIT_PRETRAIN_DB_URL"
"""Environment variable that hands the pretraining child its database URL."""


@dataclass
class Job:
    """One background process."""

    id: int
    kind: str
    study_id: int
    args: list[str]
    log_path: Path
    out_path: Path
    started_at: float = field(default_factory=time.time)
    proc: subprocess.Popen | None = None
    ended_at: float | None = None

    @property
    def status(self) -> str:
        if self.proc is None:
            return "pending"
        rc = self.proc.poll()
        if rc is None:
            return "running"
        if self.ended_at is None:
            self.ended_at = time.time()
        return "done" if rc == 0 and self.out_path.is_file() else "failed"

    def tail(self, n: int = 20) -> list[str]:
        try:
            return self.log_path.read_text(errors="replace").splitlines()[-n:]
        except OSError:
            return []

    def summary(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "kind": self.kind,
            "study_id": self.study_id,
            "status": self.status,
            "started_at": self.started_at,
            "ended_at": self.ended_at,
            "out": str(self.out_path),
            "returncode": None if self.proc is None else self.proc.poll(),
            "log_tail": self.tail(),
        }


class JobRunner:
    """Starts and tracks jobs; at most one running job per study and kind."""

    def __init__(self, runs_dir: Path) -> None:
        self.runs_dir = Path(runs_dir)
        self.jobs: dict[int, Job] = {}

    def start_pretrain(
        self,
        study_id: int,
        db_url: str,
        source_study: str,
        out_path: Path,
        scale: str = "paper",
        seed: int = 0,
        center: bool = False,
    ) -> Job:
        for j in self.jobs.values():
            if j.study_id == study_id and j.kind == "pretrain" and j.status == "running":
                raise RuntimeError(
                    f"study {study_id} already has a running pretraining job ({j.id})"
                )
        job_id = len(self.jobs) + 1
        log_path = self.runs_dir / f"study-{study_id}" / f"pretrain-job{job_id}.log"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        # The database URL (with its password) goes through the environment, not argv:
        # any user on the machine can read a process's command line (ps).
        args = [
            sys.executable,
            "-m",
            "server.live.pretrain_job",
            "--study",
            source_study,
            "--out",
            str(out_path),
            "--scale",
            scale,
            "--seed",
            str(seed),
            *(["--center"] if center else []),
        ]
        if os.name == "posix" and Path("/usr/bin/nice").exists():
            args = ["/usr/bin/nice", "-n", "10", *args]
        job = Job(job_id, "pretrain", study_id, args, log_path, Path(out_path))
        with open(log_path, "w") as log:
            job.proc = subprocess.Popen(
                args,
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=Path(__file__).resolve().parents[2],
                env={**os.environ, DB_URL_ENV: db_url},
            )
        self.jobs[job_id] = job
        return job

    def stop_all(self) -> None:
        for j in self.jobs.values():
            if j.proc is not None and j.proc.poll() is None:
                j.proc.terminate()
