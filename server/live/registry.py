"""Registry of live sessions: one `LiveSession` per participant, created on first connect."""

from __future__ import annotations

import asyncio
from typing import Any

from server.live.context import LiveContext
from server.live.records import ParticipantRef
from server.live.session import LiveSession


class LiveRegistry:
    """participant id -> LiveSession (kept after a disconnect, so a reconnect finds its policy)."""

    def __init__(self, ctx: LiveContext) -> None:
        self.ctx = ctx
        self._sessions: dict[int, LiveSession] = {}
        self._lock = asyncio.Lock()

    async def session_for(self, ref: ParticipantRef) -> LiveSession:
        async with self._lock:
            sess = self._sessions.get(ref.participant_id)
            if sess is None:
                protocol = await self.ctx.db(self.ctx.records.study_protocol, ref.study_id)
                sess = LiveSession(self.ctx, ref, protocol)
                self._sessions[ref.participant_id] = sess
            return sess

    def get(self, participant_id: int) -> LiveSession | None:
        return self._sessions.get(participant_id)

    def snapshots(self, study_id: int | None = None) -> list[dict[str, Any]]:
        return [
            s.snapshot()
            for s in self._sessions.values()
            if study_id is None or s.ref.study_id == study_id
        ]

    async def drain(self, timeout_s: float = 30.0) -> None:
        """Shutdown: let closing connections write their aborted episodes, and running
        fine-tuning updates finish, before the pools and the store close."""
        for s in list(self._sessions.values()):
            for fut in (s._cleanup, s.policy._chain if s.policy is not None else None):
                if fut is not None and not fut.done():
                    try:
                        await asyncio.wait_for(asyncio.shield(fut), timeout_s)
                    except Exception:  # noqa: BLE001 - best effort at shutdown
                        pass
