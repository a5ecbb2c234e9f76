"""Screenshots of the participant and experimenter pages from a real headless Chromium.

    .venv/bin/python docs/screenshots/make_screenshots.py [--out docs/screenshots]

Starts the real server (uvicorn, loopback, a temporary SQLite file), registers a
participant, and opens their link in Debian's /usr/bin/chromium through Playwright. The
browser's fake camera plays a Y4M video made from gaze.testing's real face photo (the
irises move left/right/up/down every 2 s), so the frames that reach the server are real
webcam-like JPEGs from the browser's own capture path; the page really calibrates and
really drives the agent. Nothing on the pages is mocked.
"""

from __future__ import annotations

import argparse
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

TOKEN = "screenshot-token-0123"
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
CONTEXT = {"bypass_csp": True}
"""Browser-context options: the server's Content-Security-Policy (no 'unsafe-eval') would block
the predicates Playwright's wait_for_function evaluates in the page; the pages need no eval
themselves (tests/test_hardening_browser.py runs them under the CSP)."""


def write_face_y4m(path: Path, fps: int = 10, seconds_per_gaze: float = 2.0) -> None:
    """A 640x480 I420 Y4M clip of the face photo looking left, right, up, down in turn."""
    from gaze import testing

    gazes = [(-1.0, 0.0), (1.0, 0.0), (0.0, -1.0), (0.0, 1.0)]
    with open(path, "wb") as f:
        f.write(f"YUV4MPEG2 W640 H480 F{fps}:1 Ip A1:1 C420jpeg\n".encode())
        for k, g in enumerate(gazes):
            for i in range(int(fps * seconds_per_gaze)):
                bgr = testing.face_frame(
                    dx=6 * np.sin(i / 5), dy=-10, gaze=g, noise=1.5, seed=100 * k + i
                )
                f.write(b"FRAME\n")
                f.write(cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV_I420).tobytes())


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(db: Path, runs: Path, port: int):
    import uvicorn

    from server.app import create_app
    from server.settings import Settings

    app = create_app(Settings(db_url=f"sqlite:///{db}", token=TOKEN, runs_dir=runs, port=port))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    for _ in range(1200):  # up to 2 min: app start-up takes tens of seconds on a loaded machine
        if server.started:
            return server, thread
        time.sleep(0.1)
    raise RuntimeError("server did not start")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "screenshots")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        video = tmp / "face.y4m"
        write_face_y4m(video)
        port = free_port()
        server, thread = start_server(tmp / "study.db", tmp / "runs", port)
        base = f"http://127.0.0.1:{port}"
        h = {"Authorization": f"Bearer {TOKEN}"}
        api = httpx.Client(base_url=base, headers=h, timeout=30)
        api.post(
            "/api/studies", json={"name": "offline_expert", "protocol": "offline_collection"}
        ).raise_for_status()
        study = api.post(
            "/api/studies", json={"name": "pilot_2026", "protocol": "user_study"}
        ).json()
        links = [
            api.post(f"/api/studies/{study['id']}/participants", json={"code": c}).json()
            for c in ("P01", "P02")
        ]
        # A short demo protocol so the survey after a phase can be reached in seconds.
        demo = {
            "name": "survey_demo",
            "max_steps": 15,
            "calibration": {"frames_per_target": 8, "settle_s": 0.5},
            "phases": [{"id": "A", "title": "Phase A", "interface": "directional", "episodes": 1}],
        }
        sdemo = api.post("/api/studies", json={"name": "survey_demo", "protocol": demo}).json()
        demo_link = api.post(
            f"/api/studies/{sdemo['id']}/participants", json={"code": "D01"}
        ).json()
        # ORBIT first and no pretraining yet: the participant waits for the experimenter.
        wait = {
            "name": "wait_demo",
            "calibration": {"frames_per_target": 4, "settle_s": 0.3},
            "phases": [{"id": "B", "title": "Phase B", "interface": "orbit", "episodes": 5}],
        }
        swait = api.post("/api/studies", json={"name": "orbit_first", "protocol": wait}).json()
        wait_link = api.post(
            f"/api/studies/{swait['id']}/participants", json={"code": "W01"}
        ).json()

        def shot(page, name: str, **kw) -> None:
            page.screenshot(path=str(a.out / f"{name}.png"), **kw)

        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path="/usr/bin/chromium",
                args=[*CHROMIUM_ARGS, f"--use-file-for-fake-video-capture={video}"],
            )
            ctx = browser.new_context(
                viewport={"width": 1280, "height": 860}, permissions=["camera"], **CONTEXT
            )
            page = ctx.new_page()
            page.goto(links[0]["link"])
            page.wait_for_selector("#btnCalibrate:not([disabled])", timeout=20_000)
            page.wait_for_function(
                "document.querySelector('#camStats').textContent.includes('frames')", timeout=20_000
            )
            shot(page, "participant_start")
            page.click("#btnCalibrate")
            page.wait_for_function(
                "document.querySelector('#calibWhich').textContent.includes('target 2')",
                timeout=30_000,
            )
            time.sleep(0.8)  # let the dot finish its move and a few frames count
            shot(page, "participant_calibration")
            page.wait_for_function(
                "document.querySelector('#calibWhich').textContent.includes('check 2')",
                timeout=60_000,
            )
            time.sleep(0.8)
            shot(page, "participant_validation")
            page.wait_for_selector("#calib.hidden", state="attached", timeout=60_000)
            page.wait_for_selector("#btnStart:not([disabled])", timeout=20_000)
            time.sleep(0.5)
            shot(page, "participant_phase_begins")
            page.click("#btnStart")
            page.wait_for_function(
                "document.querySelector('#banner').textContent.includes('Episode')", timeout=20_000
            )
            time.sleep(6.0)  # ~33 control steps at 5.5 Hz
            shot(page, "participant_episode")

            wait_page = browser.new_context(
                viewport={"width": 1280, "height": 860}, permissions=["camera"], **CONTEXT
            ).new_page()
            wait_page.goto(wait_link["link"])
            wait_page.wait_for_selector("#btnCalibrate:not([disabled])", timeout=20_000)
            wait_page.click("#btnCalibrate")
            wait_page.wait_for_function(
                "document.querySelector('#banner').textContent"
                ".includes('wait for the experimenter')",
                timeout=60_000,
            )
            shot(wait_page, "participant_wait")

            exp = browser.new_context(
                viewport={"width": 1280, "height": 860}, **CONTEXT
            ).new_page()  # own window
            exp.goto(f"{base}/#token={TOKEN}")
            exp.wait_for_function(
                "document.querySelectorAll('#studies tbody button').length == 4", timeout=20_000
            )
            exp.locator("#studies tbody button").nth(1).click()  # open pilot_2026
            exp.wait_for_function(
                "document.querySelector('#live tbody').textContent.includes('W01')", timeout=20_000
            )
            exp.select_option("#pretrainScale", "quick")
            time.sleep(2.5)
            shot(exp, "experimenter", full_page=True)
            exp.set_viewport_size({"width": 1024, "height": 768})
            exp.click("#customProtocol summary")
            exp.fill(
                "#protocolText",
                'name = "my_protocol"\n[[phases]]\nid = "A"\n'
                'interface = "directional"\nepisodes = 0\n',
            )
            exp.click("#btnCheckProtocol")
            exp.wait_for_function(
                "document.querySelector('#protocolCheck').textContent.includes('episodes')"
            )
            time.sleep(1.0)
            shot(exp, "experimenter_1024", full_page=True)

            demo_page = browser.new_context(
                viewport={"width": 1280, "height": 860}, permissions=["camera"], **CONTEXT
            ).new_page()
            demo_page.goto(demo_link["link"])
            demo_page.wait_for_selector("#btnCalibrate:not([disabled])", timeout=20_000)
            demo_page.click("#btnCalibrate")
            demo_page.wait_for_selector("#btnStart:not([disabled])", timeout=60_000)
            demo_page.click("#btnStart")
            demo_page.wait_for_selector("#survey[open]", timeout=60_000)
            demo_page.locator("#likertTable input[value='5']").first.check()
            shot(demo_page, "participant_survey")
            for i in range(8):
                demo_page.locator(f"#likertTable input[name=q{i}][value='5']").check()
            demo_page.click("#surveyForm button[type=submit]")
            demo_page.wait_for_function(
                "document.querySelector('#banner').textContent.includes('complete')",
                timeout=20_000,
            )
            # The done screen must not keep the camera's last status ("Face found ...", which
            # an earlier participant_done.png showed): the camera is off by then.
            hint = demo_page.text_content("#faceHint")
            if hint:
                raise SystemExit(f"done screen still shows a camera status: {hint!r}")
            shot(demo_page, "participant_done")

            bogus = browser.new_context(
                viewport={"width": 1280, "height": 860}, **CONTEXT
            ).new_page()
            bogus.goto(f"{base}/p/not-a-real-link")
            bogus.wait_for_selector("#fatal:not(.hidden)", timeout=20_000)
            shot(bogus, "participant_invalid_link")
            browser.close()

            # A browser whose camera prompt is refused (no fake-UI auto-accept).
            strict = pw.chromium.launch(
                executable_path="/usr/bin/chromium",
                args=[x for x in CHROMIUM_ARGS if x != "--use-fake-ui-for-media-stream"],
            )
            refused = strict.new_context(
                viewport={"width": 1280, "height": 860}, **CONTEXT
            ).new_page()
            refused.goto(links[1]["link"])
            refused.wait_for_function(
                "document.querySelector('#banner').textContent.includes('refused')",
                timeout=20_000,
            )
            shot(refused, "participant_camera_refused")
            strict.close()
        snap = api.get("/api/live").json()
        print({s["code"]: (s["stage"], s["frames"]) for s in snap})
        server.should_exit = True
        thread.join(10)
    for f in sorted(a.out.glob("participant_*.png")) + sorted(a.out.glob("experimenter*.png")):
        print(f)


if __name__ == "__main__":
    main()
