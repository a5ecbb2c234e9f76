"""Who may call what.

- Experimenter routes (/api/...) need the token set when the server starts
  (`orbit serve --token ...`), sent as ``Authorization: Bearer <token>`` (never in the
  URL: URLs land in logs and browser history). server/security.py checks it before the
  body is read; the dependency here checks it again for each route.
- A participant link carries its own secret (/p/<secret>, /ws/participant/<secret>);
  the secret is stored only as a SHA-256 hash and reaches only that participant's
  session. No token is needed for it, and it grants nothing else.
"""

from __future__ import annotations

import hmac

from fastapi import Depends, HTTPException, Request, WebSocket, status

from server.live.context import LiveContext
from server.live.records import ParticipantRef


def get_ctx(request: Request) -> LiveContext:
    return request.app.state.ctx


def require_experimenter(request: Request, ctx: LiveContext = Depends(get_ctx)) -> None:
    """Dependency: 401 unless the request carries the experimenter token."""
    header = request.headers.get("authorization", "")
    given = header[7:].strip() if header.lower().startswith("bearer ") else ""
    if not given or not hmac.compare_digest(given.encode(), ctx.settings.token.encode()):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            detail="experimenter token missing or wrong (Authorization: Bearer <token>)",
            headers={"WWW-Authenticate": "Bearer"},
        )


async def participant_from_secret(ctx: LiveContext, secret: str) -> ParticipantRef | None:
    """The participant this link secret belongs to, or None."""
    if not secret or len(secret) > 200:
        return None
    return await ctx.db(ctx.records.participant_by_secret, secret)


def ws_ctx(websocket: WebSocket) -> LiveContext:
    return websocket.app.state.ctx
