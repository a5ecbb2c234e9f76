"""Participant routes: the page behind a link, and the session's WebSocket."""

from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException, WebSocket
from fastapi.responses import FileResponse

from server.auth import get_ctx, participant_from_secret, ws_ctx
from server.live.context import LiveContext
from server.live.protocol import PROTOCOL_VERSION
from web import WEB_DIR

router = APIRouter(tags=["participant"])


@router.get("/p", include_in_schema=False)
@router.get("/p/", include_in_schema=False)
async def participant_page_without_link() -> FileResponse:
    """The page itself says that it needs a participant link (instead of raw JSON)."""
    return FileResponse(WEB_DIR / "participant.html", headers={"Cache-Control": "no-store"})


@router.get("/p/{secret}", include_in_schema=False)
async def participant_page(secret: str) -> FileResponse:
    """The participant page; its script reads the secret from the URL and opens the WebSocket."""
    return FileResponse(WEB_DIR / "participant.html", headers={"Cache-Control": "no-store"})


@router.get("/api/participant/{secret}")
async def participant_info(secret: str, ctx: LiveContext = Depends(get_ctx)) -> dict:
    """Who this link belongs to (code and study only; no other participant is reachable)."""
    ref = await participant_from_secret(ctx, secret)
    if ref is None:
        raise HTTPException(404, detail="unknown participant link")
    return {
        "code": ref.code,
        "study_id": ref.study_id,
        "order": list(ref.order),
        "protocol_version": PROTOCOL_VERSION,
    }


@router.websocket("/ws/participant/{secret}")
async def participant_socket(websocket: WebSocket, secret: str) -> None:
    ctx = ws_ctx(websocket)
    ref = await participant_from_secret(ctx, secret)
    if ref is None:
        # Accept then close with a reason the page can show (a refused handshake has none).
        await websocket.accept()
        await websocket.send_json(
            {
                "v": PROTOCOL_VERSION,
                "type": "error",
                "code": "unknown_link",
                "message": "this participant link is not valid",
            }
        )
        await websocket.close(code=4404, reason="unknown participant link")
        return
    session = await websocket.app.state.registry.session_for(ref)
    await websocket.accept()
    await session.run(websocket)
