"""Screenshot a running monitor with headless Chromium (Debian's /usr/bin/chromium via Playwright).

viser draws with WebGL; headless Chromium without a GPU needs SwiftShader (software
GL), hence `--use-gl=angle --use-angle=swiftshader --enable-unsafe-swiftshader`.
"""

from __future__ import annotations

import os
from pathlib import Path

CHROMIUM = os.environ.get("ORBIT_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    # software WebGL for the viser canvas
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]


def capture(
    url: str,
    path: str | Path,
    width: int = 1600,
    height: int = 1000,
    settle_s: float = 6.0,
    timeout_s: float = 60.0,
) -> dict:
    """Load `url`, wait for the WebGL canvas and `settle_s` for the scene to stream, save a PNG.

    Returns {"path", "canvas": (w, h), "webgl": bool}.
    """
    from playwright.sync_api import Error as PlaywrightError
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
            # Cosmetic: a toast that closes or animates away under load must not fail the
            # capture (an unbounded click waited 30 s for it and raised).
            for btn in page.locator(".mantine-Notification-closeButton").all():
                try:
                    btn.click(timeout=2000)
                except PlaywrightError:
                    pass
            # A toast whose close click timed out (seen at load 5) would still cover the
            # top-left of the scene: hide any that are left.
            page.add_style_tag(content=".mantine-Notification-root { display: none !important; }")
            page.wait_for_timeout(500)
            info = page.evaluate(
                """() => { const cs = [...document.querySelectorAll('canvas')];
                           cs.sort((a, b) => b.width * b.height - a.width * a.height);
                           const c = cs[0];
                           const gl = c.getContext('webgl2') || c.getContext('webgl');
                           return {w: c.width, h: c.height, webgl: !!gl}; }"""
            )
            page.screenshot(path=str(out), timeout=timeout_s * 1000)  # fonts load slowly under load
        finally:
            browser.close()
    return {"path": str(out), "canvas": (info["w"], info["h"]), "webgl": bool(info["webgl"])}


def drive_live_episodes(
    feed, ckpt: str | Path, participant: int = 3, episodes: int = 3, seed: int = 0
) -> list[dict]:
    """Feed the monitor the way the live server does: step ORBIT episodes one control tick at a
    time (a recorded-gaze user, the checkpoint's policy) and push every state into `feed`.

    Episodes run in parallel (one feed session each) so the screenshot shows several live
    tracks; latency is the measured time of the interface's `act` per tick.
    """
    import time as _time

    import numpy as np

    from interface.domains import make_batch_domain
    from interface.orbit.agent import OrbitAgent
    from interface.users import RecordedGazeUser

    rng = np.random.default_rng(seed)
    itf = OrbitAgent.load(ckpt).as_interface()
    user = RecordedGazeUser("nav", participant, session="default")
    env = make_batch_domain("nav", episodes)
    states = env.reset(rng, np.arange(episodes) % env.n_goals)
    user.reset(env.goals, rng)
    itf.reset(episodes)
    for i in range(episodes):
        feed.push(f"demo-{i}", states[i], t=0, goal=int(env.goals[i]))
    for t in range(1, env.max_steps + 1):
        if env.done.all():
            break
        t0 = _time.perf_counter()
        actions = itf.act(states, user.command(states))
        ms = 1000.0 * (_time.perf_counter() - t0)
        was_done = env.done.copy()
        states, success, done = env.step(actions)
        for i in np.flatnonzero(~was_done):
            feed.push(
                f"demo-{i}",
                states[i],
                t=t,
                goal=int(env.goals[i]),
                latency_ms=ms,
                done=bool(done[i]),
                success=bool(env.succeeded[i]),
            )
    return [
        {"goal": int(env.goals[i]), "steps": int(env.steps[i]), "success": bool(env.succeeded[i])}
        for i in range(episodes)
    ]


def main(argv: list[str] | None = None) -> None:
    """python -m server.monitor.screenshot --db URL --ckpt PT --out PNG: monitor + live demo +
    PNG."""
    import argparse

    from server.monitor.app import Monitor, MonitorConfig
    from server.monitor.feed import LiveFeed

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--db", required=True)
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument(
        "--participant", type=int, default=3, help="X2T recording for the live episodes"
    )
    ap.add_argument("--live-episodes", type=int, default=3)
    args = ap.parse_args(argv)
    feed = LiveFeed()
    mon = Monitor(MonitorConfig(db_url=args.db, port=0, ckpt=Path(args.ckpt)), feed=feed).start()
    try:
        live = drive_live_episodes(feed, args.ckpt, args.participant, args.live_episodes)
        info = capture(f"http://127.0.0.1:{mon.port}/", args.out, width=1600, height=1250)
    finally:
        mon.stop()
    print({"live_episodes": live, **info})


if __name__ == "__main__":
    main()
