"""The study server: `create_app(settings)` builds the FastAPI app (tests call it directly).

/                         -> experimenter page (web/experimenter.html)
/p/<secret>               -> participant page for one participant link
/ws/participant/<secret>  -> that participant's WebSocket (server/live/protocol.py)
/api/...                  -> experimenter REST API (token), /api/health (open)
/static/...               -> web/ (plain HTML/JS/CSS, no build step)
"""

from __future__ import annotations

import asyncio
import functools
import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from server.live.context import LiveContext
from server.live.jobs import JobRunner
from server.live.protocol import PROTOCOL_VERSION
from server.live.registry import LiveRegistry
from server.routers import experimenter, participant
from server.security import EdgeGuard, install_log_redaction
from server.settings import Settings
from web import WEB_DIR

log = logging.getLogger("orbit.server")


async def _keep_leases(ctx: LiveContext, ttl_s: float) -> None:
    """Renew this server's episode leases every ttl/3, and abort episodes whose owner
    stopped renewing (a crashed server sharing the database)."""
    while True:
        await asyncio.sleep(ttl_s / 3.0)
        try:
            await ctx.db(ctx.store.heartbeat, ctx.instance_id)
            gone = await ctx.db(
                functools.partial(
                    ctx.store.abort_open_episodes,
                    "left open (its server stopped renewing the lease)",
                    stale_after_s=ttl_s,
                    unowned=False,
                )
            )
            if gone:
                log.warning("aborted %d episode(s) of a server that stopped: %s", len(gone), gone)
        except Exception:  # a database hiccup: try again next period
            log.exception("could not renew episode leases")


def uvicorn_options(settings: Settings) -> dict[str, Any]:
    """Keyword arguments for uvicorn.run / uvicorn.Config that every way of serving the app
    shares (`orbit serve`, benchmarks/bench_server.py).

    * ws_max_size: the WebSocket layer refuses a message above settings.max_message_bytes
      before it is buffered whole (the session checks again, with a clear error).
    * ws_per_message_deflate off: the heavy traffic is webcam frames, JPEG, which deflate
      cannot shrink; negotiated, a browser deflates every frame it sends and the server
      inflates it, for nothing (a yappi profile at 16 participants: ~1.5 % of server CPU).
    """
    return {"ws_max_size": settings.max_message_bytes, "ws_per_message_deflate": False}


def create_app(settings: Settings, pipeline_factory: Callable[[], Any] | None = None) -> FastAPI:
    """The app. `pipeline_factory` builds one gaze pipeline per frame thread (default:
    gaze.GazePipeline(featurizer=settings.featurizer))."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        try:
            import torch

            torch.set_num_threads(settings.torch_threads)
        except ImportError:  # pragma: no cover - torch is a hard dependency
            pass
        install_log_redaction()  # now: uvicorn has configured its loggers by this point
        ctx = LiveContext(settings, pipeline_factory)
        app.state.ctx = ctx
        app.state.registry = LiveRegistry(ctx)
        app.state.jobs = JobRunner(settings.runs_dir)
        # Episodes left "open" by a crashed server (kill -9, power loss) are kept with the
        # steps they had, marked aborted; done before any session can open a new one. Only
        # this server's own (same instance id), expired or unowned ones: other live servers
        # on the same database are recording theirs (docs/deploy.md).
        ttl = float(getattr(settings, "lease_ttl_s", 30.0))
        aborted = ctx.store.abort_open_episodes(owner=ctx.instance_id, stale_after_s=ttl)
        if aborted:
            log.warning(
                "marked %d episode(s) left open by a previous server as aborted: %s",
                len(aborted),
                aborted,
            )
        heartbeat = asyncio.create_task(_keep_leases(ctx, ttl))
        app.state.monitor = None
        if settings.monitor_port is not None:
            from server.monitor import start_monitor

            # Same process, own threads: it reads the store itself and draws the live states
            # the sessions push into its feed (server/live/session.py `_tick`).
            # The monitor has no authentication: loopback unless --monitor-host says otherwise.
            mhost = getattr(settings, "monitor_host", "127.0.0.1")
            app.state.monitor = start_monitor(ctx.store.url, port=settings.monitor_port, host=mhost)
            ctx.live_feed = app.state.monitor.feed
            log.info("viser monitor on http://%s:%d/", mhost, app.state.monitor.port)
        try:
            yield
        finally:
            heartbeat.cancel()
            await app.state.registry.drain()
            if app.state.monitor is not None:
                ctx.live_feed = None
                app.state.monitor.stop()
            app.state.jobs.stop_all()
            ctx.close()

    # The API schema is served behind the token (/api/*), and no docs UI (it loads its
    # scripts from a CDN).
    app = FastAPI(
        title="ORBIT study server",
        version="0.1.0",
        lifespan=lifespan,
        openapi_url="/api/openapi.json",
        docs_url=None,
        redoc_url=None,
    )
    app.add_middleware(
        EdgeGuard,
        token=settings.token,
        max_body_bytes=getattr(settings, "max_body_bytes", 1_000_000),
        failure_delay_s=getattr(settings, "auth_failure_delay_s", 0.25),
    )
    app.include_router(participant.router)
    app.include_router(experimenter.router)

    @app.get("/api/health", tags=["meta"])
    @app.get("/healthz", tags=["meta"])  # liveness probe of the Docker HEALTHCHECK (docs/deploy.md)
    async def health() -> dict:
        return {"ok": True, "protocol_version": PROTOCOL_VERSION, "control_hz": settings.control_hz}

    @app.get("/", include_in_schema=False)
    async def experimenter_page() -> FileResponse:
        return FileResponse(WEB_DIR / "experimenter.html", headers={"Cache-Control": "no-store"})

    @app.get("/favicon.ico", include_in_schema=False)
    async def favicon() -> FileResponse:  # browsers ask for it whatever the pages say
        return FileResponse(WEB_DIR / "favicon.svg", media_type="image/svg+xml")

    app.mount("/static", StaticFiles(directory=WEB_DIR), name="static")
    return app
