"""What the live server reads and writes in the episode store, in one place.

Everything goes through `EpisodeStore`'s own methods (participants, studies, sessions,
calibrations, episodes in one transaction, survey answers, the per-session counts and a
participant's latest calibration) and the listings of studies/store/listing.py: no SQL
here.

Study membership lives in `Participant.meta` (the schema has no study column on
participants): ``{"study_id", "index", "order"}``; the link secret's SHA-256 is a row of
`participant_links` (indexed, revocable; older participants' ``link_sha256`` in meta is
copied there once).
A participant's block sessions carry ``{"block": i, "phase_session": s}`` in
`Session.meta`, which is how a reconnecting link finds its place in the plan.
"""

from __future__ import annotations

import hashlib
import logging
import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from interface.centering import center_of, centered_dataset, centered_episode, target_names
from interface.dataset import Episode, TrajectoryDataset
from studies.protocol import Block, Protocol, parse_protocol
from studies.store import EpisodeStore
from studies.store.listing import list_participants, list_sessions, list_studies

log = logging.getLogger("orbit.server.records")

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
        counts = self.store.session_counts(
            [sessions[b.index] for b in blocks if b.index in sessions],
            skip_calibration_kinds=[REJECTED_CALIBRATION],
        )
        out = []
        for b in blocks:
            sid = sessions.get(b.index)
            if sid is None:
                out.append(BlockProgress(None))
                continue
            c = counts[sid]
            complete = c.episodes.get("complete", 0)
            attempts = complete + c.episodes.get("aborted", 0) + c.episodes.get("open", 0)
            out.append(
                BlockProgress(
                    sid,
                    complete,
                    c.successes.get("complete", 0),
                    attempts,
                    c.calibrations > 0,
                    c.survey_answers > 0,
                )
            )
        return out

    def latest_calibration_id(self, participant_id: int) -> int | None:
        cal = self.store.latest_calibration(participant_id, skip_kinds=[REJECTED_CALIBRATION])
        return None if cal is None else cal["id"]

    def latest_calibration_summary(self, participant_id: int) -> dict[str, Any] | None:
        """The participant's newest calibration attempt (accepted or rejected) with its
        validation result, for the experimenter's Live sessions table."""
        cal = self.store.latest_calibration(participant_id)
        if cal is None:
            return None
        params = cal["params"] if isinstance(cal["params"], dict) else {}
        return {
            "calibration_id": cal["id"],
            "accepted": cal["interface_kind"] != REJECTED_CALIBRATION,
            "n_samples": cal["n_samples"],
            "validation": params.get("validation"),
        }

    # ---- centring commands on calibrations (interface/centering.py) ---------------------------
    def _labelled_calibration(self, calibration_id: int) -> Any:
        """A stored calibration whose samples carry their targets (what centring needs)."""
        rec = self.store.get_calibration(calibration_id)
        if rec.target_labels is None:
            raise ValueError(f"calibration {calibration_id} has no target labels to centre on")
        return rec

    def calibration_center(self, calibration_id: int) -> np.ndarray:
        """(D,) the centre of a stored calibration's samples (mean of the per-direction means)."""
        rec = self._labelled_calibration(calibration_id)
        return center_of(rec.features, rec.target_labels)

    def calibration_targets(self, calibration_id: int) -> tuple[str, ...]:
        """The sorted names of the targets a stored calibration has samples of."""
        return target_names(self._labelled_calibration(calibration_id).target_labels)

    def episode_center_targets(self, metas: Sequence[dict]) -> set[tuple[str, ...]]:
        """The distinct target sets of the calibrations these episodes are centred on."""
        ids = {int(m["calibration_id"]) for m in metas if m.get("calibration_id") is not None}
        return {self.calibration_targets(c) for c in ids}

    def episode_centers(self, metas: Sequence[dict]) -> np.ndarray:
        """(N, D) the centre of each episode's calibration (its meta's `calibration_id`, the
        calibration in effect when it was recorded). ValueError when one has none: such an
        episode (imported, or recorded before calibrations were linked) cannot be centred."""
        missing = [m.get("episode_id") for m in metas if m.get("calibration_id") is None]
        if missing:
            raise ValueError(
                f"{len(missing)} episode(s) carry no calibration_id (e.g. episode ids "
                f"{missing[:5]}), so their gaze cannot be centred on a calibration; pretrain "
                "without centring, or on a study whose episodes were all recorded live"
            )
        cache: dict[int, np.ndarray] = {}
        for m in metas:
            cid = int(m["calibration_id"])
            if cid not in cache:
                cache[cid] = self.calibration_center(cid)
        return np.stack([cache[int(m["calibration_id"])] for m in metas])

    def centered_dataset(self, data: TrajectoryDataset) -> TrajectoryDataset:
        """`data` (from this store) with every episode centred on its own calibration."""
        return centered_dataset(data, self.episode_centers(data.meta))

    def centered_episodes(self, episodes: Sequence[Episode]) -> list[Episode]:
        """Each episode (from this store) centred on its own calibration. Used for a
        participant's earlier ORBIT episodes, replayed into a centred policy's fine-tuning
        buffer: one recorded with no calibration linked (a raw-gaze policy's, started before any
        directional block of that connection) cannot be centred and is left out, with a
        warning, rather than block the participant."""
        linked = [e for e in episodes if e.meta.get("calibration_id") is not None]
        unlinked = [
            e.meta.get("episode_id") for e in episodes if e.meta.get("calibration_id") is None
        ]
        if unlinked:
            log.warning(
                "%d stored episode(s) carry no calibration_id and are left out of a centred "
                "policy's fine-tuning buffer (episode ids %s)",
                len(unlinked),
                unlinked[:5],
            )
        if not linked:
            return []
        centers = self.episode_centers([e.meta for e in linked])
        return [centered_episode(e, c) for e, c in zip(linked, centers, strict=True)]

    def complete_episode_counts(self) -> dict[int, dict[str, int]]:
        """study id -> complete episodes and their steps (what pretraining on it would read)."""
        return self.store.complete_episodes_by_study()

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

    def log_guard_event(self, participant_id: int, event: dict, session_id: int | None) -> int:
        """One fine-tuning guard event (GuardEvent.to_dict()) -> a `policy_events` row."""
        return self.store.add_policy_event(
            participant_id, event["kind"], int(event["episode"]), event, session_id
        )

    def guard_events(self, participant_ids: list[int]) -> list[dict[str, Any]]:
        """The guard events of these participants, oldest first."""
        return self.store.policy_events(participant_ids=participant_ids)
