"""Real browser end to end: `orbit serve` (child process, temp SQLite) + headless Debian
Chromium (/usr/bin/chromium via Playwright) whose fake webcam plays a Y4M video made from
gaze.testing's real face photo. The eyes in the video look at the calibration targets in
the protocol's order, timed to the calibration (settle time, frames per target), then the
page runs one episode. Asserts what the page shows and the rows in SQLite.

Skipped (with the reason) only when /usr/bin/chromium or Playwright is missing outside CI;
with CI set to any true value (1, true, yes, as tests/conftest.py reads it) it must run.
"""

from __future__ import annotations

import os
import secrets
import sqlite3
import sys
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from conftest import in_ci

from server.recording.serving import ServerProcess

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--use-fake-ui-for-media-stream",
    "--use-fake-device-for-media-stream",
]

FPS = 15
SETTLE_S = 2.0
FRAMES_PER_TARGET = 3
SEGMENT_S = 2.3
"""Video seconds per calibration target: settle + 3 frames at <= 15 fps + a round trip. Each
target's frames are taken ~SEGMENT_S / 2 into its segment, so the calibration may drift by
about +-1 s over the four targets and still see the right gaze."""
DIRECTIONS = ("left", "right", "top", "bottom")
SCREEN = {"left": (-1.0, 0.0), "right": (1.0, 0.0), "top": (0.0, 1.0), "bottom": (0.0, -1.0)}
EPISODE_S = 6.0
LOOP_S = SEGMENT_S * len(DIRECTIONS) + EPISODE_S


def _need_browser() -> None:
    missing = []
    if not CHROMIUM.is_file():
        missing.append(f"{CHROMIUM} (apt-get install chromium; scripts/system-deps.sh)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        missing.append("the playwright Python package (pip install -e .[dev])")
    if missing:
        if in_ci():
            ci = os.environ["CI"]
            pytest.fail(f"CI={ci} but the browser test cannot run: missing " + ", ".join(missing))
        pytest.skip("real-browser test needs " + ", ".join(missing))


@pytest.mark.parametrize(
    "ci,fails",
    [("true", True), ("1", True), ("yes", True), ("TRUE", True), (" Yes ", True)]
    + [("", False), ("0", False), ("false", False), ("no", False)],
)
def test_missing_browser_fails_in_ci_and_skips_outside(monkeypatch, tmp_path, ci, fails):
    """Any true CI value makes a missing browser a failure, not a skip."""
    monkeypatch.setenv("CI", ci)
    monkeypatch.setattr(sys.modules[__name__], "CHROMIUM", tmp_path / "no-chromium")
    outcome = pytest.fail.Exception if fails else pytest.skip.Exception
    with pytest.raises(outcome, match="cannot run: missing" if fails else "test needs"):
        _need_browser()


def face_frames(direction: str | None, n: int, seed: int) -> list[np.ndarray]:
    from gaze import testing

    g = testing.image_gaze(SCREEN[direction]) if direction else (0.0, 0.0)
    return [
        testing.face_frame(
            size=(320, 240), scale=0.55, dx=2 * np.sin(i / 4), gaze=g, noise=1.5, seed=seed + i % 8
        )
        for i in range(n)
    ]


def write_y4m(path: Path) -> None:
    """The fake webcam: looks at each calibration target in turn, then right (one loop)."""
    with open(path, "wb") as f:
        f.write(f"YUV4MPEG2 W320 H240 F{FPS}:1 Ip A1:1 C420jpeg\n".encode())
        plan = [(d, SEGMENT_S) for d in DIRECTIONS] + [("right", EPISODE_S)]
        for k, (d, secs) in enumerate(plan):
            for bgr in face_frames(d, int(round(FPS * secs)), 100 * k):
                f.write(b"FRAME\n" + cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV_I420).tobytes())


def protocol() -> dict:
    return {
        "name": "browser_e2e",
        "domain": "nav",
        "seed": 4,
        "max_steps": 25,
        "calibrate_at_start": True,
        "calibration": {
            "directions": list(DIRECTIONS),
            "frames_per_target": FRAMES_PER_TARGET,
            "settle_s": SETTLE_S,
        },
        "phases": [
            {
                "id": "A",
                "title": "Phase A",
                "interface": "directional",
                "episodes": 1,
                "survey": False,
            }
        ],
    }


def test_participant_page_calibrates_and_plays_an_episode(tmp_path):
    _need_browser()
    from playwright.sync_api import sync_playwright

    video = tmp_path / "face.y4m"
    write_y4m(video)
    db = tmp_path / "study.db"
    token = secrets.token_urlsafe(18)
    srv = ServerProcess(
        db, tmp_path / "runs", token, log_path=tmp_path / "server.log", extra=["--record-frames"]
    )
    with srv:
        api = httpx.Client(
            base_url=srv.base_url, headers={"Authorization": f"Bearer {token}"}, timeout=30
        )
        study = api.post("/api/studies", json={"name": "browser", "protocol": protocol()})
        assert study.status_code == 201, study.text
        part = api.post(
            f"/api/studies/{study.json()['id']}/participants", json={"code": "B01"}
        ).json()
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=str(CHROMIUM),
                args=[*CHROMIUM_ARGS, f"--use-file-for-fake-video-capture={video}"],
            )
            try:
                # bypass_csp: Playwright's wait_for_function evals its predicate in the page,
                # which the server's CSP (no unsafe-eval) forbids; the pages themselves run
                # under the CSP in tests/test_hardening_browser.py.
                page = browser.new_page(viewport={"width": 1280, "height": 860}, bypass_csp=True)
                console: list[str] = []
                page.on("console", lambda m: console.append(m.text))
                page.goto(f"{srv.base_url}/p/{part['secret']}")
                page.wait_for_selector("#btnCalibrate:not([disabled])", timeout=30_000)
                page.wait_for_function(
                    "document.querySelector('#conn').textContent.includes('connected')"
                )
                page.wait_for_function(
                    "document.querySelector('#camStats').textContent.includes('frames')",
                    timeout=30_000,
                )
                assert "participant B01" in page.text_content("#who")
                assert "calibration" in page.text_content("#banner").lower()
                # Click so that target 1's frames (SETTLE_S after the click) land mid-segment 1.
                lead = SETTLE_S - SEGMENT_S / 2
                for _ in range(400):
                    phase = page.evaluate("document.querySelector('#video').currentTime") % LOOP_S
                    if abs(phase - (LOOP_S - lead)) < 0.05:
                        break
                    time.sleep(0.02)
                page.click("#btnCalibrate")
                page.wait_for_function(
                    "document.querySelector('#calibWhich').textContent.includes('target 1 of 4 "
                    "(left)')",
                    timeout=10_000,
                )
                page.wait_for_function(
                    "document.querySelector('#calib').classList.contains('hidden')", timeout=60_000
                )
                assert page.text_content("#banner").startswith(
                    f"Calibration done ({4 * FRAMES_PER_TARGET} samples)"
                )
                page.wait_for_selector("#btnStart:not([disabled])", timeout=20_000)
                page.click("#btnStart")
                page.wait_for_function(
                    "document.querySelector('#banner').textContent.includes('Episode 1 of 1')",
                    timeout=20_000,
                )
                page.wait_for_function(
                    "document.querySelector('#progressText').textContent.includes('1 of 1 "
                    "episodes')"
                    " || document.querySelector('#banner').textContent.includes('study is "
                    "complete')",
                    timeout=60_000,
                )
                page.wait_for_function(
                    "document.querySelector('#banner').textContent.includes('study is complete')",
                    timeout=20_000,
                )
                stats = page.text_content("#camStats")
            finally:
                browser.close()
        live = api.get("/api/live").json()

    # What the server saw from the browser's own capture path.
    me = next(s for s in live if s["code"] == "B01")
    assert me["stage"] == "done" and me["frames"]["ok"] >= 4 * FRAMES_PER_TARGET, me
    assert "frames" in stats

    con = sqlite3.connect(db)
    ((n_cal, n_samples),) = con.execute(
        "SELECT COUNT(DISTINCT c.id), COUNT(*) FROM calibrations c JOIN calibration_samples cs "
        "ON cs.calibration_id = c.id"
    ).fetchall()
    assert (n_cal, n_samples) == (1, 4 * FRAMES_PER_TARGET)
    eps = con.execute(
        "SELECT e.status, e.length, (SELECT COUNT(*) FROM steps s WHERE s.episode_id = e.id), "
        "e.interface_kind FROM episodes e"
    ).fetchall()
    assert len(eps) == 1 and eps[0][0] == "complete" and eps[0][3] == "directional"
    assert 1 <= eps[0][1] == eps[0][2] <= 25, eps
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    # The samples of each target were taken while the video looked at it: the calibrated
    # estimator (fitted on them) puts each target's samples on the right side of the screen.
    labels = np.array(
        [r[0] for r in con.execute("SELECT target_label FROM calibration_samples ORDER BY idx")]
    )
    assert sorted(set(labels.tolist())) == [0, 1, 2, 3]
    from interface.directional import DirectionalInterface, direction_of

    (params,) = con.execute("SELECT params FROM calibrations").fetchone()
    import json

    iface = DirectionalInterface.from_dict(json.loads(params))
    feats = np.stack(
        [
            np.frombuffer(r[0], np.float32)
            for r in con.execute("SELECT feature FROM calibration_samples ORDER BY idx")
        ]
    )
    acc = float(np.mean(direction_of(iface.estimator.predict(feats)) == labels))
    print(f"browser calibration: train accuracy {acc:.2f} over {len(labels)} samples")
    assert acc >= 0.75, f"calibration labels do not follow the video's gaze (train accuracy {acc})"

    # The browser session was recorded (--record-frames): it replays exactly, step by step.
    from server.recording.replay import replay

    (recording,) = sorted((tmp_path / "runs" / "recordings").rglob("*.orbitrec"))
    report = replay(recording)
    bad = report["messages"]["mismatches"] + report["store"]["mismatches"]
    assert report["match"], f"the browser session does not replay exactly: {bad[:5]}"
    assert (
        report["store"]["steps_stored"] == eps[0][1] and report["store"]["calibrations_stored"] == 1
    )
