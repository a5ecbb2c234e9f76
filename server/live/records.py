"""What the live server reads and writes in the episode store, in one place.

Writes go through `EpisodeStore`'s own methods (participants, studies, sessions,
calibrations, episodes in one transaction, survey answers) and listings through
server/store/listing.py. The store has no per-session counts (episodes by status,
successes, calibrations, survey answers) nor "latest calibration of a participant",
so the two read-only aggregate selects in `progress` and `latest_calibration_id` use
its engine and ORM models directly (the smallest piece the server needed; they change
nothing in the store).

Study membership lives in `Participant.meta` (the schema has no study column on
participants): ``{"study_id", "index", "order"}``; the link secret's SHA-256 is a row of
`participant_links` (indexed, revocable; older participants' ``link_sha256`` in meta is
copied there once).
A participant's block sessions carry ``{"block": i, "phase_session": s}`` in
`Session.meta`, which is how a reconnecting link finds its place in the plan.
"""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Integer, func, select

from interface.dataset import Episode
from server.store import EpisodeStore
from server.store.listing import list_participants, list_sessions, list_studies
from server.store.models import Calibration, EpisodeRow, Session, SurveyResponse
from studies.protocol import Block, Protocol, parse_protocol

REJECTED_CALIBRATION = "directional_rejected"
"""`Calibration.interface_kind` of a calibration whose validation accuracy was below the
protocol's `calibration.min_accuracy`: kept (with its samples and accuracy) for the analysis,
but never used to drive an episode nor counted as the block's calibration."""


def hash_secret(secret: str) -> str:
    return hashlib.sha256(secret.encode("utf-8")).hexdigest()


def new_secret() -> str:
    return secrets.token_urlsafe(24)


@dataclass(frozen=True)
class ParticipantRef:
    """A registered study participant as the live server sees them."""

    participant_id: int
    study_id: int
    code: str
    index: int
    """Registration order within the study (drives counterbalancing)."""
    order: tuple[str, ...]
    """Assigned phase order."""


@dataclass
class BlockProgress:
    """What the store says about one block of a participant's plan."""

    session_id: int | None
    complete: int = 0
    successes: int = 0
    attempts: int = 0
    """complete + aborted episodes (the next episode's seed index)."""
    has_calibration: bool = False
    has_survey: bool = False


class StudyRecords:
    """The store operations of the live server (blocking: call them from a worker thread)."""

    def __init__(self, store: EpisodeStore) -> None:
        self.store = store
        self._migrated = False

    def _migrate_links(self) -> None:
        """Participants registered before the links table keep their link: their meta hash
        is copied into it once (a participant with any link row, even revoked, is skipped)."""
        if self._migrated:
            return
        for pid, meta in self.store.participants_without_links():
            digest = meta.get("link_sha256")
            if digest:
                try:
                    self.store.add_participant_link(pid, str(digest))
                except Exception:  # another server migrated it at the same moment
                    pass
        self._migrated = True

    # ---- studies ------------------------------------------------------------------------
    def create_study(self, name: str, protocol: Protocol) -> int:
        return self.store.add_study(name, protocol.model_dump(mode="json"))

    def studies(self) -> list[dict[str, Any]]:
        return list_studies(self.store)

    def study(self, study_id: int) -> dict[str, Any] | None:
        for s in self.studies():
            if s["id"] == study_id:
                return s
        return None

    def study_protocol(self, study_id: int) -> Protocol:
        s = self.study(study_id)
        if s is None:
            raise KeyError(f"no study with id {study_id}")
        return parse_protocol(s["protocol"], source=f"study {study_id}")

    def study_by_name(self, name: str) -> dict[str, Any] | None:
        found = [s for s in self.studies() if s["name"] == name]
        return found[-1] if found else None

    # ---- participants -------------------------------------------------------------------
    def _human_participants(self) -> list[dict[str, Any]]:
        return [p for p in list_participants(self.store) if p["kind"] == "human"]

    def participants(self, study_id: int) -> list[ParticipantRef]:
        return [
            self._ref(r)
            for r in self._human_participants()
            if r["meta"].get("study_id") == study_id
        ]

    @staticmethod
    def _ref(r: dict[str, Any]) -> ParticipantRef:
        m = r["meta"]
        return ParticipantRef(
            participant_id=int(r["id"]),
            study_id=int(m["study_id"]),
            code=str(r["label"]),
            index=int(m.get("index", 0)),
            order=tuple(m.get("order", ())),
        )

    def register_participant(
        self, study_id: int, code: str, protocol: Protocol
    ) -> tuple[ParticipantRef, str]:
        """A new participant of the study with a counterbalanced phase order and a link secret."""
        existing = self.participants(study_id)
        if any(p.code == code for p in existing):
            raise ValueError(f"participant {code!r} is already registered in study {study_id}")
        index = len(existing)
        order = protocol.order_for(index)
        self._migrate_links()
        secret = new_secret()
        pid = self.store.add_participant(
            "human", code, {"study_id": study_id, "index": index, "order": list(order)}
        )
        self.store.add_participant_link(pid, hash_secret(secret))
        return ParticipantRef(pid, study_id, code, index, tuple(order)), secret

    def participant_by_secret(self, secret: str) -> ParticipantRef | None:
        """One primary-key probe of the links table (the hash of a random 192-bit secret:
        an equality lookup on it leaks nothing a timing attack could use)."""
        self._migrate_links()
        pid = self.store.participant_by_link(hash_secret(secret))
        if pid is None:
            return None
        rows = list_participants(self.store, ids=[pid])
        return self._ref(rows[0]) if rows and rows[0]["kind"] == "human" else None

    def participant(self, study_id: int, participant_id: int) -> ParticipantRef | None:
        rows = list_participants(self.store, ids=[participant_id])
        if not rows or rows[0]["kind"] != "human":
            return None
        ref = self._ref(rows[0])
        return ref if ref.study_id == study_id else None

    def revoke_link(self, ref: ParticipantRef) -> int:
        """Revoke the participant's link(s): they open nothing any more."""
        self._migrate_links()
        return self.store.revoke_participant_links(ref.participant_id)

    def reissue_link(self, ref: ParticipantRef) -> str:
        """Revoke the participant's link(s) and make a new one; returns the new secret."""
        self.revoke_link(ref)
        secret = new_secret()
        self.store.add_participant_link(ref.participant_id, hash_secret(secret))
        return secret

    # ---- sessions (one per block) ------------------------------------------------------------
    def block_sessions(self, participant_id: int) -> dict[int, int]:
        """block index -> session id (the newest one if a block somehow has several)."""
        out: dict[int, int] = {}
        for r in list_sessions(self.store, participant_ids=[participant_id]):
            block = r["meta"].get("block")
            if block is not None:
                out[int(block)] = int(r["id"])
        return out

    def ensure_block_session(self, ref: ParticipantRef, block: Block) -> int:
        sid = self.block_sessions(ref.participant_id).get(block.index)
        if sid is not None:
            return sid
        return self.store.start_session(
            ref.participant_id,
            block.phase.id,
            block.phase.interface,
            study_id=ref.study_id,
            meta={"block": block.index, "phase_session": block.session_index},
        )

    def progress(self, ref: ParticipantRef, blocks: list[Block]) -> list[BlockProgress]:
        sessions = self.block_sessions(ref.participant_id)
        out = []
        with self.store.engine.connect() as conn:
            for b in blocks:
                sid = sessions.get(b.index)
                if sid is None:
                    out.append(BlockProgress(None))
                    continue
                e = EpisodeRow.__table__.c
                rows = conn.execute(
                    select(e.status, func.count(), func.sum(e.success.cast(Integer)))
                    .where(e.session_id == sid)
                    .group_by(e.status)
                ).all()
                by = {r[0]: (int(r[1]), int(r[2] or 0)) for r in rows}
                complete, succ = by.get("complete", (0, 0))
                attempts = complete + by.get("aborted", (0, 0))[0] + by.get("open", (0, 0))[0]
                n_cal = conn.execute(
                    select(func.count())
                    .select_from(Calibration.__table__)
                    .where(
                        Calibration.session_id == sid,
                        Calibration.interface_kind != REJECTED_CALIBRATION,
                    )
                ).scalar_one()
                n_survey = conn.execute(
                    select(func.count())
                    .select_from(SurveyResponse.__table__)
                    .where(SurveyResponse.session_id == sid)
                ).scalar_one()
                out.append(BlockProgress(sid, complete, succ, attempts, n_cal > 0, n_survey > 0))
        return out

    def latest_calibration_id(self, participant_id: int) -> int | None:
        c = Calibration.__table__.c
        s = Session.__table__.c
        with self.store.engine.connect() as conn:
            return conn.execute(
                select(c.id)
                .join(Session.__table__, s.id == c.session_id)
                .where(s.participant_id == participant_id, c.interface_kind != REJECTED_CALIBRATION)
                .order_by(c.id.desc())
                .limit(1)
            ).scalar_one_or_none()

    def latest_calibration_summary(self, participant_id: int) -> dict[str, Any] | None:
        """The participant's newest calibration attempt (accepted or rejected) with its
        validation result, for the experimenter's Live sessions table."""
        c = Calibration.__table__.c
        s = Session.__table__.c
        with self.store.engine.connect() as conn:
            row = conn.execute(
                select(c.id, c.interface_kind, c.params, c.n_samples)
                .join(Session.__table__, s.id == c.session_id)
                .where(s.participant_id == participant_id)
                .order_by(c.id.desc())
                .limit(1)
            ).first()
        if row is None:
            return None
        params = row.params if isinstance(row.params, dict) else {}
        return {
            "calibration_id": int(row.id),
            "accepted": row.interface_kind != REJECTED_CALIBRATION,
            "n_samples": int(row.n_samples),
            "validation": params.get("validation"),
        }

    def complete_episode_counts(self) -> dict[int, dict[str, int]]:
        """study id -> complete episodes and their steps (what pretraining on it would read)."""
        e = EpisodeRow.__table__.c
        s = Session.__table__.c
        with self.store.engine.connect() as conn:
            rows = conn.execute(
                select(s.study_id, func.count(), func.sum(e.length))
                .select_from(EpisodeRow.__table__.join(Session.__table__, s.id == e.session_id))
                .where(e.status == "complete", s.study_id.is_not(None))
                .group_by(s.study_id)
            ).all()
        return {int(r[0]): {"episodes": int(r[1]), "steps": int(r[2] or 0)} for r in rows}

    def session_summaries(self, participant_id: int) -> list[dict[str, Any]]:
        return [
            {
                "session_id": r["id"],
                "phase": r["phase"],
                "interface": r["interface_kind"],
                "block": r["meta"].get("block"),
            }
            for r in list_sessions(self.store, participant_ids=[participant_id])
        ]

    def orbit_history(self, participant_id: int, domain: str) -> list[Episode]:
        """The participant's complete ORBIT episodes in `domain`, oldest first: what their
        fine-tuning has seen, replayed into the online buffer when a session resumes."""
        sids = [
            s["session_id"]
            for s in self.session_summaries(participant_id)
            if s["interface"] == "orbit"
        ]
        return list(self.store.iter_episodes(domain, session_ids=sids)) if sids else []
