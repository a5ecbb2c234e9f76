"""Issue 15 item 10: an export runs on its own thread (not the db thread the live step
writes queue on), one at a time, written to a file as the episodes stream. The real app
(TestClient), a real SQLite file, the zip read back."""

from __future__ import annotations

import csv
import io
import threading
import zipfile
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from fastapi.testclient import TestClient

from interface.dataset import Episode
from server.app import create_app
from server.live.records import StudyRecords
from server.settings import Settings
from studies.store import EpisodeStore

TOKEN = "export-hardening-" + "e" * 20
AUTH = {"Authorization": f"Bearer {TOKEN}"}
PROTOCOL = {
    "name": "export_me",
    "calibrate_at_start": False,
    "phases": [{"id": "A", "interface": "orbit", "episodes": 50, "calibrate": "never"}],
}


def _seed(tmp_path, client: TestClient, n_episodes: int = 20, steps: int = 30) -> int:
    sid = client.post(
        "/api/studies", json={"name": "ex", "protocol": PROTOCOL}, headers=AUTH
    ).json()["id"]
    client.post(f"/api/studies/{sid}/participants", json={"code": "P01"}, headers=AUTH)
    rng = np.random.default_rng(0)
    with EpisodeStore(f"sqlite:///{tmp_path / 'ex.db'}") as store:
        rec = StudyRecords(store)
        ref = rec.participants(sid)[0]
        session = rec.ensure_block_session(ref, rec.study_protocol(sid).plan(ref.order)[0])
        for k in range(n_episodes):
            ep = Episode(
                "nav", k % 4,
                rng.normal(size=(steps, 4)).astype(np.float32),
                rng.normal(size=(steps, 4)).astype(np.float32),
                rng.normal(size=(steps, 128)).astype(np.float32),
                rng.integers(0, 4, steps), np.zeros(steps, np.float32), k % 2 == 0,
            )  # fmt: skip
            store.add_episode(ep, session, status="complete" if k % 3 else "aborted")
    return sid


def test_export_does_not_wait_for_the_db_thread_and_runs_one_at_a_time(tmp_path):
    settings = Settings(
        db_url=f"sqlite:///{tmp_path / 'ex.db'}", token=TOKEN, runs_dir=tmp_path / "runs"
    )
    with TestClient(create_app(settings)) as client, ThreadPoolExecutor(2) as pool:
        sid = _seed(tmp_path, client)
        ctx = client.app.state.ctx
        db_gate, export_gate = threading.Event(), threading.Event()
        try:
            # The db thread is busy (as under a queue of step writes): the export goes on.
            ctx.db_pool.submit(db_gate.wait)
            r = pool.submit(client.get, f"/api/studies/{sid}/export", headers=AUTH).result(60)
            assert r.status_code == 200
            with zipfile.ZipFile(io.BytesIO(r.content)) as z:
                rows = list(csv.reader(io.TextIOWrapper(z.open("steps.csv"), "utf-8")))
                # every state dimension (the seeded states have 4): id, t, 4 + 4, action, reward, x
                assert len(rows) == 1 + 20 * 30 and len(rows[0]) == 4 + 2 * 4 + 128
                assert rows[0][2:4] == ["state_0", "state_1"] and rows[0][6] == "next_state_0"
                assert "episodes.npz" in z.namelist()
            db_gate.set()
            # A second export while one runs is refused (429), the first one completes.
            ctx.export_pool.submit(export_gate.wait)
            first = pool.submit(client.get, f"/api/studies/{sid}/export", headers=AUTH)
            for _ in range(200):
                if ctx.export_busy:
                    break
                threading.Event().wait(0.01)
            second = client.get(f"/api/studies/{sid}/export", headers=AUTH)
            assert second.status_code == 429
            export_gate.set()
            assert first.result(60).status_code == 200
        finally:
            db_gate.set()
            export_gate.set()
        # the temporary files are gone once sent
        assert list((tmp_path / "runs" / "exports").iterdir()) == []
