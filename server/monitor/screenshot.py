"""Screenshot a running monitor with headless Chromium (Debian's /usr/bin/chromium via Playwright).

viser draws with WebGL; headless Chromium without a GPU needs SwiftShader (software
GL), hence `--use-gl=angle --use-angle=swiftshader --enable-unsafe-swiftshader`.
"""

from __future__ import annotations

import os
from pathlib import Path

CHROMIUM = os.environ.get("ORBIT_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--no-first-run",
    # software WebGL for the viser canvas
    "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
]


def capture(url: str, path: str | Path, width: int = 1600, height: int = 1000, settle_s: float = 6.0,
            timeout_s: float = 60.0) -> dict:
    """Load `url`, wait for the WebGL canvas and `settle_s` for the scene to stream, save a PNG.

    Returns {"path", "canvas": (w, h), "webgl": bool}.
    """
    from playwright.sync_api import sync_playwright

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(url, timeout=timeout_s * 1000)
            page.wait_for_selector("canvas", timeout=timeout_s * 1000)
            page.wait_for_timeout(settle_s * 1000)
            # Dismiss viser's "software WebGL rendering" toast so it does not cover the scene.
            for btn in page.locator(".mantine-Notification-closeButton").all():
                btn.click()
            page.wait_for_timeout(500)
            info = page.evaluate(
                """() => { const cs = [...document.querySelectorAll('canvas')];
                           cs.sort((a, b) => b.width * b.height - a.width * a.height);
                           const c = cs[0];
                           const gl = c.getContext('webgl2') || c.getContext('webgl');
                           return {w: c.width, h: c.height, webgl: !!gl}; }""")
            page.screenshot(path=str(out))
        finally:
            browser.close()
    return {"path": str(out), "canvas": (info["w"], info["h"]), "webgl": bool(info["webgl"])}
