"""Experimenter REST API (every route needs the start-up token)."""

from __future__ import annotations

import asyncio
import os
import re
import tempfile
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import FileResponse, Response
from pydantic import BaseModel, Field
from starlette.background import BackgroundTask

from server.auth import get_ctx, require_experimenter
from server.live.context import LiveContext
from server.routers.export import export_in_child
from studies.protocol import (
    Protocol,
    ProtocolError,
    available_protocols,
    find_protocol,
    parse_protocol,
    parse_protocol_text,
)

router = APIRouter(
    prefix="/api", tags=["experimenter"], dependencies=[Depends(require_experimenter)]
)


# ---- models at the edge -------------------------------------------------------------------------
class StudyCreate(BaseModel):
    name: str = Field(min_length=1, max_length=128)
    """Study name (e.g. "user_study_2026")."""
    protocol: str | dict[str, Any]
    """A protocol name from studies/protocols, or a whole protocol document."""


class ParticipantCreate(BaseModel):
    code: str = Field(pattern=r"^[A-Za-z0-9_-]{1,32}$")
    """An opaque participant id such as "P07" (never a name)."""


class PretrainRequest(BaseModel):
    source_study: str | None = None
    """Study whose episodes are the offline data (default: the protocol's offline_study)."""
    scale: str = Field("paper", pattern=r"^(tiny|quick|cpu|paper)$")
    seed: int = 0
    center: bool = False
    """Centre each offline episode's gaze on the calibration it was recorded with; the live
    sessions of a study using the checkpoint then centre each participant's gaze on their own
    newest accepted calibration (interface/centering.py says why)."""


# ---- protocols -----------------------------------------------------------------------------------
class ProtocolText(BaseModel):
    text: str = Field(min_length=1, max_length=200_000)
    """A whole protocol file's text, pasted or uploaded on the experimenter page."""
    format: str = Field("toml", pattern=r"^(toml|json)$")


def protocol_summary(p: Protocol) -> dict:
    return {
        "name": p.name,
        "title": p.title,
        "description": p.description,
        "phases": [
            {
                "id": ph.id,
                "interface": ph.interface,
                "episodes": ph.episodes,
                "sessions": ph.sessions,
                "finetune": ph.finetune,
            }
            for ph in p.phases
        ],
        "counterbalance": p.counterbalance,
        "total_episodes": p.total_episodes,
        "offline_study": p.offline_study,
        "calibration": p.calibration.model_dump(mode="json"),
    }


@router.get("/protocols")
async def list_protocols(ctx: LiveContext = Depends(get_ctx)) -> list[dict]:
    out, seen = [], set()
    for d in ctx.settings.protocol_dirs:
        for name in available_protocols(d):
            if name in seen:  # the first folder that has a name wins, as in find_protocol
                continue
            seen.add(name)
            try:
                p = find_protocol(name, [d])
            except ProtocolError as e:
                out.append({"name": name, "error": str(e)})
                continue
            out.append({**protocol_summary(p), "folder": str(d)})
    return out


@router.post("/protocols/check")
async def check_protocol(body: ProtocolText) -> dict:
    """Validate a pasted/uploaded protocol without creating anything: 422 with the same
    messages a file or a posted document gets; else its summary and the validated document
    (what the page then posts to /api/studies)."""
    try:
        p = parse_protocol_text(body.text, body.format, source="posted protocol")
    except ProtocolError as e:
        raise HTTPException(422, detail=str(e)) from None
    return {**protocol_summary(p), "protocol": p.model_dump(mode="json")}


# ---- studies -------------------------------------------------------------------------------------
@router.post("/studies", status_code=201)
async def create_study(body: StudyCreate, ctx: LiveContext = Depends(get_ctx)) -> dict:
    try:
        if isinstance(body.protocol, str):  # a name only, never a path on this machine
            proto = find_protocol(body.protocol, ctx.settings.protocol_dirs)
        else:
            proto = parse_protocol(body.protocol, source="posted protocol")
    except ProtocolError as e:
        raise HTTPException(422, detail=str(e)) from None
    if await ctx.db(ctx.records.study_by_name, body.name) is not None:
        raise HTTPException(409, detail=f"a study named {body.name!r} exists already")
    sid = await ctx.db(ctx.records.create_study, body.name, proto)
    return {"id": sid, "name": body.name, "protocol": proto.name}


@router.get("/studies")
async def list_studies(ctx: LiveContext = Depends(get_ctx)) -> list[dict]:
    studies = await ctx.db(ctx.records.studies)
    counts = await ctx.db(ctx.records.complete_episode_counts)
    out = []
    for s in studies:
        parts = await ctx.db(ctx.records.participants, s["id"])
        c = counts.get(s["id"], {"episodes": 0, "steps": 0})
        out.append(
            {
                "id": s["id"],
                "name": s["name"],
                "protocol": s["protocol"].get("name"),
                "created_at": s["created_at"],
                "participants": len(parts),
                "complete_episodes": c["episodes"],
                "complete_steps": c["steps"],
            }
        )
    return out


async def _study_or_404(ctx: LiveContext, study_id: int) -> dict:
    s = await ctx.db(ctx.records.study, study_id)
    if s is None:
        raise HTTPException(404, detail=f"no study with id {study_id}")
    return s


@router.get("/studies/{study_id}")
async def get_study(study_id: int, ctx: LiveContext = Depends(get_ctx)) -> dict:
    s = await _study_or_404(ctx, study_id)
    proto = await ctx.db(ctx.records.study_protocol, study_id)
    parts = await ctx.db(ctx.records.participants, study_id)
    rows = []
    for p in parts:
        prog = await ctx.db(ctx.records.progress, p, proto.plan(p.order))
        rows.append(
            {
                "participant_id": p.participant_id,
                "code": p.code,
                "index": p.index,
                "order": list(p.order),
                "episodes_done": sum(b.complete for b in prog),
                "successes": sum(b.successes for b in prog),
                "total_episodes": proto.total_episodes,
            }
        )
    problem = await ctx.db(ctx.policy_problem, study_id, proto)
    has_orbit = any(ph.interface == "orbit" for ph in proto.phases)
    policy = {
        "needed": has_orbit,
        "ready": has_orbit and problem is None,
        "problem": problem,
        "pretraining": ctx.pretraining_info(study_id),
        "offline_study": await ctx.db(ctx.offline_study, study_id, proto.offline_study),
    }
    return {
        "id": s["id"],
        "name": s["name"],
        "protocol": s["protocol"],
        "participants": rows,
        "policy": policy,
    }


@router.post("/studies/{study_id}/participants", status_code=201)
async def register_participant(
    study_id: int, body: ParticipantCreate, request: Request, ctx: LiveContext = Depends(get_ctx)
) -> dict:
    await _study_or_404(ctx, study_id)
    proto = await ctx.db(ctx.records.study_protocol, study_id)
    try:
        ref, secret = await ctx.db(ctx.records.register_participant, study_id, body.code, proto)
    except ValueError as e:
        raise HTTPException(409, detail=str(e)) from None
    base = str(request.base_url).rstrip("/")
    return {
        "participant_id": ref.participant_id,
        "code": ref.code,
        "index": ref.index,
        "order": list(ref.order),
        "secret": secret,
        "link": f"{base}/p/{secret}",
    }


async def _participant_or_404(ctx: LiveContext, study_id: int, participant_id: int) -> Any:
    ref = await ctx.db(ctx.records.participant, study_id, participant_id)
    if ref is None:
        raise HTTPException(404, detail=f"no participant {participant_id} in study {study_id}")
    return ref


@router.post("/studies/{study_id}/participants/{participant_id}/revoke")
async def revoke_link(
    study_id: int, participant_id: int, request: Request, ctx: LiveContext = Depends(get_ctx)
) -> dict:
    """The participant's link opens nothing any more; a connected page is closed (4403)."""
    ref = await _participant_or_404(ctx, study_id, participant_id)
    n = await ctx.db(ctx.records.revoke_link, ref)
    session = request.app.state.registry.get(participant_id)
    if session is not None:
        await session.disconnect(4403, "participant link revoked")
    return {"participant_id": participant_id, "code": ref.code, "revoked": n}


@router.post("/studies/{study_id}/participants/{participant_id}/link", status_code=201)
async def reissue_link(
    study_id: int, participant_id: int, request: Request, ctx: LiveContext = Depends(get_ctx)
) -> dict:
    """A new link for the participant (the old one is revoked); progress is kept."""
    ref = await _participant_or_404(ctx, study_id, participant_id)
    secret = await ctx.db(ctx.records.reissue_link, ref)
    session = request.app.state.registry.get(participant_id)
    if session is not None:
        await session.disconnect(4403, "participant link re-issued")
    base = str(request.base_url).rstrip("/")
    return {
        "participant_id": participant_id,
        "code": ref.code,
        "secret": secret,
        "link": f"{base}/p/{secret}",
    }


@router.get("/studies/{study_id}/policy-events")
async def policy_events(study_id: int, ctx: LiveContext = Depends(get_ctx)) -> list[dict]:
    """The fine-tuning guard's swaps back and freezes (store table `policy_events`) of this
    study's participants, oldest first, each with the participant's code."""
    await _study_or_404(ctx, study_id)
    parts = await ctx.db(ctx.records.participants, study_id)
    codes = {p.participant_id: p.code for p in parts}
    rows = await ctx.db(ctx.records.guard_events, list(codes))
    return [{**r, "code": codes.get(r["participant_id"])} for r in rows]


# ---- live sessions, jobs, exports ----------------------------------------------------------------
@router.get("/live")
async def live_sessions(request: Request, study_id: int | None = None) -> list[dict]:
    return request.app.state.registry.snapshots(study_id)


@router.post("/studies/{study_id}/pretrain", status_code=202)
async def start_pretraining(
    study_id: int, body: PretrainRequest, request: Request, ctx: LiveContext = Depends(get_ctx)
) -> dict:
    await _study_or_404(ctx, study_id)
    proto = await ctx.db(ctx.records.study_protocol, study_id)
    source = body.source_study or proto.offline_study
    if not source:
        raise HTTPException(
            422,
            detail="choose the study whose episodes to pretrain on (source_study): "
            "this protocol names no offline_study",
        )
    src = await ctx.db(ctx.records.study_by_name, source)
    if src is None:
        raise HTTPException(422, detail=f"no study named {source!r} in this database")
    counts = await ctx.db(ctx.records.complete_episode_counts)
    if counts.get(src["id"], {}).get("episodes", 0) == 0:
        raise HTTPException(
            422, detail=f"study {source!r} has no complete episodes to pretrain on yet"
        )
    out = ctx.settings.runs_dir / f"study-{study_id}" / "pretrained.pt"
    try:
        job = request.app.state.jobs.start_pretrain(
            study_id, ctx.store.url, source, Path(out), body.scale, body.seed, body.center
        )
    except RuntimeError as e:
        raise HTTPException(409, detail=str(e)) from None
    return job.summary()


@router.get("/jobs")
async def list_jobs(request: Request) -> list[dict]:
    return [j.summary() for j in request.app.state.jobs.jobs.values()]


@router.get("/studies/{study_id}/export")
async def export_study(study_id: int, ctx: LiveContext = Depends(get_ctx)) -> Response:
    if ctx.export_busy:  # one at a time: each reads the whole study
        raise HTTPException(
            429, detail="an export is running; try again shortly", headers={"Retry-After": "5"}
        )
    ctx.export_busy = True
    out_dir = ctx.settings.runs_dir / "exports"
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f"study-{study_id}-", suffix=".zip", dir=out_dir)
    os.close(fd)
    path = Path(name)
    try:  # all of it on the export thread: a busy db thread does not hold an export up
        loop = asyncio.get_running_loop()
        s = await loop.run_in_executor(ctx.export_pool, ctx.records.study, study_id)
        if s is None:
            raise HTTPException(404, detail=f"no study with id {study_id}")
        await loop.run_in_executor(ctx.export_pool, export_in_child, ctx.store.url, study_id, path)
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    finally:
        ctx.export_busy = False
    safe = re.sub(r"[^A-Za-z0-9_-]+", "_", s["name"])
    return FileResponse(
        path,
        media_type="application/zip",
        filename=f"{safe}-export.zip",
        background=BackgroundTask(path.unlink, missing_ok=True),
    )
