"""Read-only listings over the episode store: studies, their sessions, participants.

`EpisodeStore` reads episodes, calibrations and survey answers by session; the
analysis (studies/analysis.py) and the monitor also need to find *which* sessions
belong to a study and who the participants are. These few selects live here, in
studies/store, so nothing outside the store package touches SQL. They only read.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import select

from studies.store.models import Participant, Session, Study
from studies.store.store import EpisodeStore, StoreError


def _iso(v: Any) -> str | None:
    return v.isoformat() if v is not None else None


def list_studies(store: EpisodeStore) -> list[dict[str, Any]]:
    """All studies, oldest first: {id, name, protocol, created_at}."""
    with store.engine.connect() as conn:
        rows = conn.execute(
            select(Study.id, Study.name, Study.protocol, Study.created_at).order_by(Study.id)
        ).all()
    return [
        {
            "id": int(r.id),
            "name": r.name,
            "protocol": r.protocol or {},
            "created_at": _iso(r.created_at),
        }
        for r in rows
    ]


def find_study(store: EpisodeStore, study: str | int | None = None) -> dict[str, Any]:
    """A study by id, by name (the newest of that name), or the newest study when None."""
    studies = list_studies(store)
    if not studies:
        raise StoreError(f"{store.display_url} has no studies")
    if study is None:
        return studies[-1]
    if isinstance(study, int) or (isinstance(study, str) and study.isdigit()):
        for s in studies:
            if s["id"] == int(study):
                return s
    found = [s for s in studies if s["name"] == str(study)]
    if not found:
        names = ", ".join(sorted({s["name"] for s in studies}))
        raise StoreError(f"no study {study!r} in {store.display_url} (studies: {names})")
    return found[-1]


def list_sessions(
    store: EpisodeStore, study_id: int | None = None, participant_ids: Sequence[int] | None = None
) -> list[dict[str, Any]]:
    """Sessions (filtered), oldest first: {id, participant_id, study_id, phase, interface_kind,
    meta, started_at, ended_at}."""
    s = Session.__table__.c
    q = select(
        s.id,
        s.participant_id,
        s.study_id,
        s.phase,
        s.interface_kind,
        s.meta,
        s.started_at,
        s.ended_at,
    ).order_by(s.id)
    if study_id is not None:
        q = q.where(s.study_id == int(study_id))
    if participant_ids is not None:
        q = q.where(s.participant_id.in_([int(i) for i in participant_ids]))
    with store.engine.connect() as conn:
        rows = conn.execute(q).all()
    return [
        {
            "id": int(r.id),
            "participant_id": int(r.participant_id),
            "study_id": None if r.study_id is None else int(r.study_id),
            "phase": r.phase,
            "interface_kind": r.interface_kind,
            "meta": r.meta or {},
            "started_at": _iso(r.started_at),
            "ended_at": _iso(r.ended_at),
        }
        for r in rows
    ]


def list_participants(
    store: EpisodeStore, ids: Sequence[int] | None = None
) -> list[dict[str, Any]]:
    """Participants (all, or those with `ids`), by id: {id, kind, label, meta, created_at}."""
    p = Participant.__table__.c
    q = select(p.id, p.kind, p.label, p.meta, p.created_at).order_by(p.id)
    if ids is not None:
        q = q.where(p.id.in_([int(i) for i in ids]))
    with store.engine.connect() as conn:
        rows = conn.execute(q).all()
    return [
        {
            "id": int(r.id),
            "kind": r.kind,
            "label": r.label,
            "meta": r.meta or {},
            "created_at": _iso(r.created_at),
        }
        for r in rows
    ]
