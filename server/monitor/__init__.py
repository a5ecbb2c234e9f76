"""The experimenter's viser monitor (server/monitor/app.py) and its live feed (feed.py).

`push_live_state` / `LIVE_FEED` import nothing heavy, so the server can push live
states whether or not a monitor runs; `start_monitor` imports viser lazily.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from server.monitor.feed import LIVE_FEED, LiveFeed, push_live_state

if TYPE_CHECKING:
    from server.monitor.app import Monitor


def start_monitor(db_url: str, port: int = 8080, host: str = "127.0.0.1", **kw: Any) -> Monitor:
    """Start the viser monitor in background threads (see server.monitor.app.start_monitor)."""
    from server.monitor.app import start_monitor as _start

    return _start(db_url, port=port, host=host, **kw)


__all__ = ["LIVE_FEED", "LiveFeed", "push_live_state", "start_monitor"]
