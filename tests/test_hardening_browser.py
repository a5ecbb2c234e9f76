"""Issue 15 items 4 and 7 in a real browser: the participant and experimenter pages work
under the server's Content-Security-Policy (no violation, the WebSocket and fetch go
through), and the export downloads with a Bearer fetch + blob. `orbit serve` as a child
process, headless Chromium (/usr/bin/chromium) with a fake camera."""

from __future__ import annotations

import secrets
import time
import zipfile

import httpx
from test_browser import CHROMIUM, CHROMIUM_ARGS, _need_browser, protocol, write_y4m

from server.recording.serving import ServerProcess

# Records every CSP violation the page's own code triggers (injected by CDP, so the CSP
# does not apply to this script itself).
WATCH_CSP = """
window.__csp = [];
document.addEventListener('securitypolicyviolation',
  (e) => window.__csp.push(e.violatedDirective + ' ' + e.blockedURI));
"""


def _until(page, expression: str, timeout_s: float = 30.0) -> None:
    """Poll `expression` with page.evaluate (CDP evaluation, not the page's eval)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if page.evaluate(expression):
            return
        time.sleep(0.1)
    raise AssertionError(f"not true after {timeout_s} s: {expression}")


def test_pages_work_under_the_csp_and_export_downloads_with_a_header(tmp_path):
    _need_browser()
    from playwright.sync_api import sync_playwright

    video = tmp_path / "face.y4m"
    write_y4m(video)
    token = secrets.token_urlsafe(18)
    log = tmp_path / "server.log"
    with ServerProcess(tmp_path / "b.db", tmp_path / "runs", token, log_path=log) as srv:
        api = httpx.Client(
            base_url=srv.base_url, headers={"Authorization": f"Bearer {token}"}, timeout=30
        )
        sid = api.post("/api/studies", json={"name": "csp", "protocol": protocol()}).json()["id"]
        part = api.post(f"/api/studies/{sid}/participants", json={"code": "C01"}).json()
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=str(CHROMIUM),
                args=[*CHROMIUM_ARGS, f"--use-file-for-fake-video-capture={video}"],
            )
            try:
                ctx = browser.new_context(accept_downloads=True)
                ctx.add_init_script(WATCH_CSP)
                page = ctx.new_page()
                response = page.goto(f"{srv.base_url}/p/{part['secret']}")
                assert "frame-ancestors 'none'" in response.headers["content-security-policy"]
                # the page's scripts ran, its WebSocket connected, the camera frames flow
                _until(page, "document.querySelector('#conn').textContent.includes('connected')")
                _until(page, "document.querySelector('#camStats').textContent.includes('frames')")
                assert page.evaluate("window.__csp") == []

                exp = ctx.new_page()
                exp.goto(f"{srv.base_url}/")
                exp.fill("#token", token)
                exp.click("#tokenForm button[type=submit]")
                _until(exp, "document.querySelector('#authState').textContent.includes('accepted')")
                _until(exp, "document.querySelectorAll('#participants tbody tr').length > 0")
                # a whole poll done (the pretraining text above the button is filled in before
                # the live table): a click during that layout shift can miss the button
                _until(exp, "document.querySelector('#liveStamp').textContent.includes('updated')")
                with exp.expect_download(timeout=60_000) as dl:
                    exp.click("#btnExport")
                path = dl.value.path()
                assert dl.value.suggested_filename == "csp-export.zip"
                with zipfile.ZipFile(path) as z:
                    assert "study.json" in z.namelist()
                assert exp.evaluate("window.__csp") == []
            finally:
                browser.close()
    text = log.read_text()
    assert "/export?token" not in text and token not in text
    assert '"GET /api/studies/' in text and '/export HTTP/1.1" 200' in text
