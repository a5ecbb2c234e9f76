"""The episode store schema: SQLAlchemy 2.x typed ORM, portable across SQLite and PostgreSQL.

One schema serves live sessions, simulated collection and training alike:

    participants --< sessions --< episodes --< steps
         studies --<     |    --< calibrations --< calibration_samples
                         |    --< survey_responses
                         |    --< policy_events   (fine-tuning guard: swaps back, freezes)

Arrays are stored as raw little-endian float32 bytes (`LargeBinary`: BLOB in SQLite,
BYTEA in PostgreSQL), one row per step, so a reload gives back exactly the float32
values that were written and a bulk select + `np.frombuffer` rebuilds 100K steps
without building an ORM object per row. Timestamps are UTC.

Bump `SCHEMA_VERSION` whenever a table or column changes; `EpisodeStore` refuses a
database written by a newer schema instead of silently misreading it. A table that is only
added (no existing table changes) does not bump it: opening an older file of the same version
creates the missing table (`create_all` makes only what is missing), and older code never reads
it. `policy_events` came that way.
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    CheckConstraint,
    DateTime,
    Double,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

SCHEMA_VERSION = 1
"""Version of the tables below, written to `store_info` on creation."""

PARTICIPANT_KINDS = ("simulated", "recorded", "human")
"""simulated: a command model; recorded: replayed real gaze features (x2t-gaze); human: live."""
POLICY_EVENT_KINDS = ("swap_back", "freeze")
"""Fine-tuning guard events (interface/orbit/guard.py): the champion policy was restored;
"freeze" also stopped fine-tuning."""
EPISODE_STATUSES = ("open", "complete", "aborted")
"""open: being recorded by the live server; complete: finished normally; aborted: interrupted
(kept with whatever steps it had, excluded from the default loader)."""


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, datetime: DateTime(timezone=True)}


class StoreInfo(Base):
    """Key/value facts about the database itself; holds the `schema_version` row."""

    __tablename__ = "store_info"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(String(256))


class Participant(Base):
    """Whoever produced the commands. No names: an id, a kind and an optional opaque label."""

    __tablename__ = "participants"
    __table_args__ = (
        CheckConstraint(_in("kind", PARTICIPANT_KINDS), name="ck_participants_kind"),
        Index("ix_participants_kind_label", "kind", "label"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    label: Mapped[str | None] = mapped_column(String(128))
    """Opaque code, e.g. "x2t-P3" for a recorded user or "sim-sigma1-proj0"; never a name."""
    meta: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    sessions: Mapped[list[Session]] = relationship(back_populates="participant")


class ParticipantLink(Base):
    """A participant link's secret, as its SHA-256 (the secret itself is never stored):
    looked up by the primary key, so finding a link costs one index probe, not a scan of
    every participant. A revoked link keeps its row (revoked_at set) and opens nothing.
    A table of its own: existing databases only gain a table (`create_all`)."""

    __tablename__ = "participant_links"
    secret_sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    participant_id: Mapped[int] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[datetime | None]


class Study(Base):
    """A study protocol (name + the protocol document as JSON)."""

    __tablename__ = "studies"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128), index=True)
    protocol: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Session(Base):
    """One sitting of one participant with one interface in one phase (offline, A, B, ...)."""

    __tablename__ = "sessions"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id"), index=True)
    study_id: Mapped[int | None] = mapped_column(ForeignKey("studies.id"), index=True)
    phase: Mapped[str] = mapped_column(String(32))
    """Protocol phase label, e.g. "offline", "A", "B"."""
    interface_kind: Mapped[str] = mapped_column(String(64))
    meta: Mapped[dict[str, Any]] = mapped_column(default=dict)
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    ended_at: Mapped[datetime | None]

    participant: Mapped[Participant] = relationship(back_populates="sessions")


class Calibration(Base):
    """A fitted gaze estimator (its params as JSON) and the labelled samples it was fitted on."""

    __tablename__ = "calibrations"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id"), index=True)
    interface_kind: Mapped[str] = mapped_column(String(64))
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    """`GazeEstimator.to_dict()` (or any JSON the interface can be rebuilt from)."""
    n_samples: Mapped[int] = mapped_column(Integer, default=0)
    feature_dim: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class CalibrationSample(Base):
    """One labelled calibration feature: where the person looked, and the 128-D feature."""

    __tablename__ = "calibration_samples"
    calibration_id: Mapped[int] = mapped_column(
        ForeignKey("calibrations.id", ondelete="CASCADE"), primary_key=True
    )
    idx: Mapped[int] = mapped_column(Integer, primary_key=True)
    """Order within the calibration (0..n-1)."""
    target_label: Mapped[int | None] = mapped_column(Integer)
    """Discrete target index (NAV_ACTIONS direction in simulation, target k on screen), if any."""
    target_x: Mapped[float | None] = mapped_column(Double)
    target_y: Mapped[float | None] = mapped_column(Double)
    """Screen target position (the estimator's regression target), if any."""
    feature: Mapped[bytes] = mapped_column(LargeBinary)
    """float32 little-endian bytes, length 4 * feature_dim."""


class EpisodeRow(Base):
    """One episode's header; its steps live in `steps`."""

    __tablename__ = "episodes"
    __table_args__ = (
        CheckConstraint(_in("status", EPISODE_STATUSES), name="ck_episodes_status"),
        Index("ix_episodes_domain_status", "domain", "status"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id"), index=True)
    domain: Mapped[str] = mapped_column(String(32))
    goal: Mapped[int] = mapped_column(Integer)
    interface_kind: Mapped[str] = mapped_column(String(64))
    interface_version: Mapped[str] = mapped_column(String(64), default="")
    status: Mapped[str] = mapped_column(String(16), default="complete")
    success: Mapped[bool] = mapped_column(default=False)
    length: Mapped[int] = mapped_column(Integer, default=0)
    state_dim: Mapped[int] = mapped_column(Integer)
    command_dim: Mapped[int] = mapped_column(Integer)
    seed: Mapped[int | None] = mapped_column(BigInteger)
    meta: Mapped[dict[str, Any]] = mapped_column(default=dict)
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    ended_at: Mapped[datetime | None]


class EpisodeLease(Base):
    """Which live server is recording an open episode, and when it last said it still is.

    Many servers can share one PostgreSQL: each aborts at start-up only the open episodes it
    owns (its instance id survives a restart) or whose owner stopped heart-beating. A table
    of its own, so databases made before it only gain a table (`create_all`), no column."""

    __tablename__ = "episode_leases"
    episode_id: Mapped[int] = mapped_column(
        ForeignKey("episodes.id", ondelete="CASCADE"), primary_key=True
    )
    owner: Mapped[str] = mapped_column(String(128), index=True)
    heartbeat_at: Mapped[datetime] = mapped_column(default=utcnow)


class Step(Base):
    """One transition (s_t, x_t, a_t, r_t, s_{t+1}); arrays as float32 bytes."""

    __tablename__ = "steps"
    episode_id: Mapped[int] = mapped_column(
        ForeignKey("episodes.id", ondelete="CASCADE"), primary_key=True
    )
    t: Mapped[int] = mapped_column(Integer, primary_key=True)
    state: Mapped[bytes] = mapped_column(LargeBinary)
    next_state: Mapped[bytes] = mapped_column(LargeBinary)
    command: Mapped[bytes] = mapped_column(LargeBinary)
    action: Mapped[int] = mapped_column(Integer)
    reward: Mapped[float] = mapped_column(Double)
    """Double holds every float32 exactly, so the round trip is bitwise."""


class SurveyResponse(Base):
    """One questionnaire answer (e.g. a 7-point Likert item) given in a session."""

    __tablename__ = "survey_responses"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id"), index=True)
    item: Mapped[str] = mapped_column(String(128))
    value: Mapped[float | None] = mapped_column(Double)
    text: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class PolicyEvent(Base):
    """One fine-tuning guard event of one participant's ORBIT policy (interface/orbit/guard.py):
    the guard restored the last policy that did well ("swap_back"), and maybe stopped
    fine-tuning ("freeze")."""

    __tablename__ = "policy_events"
    __table_args__ = (
        CheckConstraint(_in("kind", POLICY_EVENT_KINDS), name="ck_policy_events_kind"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id"), index=True)
    session_id: Mapped[int | None] = mapped_column(ForeignKey("sessions.id"), index=True)
    """The session whose episode triggered it (None when fine-tuning ran outside a session)."""
    kind: Mapped[str] = mapped_column(String(16))
    online_episode: Mapped[int] = mapped_column(Integer)
    """Online episodes the guard had seen (the one that triggered it included)."""
    details: Mapped[dict[str, Any]] = mapped_column(default=dict)
    """GuardEvent.to_dict(): both windows' counts, the p-value, when the champion was kept."""
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
