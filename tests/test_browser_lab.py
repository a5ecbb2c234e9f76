"""A whole lab study from the pages alone, in a real browser (issue 16).

`orbit serve` (child process, temp SQLite, `--protocols` folder) and Debian's headless
Chromium through Playwright, whose fake webcam plays a Y4M video of gaze.testing's real face
photo looking right. The experimenter page is used for everything an experimenter does:
token, custom protocol pasted and checked, studies with non-default names, registration and
link, pretraining on the offline study picked on the page, live sessions, export. The
participant page runs the calibration with validation, offline episodes, phase A, waits for
the experimenter at phase B, phase B with fine-tuning, both surveys. Then interruptions
(reload, tab replaced and closed, server restarted mid-episode), a refused camera, a camera
without a face, bogus links, a wrong token, and both pages at 1024 px.

Every text the participant pages ever showed is collected (a MutationObserver) and checked
for Python exception names and tracebacks. Skipped only when Chromium or Playwright is
missing outside CI; with CI=true it must run.
"""

from __future__ import annotations

import io
import json
import re
import secrets
import sqlite3
import time
import zipfile
from pathlib import Path

import cv2
import httpx
import pytest
from test_browser import CHROMIUM, CHROMIUM_ARGS, _need_browser, face_frames

from server.recording.serving import ServerProcess, free_port

FPS = 15
EXCEPTION_TEXT = re.compile(r"\b[A-Z][A-Za-z]*(Error|Exception)\b|Traceback|File \"")

OFFLINE_TOML = """
name = "lab_offline"
title = "Offline collection (short)"
max_steps = 10
seed = 3
[calibration]
frames_per_target = 2
settle_s = 0.2
[[phases]]
id = "collect"
title = "Offline episodes"
interface = "directional"
episodes = 3
survey = false
instructions = "Look where you want the dot to go."
"""

STUDY_TOML = """
name = "lab_study"
title = "Lab study (short)"
max_steps = 10
seed = 5
calibrate_at_start = true
counterbalance = false
[calibration]
frames_per_target = 2
settle_s = 0.2
validation = ["left", "right"]
validation_frames = 2
[survey]
likert = ["I felt in control", "The system improved over time"]
free_text = ["Please describe your command strategy"]
[[phases]]
id = "A"
title = "Phase A"
interface = "directional"
episodes = 1
survey = true
instructions = "Look at the side of the screen the dot should move to."
[[phases]]
id = "B"
title = "Phase B"
interface = "orbit"
episodes = 2
finetune = true
calibrate = "never"
survey = true
instructions = "This interface learns how you use your gaze."
"""

# Collects every text the page shows (banner, dialogs, messages), also the short-lived ones,
# and keeps the streams getUserMedia handed out (to check that their tracks were stopped).
INIT_SCRIPT = """
window.__texts = new Set();
const __grab = () => { if (document.body) window.__texts.add(document.body.innerText); };
new MutationObserver(__grab).observe(
  document, {subtree: true, childList: true, characterData: true, attributes: true});
document.addEventListener('DOMContentLoaded', __grab);
window.__streams = [];
if (navigator.mediaDevices && navigator.mediaDevices.getUserMedia) {
  const orig = navigator.mediaDevices.getUserMedia.bind(navigator.mediaDevices);
  navigator.mediaDevices.getUserMedia = async (c) => {
    const s = await orig(c); window.__streams.push(s); return s;
  };
}
"""

LIVE_TRACKS = (
    "window.__streams.flatMap((s) => s.getTracks()).filter((t) => t.readyState === 'live').length"
)


def write_video(path: Path, seconds: float = 4.0) -> None:
    """The fake webcam: the face looking right (the video loops)."""
    with open(path, "wb") as f:
        f.write(f"YUV4MPEG2 W320 H240 F{FPS}:1 Ip A1:1 C420jpeg\n".encode())
        for bgr in face_frames("right", int(FPS * seconds), 7):
            f.write(b"FRAME\n" + cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV_I420).tobytes())


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    _need_browser()
    path = tmp_path_factory.mktemp("video") / "face_right.y4m"
    write_video(path)
    return path


@pytest.fixture(scope="module")
def pw(video):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        yield p


@pytest.fixture(scope="module")
def browser(pw, video):
    b = pw.chromium.launch(
        executable_path=str(CHROMIUM),
        args=[*CHROMIUM_ARGS, f"--use-file-for-fake-video-capture={video}"],
    )
    yield b
    b.close()


def serve(
    tmp_path: Path, protocols: dict[str, str], port: int | None = None, control_hz: float = 20
) -> ServerProcess:
    folder = tmp_path / "lab_protocols"
    folder.mkdir(exist_ok=True)
    for name, text in protocols.items():
        (folder / f"{name}.toml").write_text(text)
    token = secrets.token_urlsafe(18)
    return ServerProcess(
        tmp_path / "lab.db",
        tmp_path / "runs",
        token,
        port=port,
        log_path=tmp_path / "server.log",
        extra=["--protocols", str(folder), "--control-hz", str(control_hz)],
    )


def page_in(browser, width: int = 1280, height: int = 860, camera: bool = True):
    # bypass_csp: the server's Content-Security-Policy (no 'unsafe-eval') would block the
    # predicates wait_for_function evaluates in the page; the pages themselves need no eval.
    ctx = browser.new_context(
        viewport={"width": width, "height": height},
        permissions=["camera"] if camera else [],
        bypass_csp=True,
        accept_downloads=True,
    )
    page = ctx.new_page()
    page.add_init_script(INIT_SCRIPT)
    console: list[str] = []
    page.on("console", lambda m: console.append(f"{m.type}: {m.text}"))
    page.console_log = console  # read by diagnose() when a step fails
    return page


def diagnose(srv: ServerProcess, **pages) -> str:
    """What the pages showed and the server logged, for the failure message."""
    out = []
    for name, page in pages.items():
        try:
            out.append(f"--- {name}: banner {text_of(page, '#banner')!r}")
            out.append("    console: " + " | ".join(page.console_log[-8:]))
        except Exception as e:  # noqa: BLE001 - the page may be gone
            out.append(f"--- {name}: {e}")
    if srv.log_path and srv.log_path.exists():
        lines = srv.log_path.read_text(errors="replace").splitlines()
        out += ["--- server log:"] + [ln for ln in lines if "GET /api" not in ln][-25:]
    return "\n".join(out)


def text_of(page, selector: str) -> str:
    return page.text_content(selector) or ""


def wait_text(page, selector: str, needle: str, timeout: float = 30_000) -> None:
    page.wait_for_function(
        "([s, n]) => (document.querySelector(s)?.textContent || '').includes(n)",
        arg=[selector, needle],
        timeout=timeout,
    )


def seen_texts(page) -> list[str]:
    return page.evaluate("[...window.__texts]")


def assert_no_exception_text(texts: list[str]) -> None:
    bad = [t for t in texts if EXCEPTION_TEXT.search(t)]
    assert not bad, f"the participant saw exception text: {bad[:2]}"


def login(page, base: str, token: str) -> None:
    page.goto(base + "/")
    page.fill("#token", token)
    page.click("#tokenForm button")
    page.wait_for_selector("#authState.ok")


def calibrate(page) -> None:
    page.wait_for_selector("#btnCalibrate:not([disabled])", timeout=30_000)
    page.wait_for_function(
        "document.querySelector('#camStats').textContent.includes('frames')", timeout=30_000
    )
    page.click("#btnCalibrate")
    page.wait_for_selector("#calib:not(.hidden)", timeout=10_000)
    page.wait_for_selector("#calib.hidden", state="attached", timeout=60_000)


def study_id(api: httpx.Client, name: str) -> int:
    return next(s["id"] for s in api.get("/api/studies").json() if s["name"] == name)


def test_a_fresh_experimenter_runs_the_whole_study_from_the_pages(tmp_path, browser):
    srv = serve(tmp_path, {"lab_study": STUDY_TOML})
    t0 = time.monotonic()
    with srv:
        token = srv.cmd[srv.cmd.index("--token") + 1]
        api = httpx.Client(
            base_url=srv.base_url, headers={"Authorization": f"Bearer {token}"}, timeout=30
        )
        pages: dict = {}
        try:
            exp = pages["experimenter"] = page_in(browser)
            login(exp, srv.base_url, token)

            # -- the offline study from a pasted protocol, under a name of the lab's choosing
            exp.click("#customProtocol summary")
            exp.fill("#protocolText", OFFLINE_TOML.replace("episodes = 3", "episodes = 0"))
            exp.click("#btnCheckProtocol")
            wait_text(exp, "#protocolCheck", "phases.0.episodes")
            assert "at least 1 item" not in text_of(exp, "#protocolCheck")  # one problem, once
            exp.fill("#protocolText", OFFLINE_TOML)
            exp.click("#btnCheckProtocol")
            wait_text(exp, "#protocolCheck", "Valid")
            assert exp.input_value("#protocolSelect") == "__custom__"
            exp.fill("#studyName", "expert_pool_7")
            exp.click("#createStudy button[type=submit]")
            wait_text(exp, "#studyTitle", "expert_pool_7")
            exp.fill("#participantCode", "E1")
            exp.click("#addParticipant button")
            exp.wait_for_selector("#newLinkHref")
            e1_link = exp.get_attribute("#newLinkHref", "href")
            assert e1_link.startswith(srv.base_url + "/p/")
            assert exp.is_visible("#btnCopyLink")

            # -- offline episodes in the participant page (auto-continue runs them back to back)
            off = pages["offline"] = page_in(browser)
            off.goto(e1_link)
            calibrate(off)
            wait_text(off, "#banner", "Offline episodes begins")
            off.click("#btnStart")
            wait_text(off, "#banner", "study is complete", timeout=90_000)
            off.wait_for_function(f"{LIVE_TRACKS} === 0", timeout=10_000)  # camera released

            # -- the main study from the --protocols folder; the page warns: no policy yet
            exp.select_option("#protocolSelect", "lab_study")
            wait_text(exp, "#protocolInfo", "calibration validated")
            exp.fill("#studyName", "pilot_lab_b")
            exp.click("#createStudy button[type=submit]")
            wait_text(exp, "#studyTitle", "pilot_lab_b")
            wait_text(exp, "#policyState", "ORBIT phases cannot start yet")
            assert exp.get_attribute("#studies button[aria-pressed=true]", "data-study") == str(
                study_id(api, "pilot_lab_b")
            )
            exp.fill("#participantCode", "P1")
            exp.click("#addParticipant button")
            wait_text(exp, "#newLink", "Link for P1")
            p1_link = exp.get_attribute("#newLinkHref", "href")

            # -- phase A: calibration with validation, an episode, the survey
            par = pages["participant"] = page_in(browser)
            par.goto(p1_link)
            calibrate(par)
            wait_text(par, "#banner", "accuracy")
            wait_text(par, "#banner", "Phase A begins")
            par.click("#btnStart")
            par.wait_for_selector("#survey[open]", timeout=60_000)
            wait_text(exp, "#participants", "1 / 3")  # the participants table follows by itself
            for i in range(2):
                par.check(f"#likertTable input[name=q{i}][value='5']")
            par.fill("#freeText textarea", "I looked where the dot should go.")
            par.click("#surveyForm button[type=submit]")

            # -- phase B without a policy: the participant waits, the experimenter is told
            wait_text(par, "#banner", "Please wait for the experimenter", timeout=30_000)
            assert par.is_disabled("#btnStart")
            wait_text(exp, "#live", "waiting for you")
            live_text = text_of(exp, "#live")
            assert "expert_pool_7" in live_text and "pilot_lab_b" in live_text  # every study's
            assert "no ORBIT checkpoint" in live_text
            assert re.search(r"\d+% accuracy", live_text)  # the validation result, per participant

            # -- pretraining from the page: the offline study and the scale picked there
            assert exp.input_value("#pretrainSource") == "expert_pool_7"
            assert "3 complete episodes" in text_of(exp, "#pretrainSource")
            exp.select_option("#pretrainScale", "tiny")
            wait_text(exp, "#pretrainInfo", "on the 3 complete episodes")
            exp.click("#btnPretrain")
            wait_text(exp, "#jobs", "running", timeout=10_000)
            wait_text(exp, "#jobs", "done", timeout=240_000)
            wait_text(exp, "#policyState", "ORBIT policy ready", timeout=10_000)

            # -- phase B begins by itself on the participant page; Start is off while loading
            wait_text(par, "#banner", "Phase B begins", timeout=20_000)
            par.click("#btnStart")
            assert par.is_disabled("#btnStart")
            par.keyboard.press("Enter")  # a second start while the policy loads: nothing happens
            par.wait_for_selector("#survey[open]", timeout=120_000)
            for i in range(2):
                par.check(f"#likertTable input[name=q{i}][value='3']")
            par.click("#surveyForm button[type=submit]")
            wait_text(par, "#banner", "study is complete", timeout=30_000)
            par.wait_for_function(f"{LIVE_TRACKS} === 0", timeout=10_000)
            # the fine-tuning update after B's first episode, shown in Live sessions
            exp.wait_for_function(
                "[...document.querySelectorAll('#live tbody tr')].some((r) =>"
                " r.textContent.includes('P1') && /[1-9]\\d* updates/.test(r.textContent))",
                timeout=120_000,
            )

            # -- export from the page, checked against the database
            with exp.expect_download() as dl:
                exp.click("#btnExport")  # fetch with the Bearer header, saved from a blob
            archive = zipfile.ZipFile(dl.value.path())
            texts = seen_texts(par) + seen_texts(off)
            main_sid = study_id(api, "pilot_lab_b")
            jobs = api.get("/api/jobs").json()
        except Exception as e:  # say what the pages showed and the server logged
            raise AssertionError(diagnose(srv, **pages)) from e
    wall = time.monotonic() - t0
    print(f"lab flow in the browser: {wall:.0f} s")

    assert_no_exception_text(texts)
    assert not any("cannot start" in t for t in texts)
    assert [j["status"] for j in jobs] == ["done"]
    pretrained = json.loads(Path(jobs[0]["out"]).with_suffix(".json").read_text())
    assert pretrained["source_study"] == "expert_pool_7" and pretrained["episodes"] == 3

    con = sqlite3.connect(tmp_path / "lab.db")
    rows = con.execute(
        "SELECT e.id, e.status, e.length, s.phase, e.interface_kind FROM episodes e "
        "JOIN sessions s ON s.id = e.session_id WHERE s.study_id = ? ORDER BY e.id",
        (main_sid,),
    ).fetchall()
    assert [(r[1], r[3]) for r in rows] == [("complete", "A"), ("complete", "B"), ("complete", "B")]
    assert [r[4] for r in rows] == ["directional", "orbit", "orbit"]
    n_steps = con.execute(
        "SELECT COUNT(*) FROM steps st JOIN episodes e ON e.id = st.episode_id "
        "JOIN sessions s ON s.id = e.session_id WHERE s.study_id = ?",
        (main_sid,),
    ).fetchone()[0]
    n_answers = con.execute(
        "SELECT COUNT(*) FROM survey_responses r JOIN sessions s ON s.id = r.session_id "
        "WHERE s.study_id = ?",
        (main_sid,),
    ).fetchone()[0]
    (cal_params,) = con.execute(
        "SELECT c.params FROM calibrations c JOIN sessions s ON s.id = c.session_id "
        "WHERE s.study_id = ?",
        (main_sid,),
    ).fetchone()
    assert "accuracy" in json.loads(cal_params)["validation"]

    summary = json.loads(archive.read("study.json"))
    assert summary["study"]["name"] == "pilot_lab_b"
    assert summary["counts"] == {
        "episodes": 3,
        "complete": 3,
        "steps": n_steps,
        "survey_answers": n_answers,
    }
    assert n_answers == 2 * 3 and sum(r[2] for r in rows) == n_steps
    episodes_csv = archive.read("episodes.csv").decode().splitlines()
    assert len(episodes_csv) == 1 + len(rows)
    assert len(archive.read("steps.csv").decode().splitlines()) == 1 + n_steps
    import numpy as np

    npz = np.load(io.BytesIO(archive.read("episodes.npz")))
    assert npz["lengths"].tolist() == [r[2] for r in rows]
    assert len(summary["calibrations"]) == 1


def episode_rows(db: Path, code: str) -> list[tuple]:
    con = sqlite3.connect(db)
    try:
        return con.execute(
            "SELECT e.status, e.meta FROM episodes e JOIN sessions s ON s.id = e.session_id "
            "JOIN participants p ON p.id = s.participant_id WHERE p.label = ? ORDER BY e.id",
            (code,),
        ).fetchall()
    finally:
        con.close()


def wait_rows(db: Path, code: str, n: int, timeout: float = 30.0) -> list[tuple]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rows = episode_rows(db, code)
        if len(rows) >= n and all(r[0] != "open" for r in rows[:n]):
            return rows
        time.sleep(0.2)
    raise AssertionError(f"{code}: {n} closed episodes expected, got {episode_rows(db, code)}")


LONG_TOML = """
name = "lab_long"
max_steps = 400
[calibration]
frames_per_target = 2
settle_s = 0.2
[[phases]]
id = "A"
title = "Phase A"
interface = "directional"
episodes = 3
survey = false
"""


INTERRUPT_HZ = 4
"""Control rate of the interruption test: slow enough that the random walk of a constant-gaze
calibration does not reach the goal (and end the episode) before the interruption."""


def running_episode(page, steps: int = 3, timeout: float = 30_000) -> None:
    """Wait until the page runs an episode that has taken about `steps` steps."""
    page.wait_for_function("state.episodeRunning", timeout=timeout)
    time.sleep(steps / INTERRUPT_HZ)


def abort_reasons(rows: list[tuple]) -> list[str | None]:
    return [json.loads(r[1] or "{}").get("abort_reason") for r in rows]


def test_interrupted_sessions_resume_at_the_servers_stage(tmp_path, browser):
    """Reload mid-episode, the link opened in a second tab, the tab closed, and the server
    restarted mid-episode: each time the page shows the stage the server says (never a stale
    episode over a frozen scene), auto-continue resumes, and the store says what happened."""
    port = free_port()
    srv = serve(tmp_path, {"lab_long": LONG_TOML}, port=port, control_hz=INTERRUPT_HZ)
    db = tmp_path / "lab.db"
    srv.start()
    try:
        token = srv.cmd[srv.cmd.index("--token") + 1]
        api = httpx.Client(
            base_url=srv.base_url, headers={"Authorization": f"Bearer {token}"}, timeout=30
        )
        sid = api.post("/api/studies", json={"name": "resume", "protocol": "lab_long"}).json()["id"]
        link = api.post(f"/api/studies/{sid}/participants", json={"code": "R1"}).json()["link"]
        page = page_in(browser)
        page.goto(link)
        calibrate(page)
        page.click("#btnStart")
        running_episode(page)

        # -- reload mid-episode: the episode is aborted, the page says "press Start"
        page.reload()
        wait_text(page, "#banner", "Start (or Enter)", timeout=30_000)
        assert "Allow the camera" not in text_of(page, "#banner")
        page.wait_for_selector("#btnStart:not([disabled])", timeout=20_000)
        rows = wait_rows(db, "R1", 1)
        assert rows[0][0] == "aborted" and abort_reasons(rows) == ["participant disconnected"]

        # -- the server restarts mid-episode: the page reconnects, shows the server's stage and
        # auto-continue runs the interrupted episode again
        page.click("#btnStart")
        running_episode(page)
        srv.stop()
        wait_text(page, "#banner", "connection to the study server was lost", timeout=20_000)
        assert page.evaluate("view.scene") is None  # no frozen scene under a stale banner
        srv.start()
        wait_text(page, "#conn", "connected", timeout=40_000)
        page.wait_for_function("state.episodeRunning", timeout=30_000)
        wait_text(page, "#banner", "Episode 1 of 3")
        rows = wait_rows(db, "R1", 2)
        assert abort_reasons(rows)[1] == "server stopped"

        # -- the link opened in another tab: the old tab gives way and releases its camera
        other = page_in(browser)
        other.goto(link)
        wait_text(page, "#fatal", "opened in another window", timeout=20_000)
        page.wait_for_function(f"{LIVE_TRACKS} === 0", timeout=10_000)
        assert page.is_hidden("#stage")
        # -- ... which is then closed mid-episode
        wait_text(other, "#banner", "Start (or Enter)", timeout=30_000)
        other.click("#btnStart")
        running_episode(other)
        texts = seen_texts(page) + seen_texts(other)
        other.context.close()
        rows = wait_rows(db, "R1", 4)
        assert [r[0] for r in rows] == ["aborted"] * 4, rows
        assert abort_reasons(rows)[2:] == ["participant disconnected"] * 2
    finally:
        srv.stop()
    assert_no_exception_text(texts)


def test_camera_refused_no_face_bogus_links_and_a_wrong_token(tmp_path, pw, browser):
    nocam = STUDY_TOML.replace('name = "lab_study"', 'name = "lab_nocam"').replace(
        "validation_frames = 2", "validation_frames = 2\nstall_timeout_s = 2\nmin_accuracy = 0.9"
    )
    srv = serve(tmp_path, {"lab_nocam": nocam})
    with srv:
        token = srv.cmd[srv.cmd.index("--token") + 1]
        api = httpx.Client(
            base_url=srv.base_url, headers={"Authorization": f"Bearer {token}"}, timeout=30
        )
        sid = api.post("/api/studies", json={"name": "cams", "protocol": "lab_nocam"}).json()["id"]
        links = [
            api.post(f"/api/studies/{sid}/participants", json={"code": c}).json()["link"]
            for c in ("C1", "C2", "C3")
        ]
        texts: list[str] = []

        # -- a camera the participant refuses: said plainly, Calibrate stays off
        strict = pw.chromium.launch(
            executable_path=str(CHROMIUM),
            args=[a for a in CHROMIUM_ARGS if a != "--use-fake-ui-for-media-stream"],
        )
        try:
            page = page_in(strict, camera=False)
            page.goto(links[0])
            wait_text(page, "#banner", "Camera access was refused", timeout=20_000)
            wait_text(page, "#conn", "connected")
            time.sleep(0.5)
            assert page.is_disabled("#btnCalibrate") and page.is_disabled("#btnStart")
            texts += seen_texts(page)
        finally:
            strict.close()

        # -- a camera that sees no face (Chromium's own test pattern): the calibration gives
        # up after calibration.stall_timeout_s, and Cancel works
        plain = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = page_in(plain)
            page.goto(links[1])
            page.wait_for_selector("#btnCalibrate:not([disabled])", timeout=30_000)
            page.click("#btnCalibrate")
            page.wait_for_selector("#calib:not(.hidden)")
            wait_text(page, "#banner", "no face was seen", timeout=15_000)
            assert page.is_hidden("#calib")
            page.wait_for_selector("#btnCalibrate:not([disabled])", timeout=10_000)
            page.click("#btnCalibrate")
            page.wait_for_selector("#calib:not(.hidden)")
            page.click("#calibCancel")
            wait_text(page, "#banner", "Calibration cancelled")
            assert page.is_hidden("#calib")
            texts += seen_texts(page)
        finally:
            plain.close()

        # -- a calibration below calibration.min_accuracy (the video looks right throughout
        # the left/right validation): rejected, stored so, asked again, shown to the experimenter
        page = page_in(browser)
        page.goto(links[2])
        calibrate(page)
        wait_text(page, "#banner", "not accurate enough")
        page.wait_for_function("state.progress && state.progress.stage === 'calibrate'")
        assert page.is_disabled("#btnStart") and not page.is_disabled("#btnCalibrate")
        live = [s for s in api.get("/api/live").json() if s["code"] == "C3"]
        assert live[0]["calibration"]["accepted"] is False
        assert live[0]["calibration"]["validation"]["accuracy"] < 0.9
        texts += seen_texts(page)
        page.context.close()

        # -- bogus links: a clear page, no empty box, no camera, no reconnect loop
        page = page_in(browser)
        sockets: list[str] = []
        page.on("websocket", lambda ws: sockets.append(ws.url))
        page.goto(srv.base_url + "/p/not-a-real-link")
        wait_text(page, "#fatal", "not valid", timeout=20_000)
        assert page.is_hidden("#stage")
        page.wait_for_function(f"{LIVE_TRACKS} === 0", timeout=10_000)
        time.sleep(2.0)
        assert len(sockets) == 1, sockets
        page.goto(srv.base_url + "/p/")
        wait_text(page, "#fatal", "needs a participant link")
        texts += seen_texts(page)
        assert httpx.get(srv.base_url + "/favicon.ico").status_code == 200

        # -- a wrong token is refused once, then the page stops asking
        exp = page_in(browser)
        calls: list[str] = []
        exp.on("request", lambda r: calls.append(r.url) if "/api/" in r.url else None)
        exp.goto(srv.base_url + "/")
        exp.fill("#token", "not-the-token")
        exp.click("#tokenForm button")
        wait_text(exp, "#authState", "token refused")
        n = len(calls)
        time.sleep(3.0)
        assert len(calls) == n, calls[n:]
        # the right one starts it again
        exp.fill("#token", token)
        exp.click("#tokenForm button")
        exp.wait_for_selector("#authState.ok")
        time.sleep(2.5)
        assert len(calls) > n + 2
    assert_no_exception_text(texts)


# Every visible, enabled control of the page: the element at its centre must be the control
# itself (or inside it). A panel drawn over a button (the studies' buttons under the
# participants panel below ~1100 px) fails this.
COVERED = """
() => {
  const out = [];
  for (const el of document.querySelectorAll('button, input, select, textarea, a[href], summary')) {
    const r = el.getBoundingClientRect();
    const st = getComputedStyle(el);
    if (!r.width || !r.height || st.visibility === 'hidden') continue;
    if (el.closest('.hidden, dialog:not([open])')) continue;
    el.scrollIntoView({block: 'center', inline: 'center'});
    const q = el.getClientRects()[0];  // a link wrapped over lines: its first line's box
    const x = q.left + q.width / 2, y = q.top + q.height / 2;
    const top = document.elementFromPoint(x, y);
    const label = top && top.tagName === 'LABEL' && top.contains(el);
    const ok = top && (top === el || el.contains(top) || label);
    if (!ok) {
      const what = top ? `${top.tagName}#${top.id}.${top.className}` : 'nothing';
      out.push(`${el.tagName}#${el.id || ''}.${el.className} covered by ${what}`);
    }
  }
  return out;
}
"""


def test_both_pages_work_at_1024_px(tmp_path, browser):
    srv = serve(tmp_path, {"lab_study": STUDY_TOML})
    shots = tmp_path / "shots"
    shots.mkdir()
    with srv:
        token = srv.cmd[srv.cmd.index("--token") + 1]
        api = httpx.Client(
            base_url=srv.base_url, headers={"Authorization": f"Bearer {token}"}, timeout=30
        )
        sid = api.post(
            "/api/studies", json={"name": "a_rather_long_study_name_2026", "protocol": "lab_study"}
        ).json()["id"]
        api.post("/api/studies", json={"name": "offline_pool", "protocol": "offline_collection"})
        links = [
            api.post(f"/api/studies/{sid}/participants", json={"code": c}).json()["link"]
            for c in ("W01", "W02")
        ]
        par = page_in(browser, 1024, 768)
        par.goto(links[0])
        par.wait_for_selector("#btnCalibrate:not([disabled])", timeout=30_000)
        exp = page_in(browser, 1024, 768)
        login(exp, srv.base_url, token)
        exp.click(f"#studies button[data-study='{sid}']")
        exp.fill("#participantCode", "W03")
        exp.click("#addParticipant button")
        wait_text(exp, "#newLink", "Link for W03")
        exp.click("#customProtocol summary")
        wait_text(exp, "#live", "W01")
        for name, page in (("experimenter", exp), ("participant", par)):
            covered = page.evaluate(COVERED)
            assert covered == [], f"{name} page at 1024 px: {covered}"
            width = page.evaluate("document.documentElement.scrollWidth")
            assert width <= 1024, f"{name} page scrolls sideways at 1024 px ({width} px)"
            page.screenshot(path=str(shots / f"{name}_1024.png"), full_page=True)
        # The studies' own buttons can be clicked (they were under the participants panel).
        for s in api.get("/api/studies").json():
            exp.click(f"#studies button[data-study='{s['id']}']")
            wait_text(exp, "#studyTitle", s["name"])
            assert exp.get_attribute(
                f"#studies button[data-study='{s['id']}']", "aria-pressed"
            ) == ("true")
