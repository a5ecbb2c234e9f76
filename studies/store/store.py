"""`EpisodeStore`: write episodes, calibrations and survey answers; read `TrajectoryDataset`s back.

The engine (URL, SQLite settings, transactions, schema check) is studies/store/engine.py;
how arrays become rows and back is studies/store/codec.py. Writes are Core bulk statements
inside one transaction per episode: the episode row and all its steps land together or not
at all. Reads of steps are one ordered bulk select per chunk of episodes, decoded by the
codec with `np.frombuffer`; no ORM object per step.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import Connection, Engine, Integer, func, or_, select, update
from sqlalchemy.engine import make_url
from sqlalchemy.exc import IntegrityError

from interface.dataset import Episode, TrajectoryDataset
from studies.store.codec import (
    int_array,
    pack_steps,
    pack_vectors,
    unpack_steps,
    unpack_vectors,
)
from studies.store.engine import (
    close_engine,
    is_sqlite,
    normalize_url,
    open_engine,
    read_transaction,
    redacted_url,
    schema_version,
    write_transaction,
)
from studies.store.errors import SchemaVersionError, StoreError
from studies.store.models import (
    EPISODE_STATUSES,
    PARTICIPANT_KINDS,
    POLICY_EVENT_KINDS,
    Base,
    Calibration,
    CalibrationSample,
    EpisodeLease,
    EpisodeRow,
    Participant,
    ParticipantLink,
    PolicyEvent,
    Session,
    Step,
    Study,
    SurveyResponse,
    utcnow,
)

__all__ = [
    "CalibrationRecord",
    "EpisodeStore",
    "SessionCounts",
    "SchemaVersionError",
    "StoreError",
    "normalize_url",
    "redacted_url",
]

RESERVED_META_KEYS = frozenset(
    {
        "episode_id",
        "session_id",
        "participant_id",
        "phase",
        "status",
        "interface_kind",
        "interface_version",
        "seed",
        "started_at",
        "ended_at",
    }
)
"""Episode.meta keys that the store fills from its own columns on load (not kept in meta JSON)."""

_INSERT_EPISODE = EpisodeRow.__table__.insert()
"""Built once: executing one statement object with parameters skips per-call .values() coercion."""

_IDS_PER_QUERY = 2000
"""Episode ids per bulk step select (inlined as integer literals; keeps each statement short)."""


@dataclass
class SessionCounts:
    """What one session holds (`EpisodeStore.session_counts`)."""

    episodes: dict[str, int]
    """status -> number of episodes (statuses with none are absent)."""
    successes: dict[str, int]
    """status -> number of those episodes that succeeded."""
    calibrations: int
    survey_answers: int


@dataclass
class CalibrationRecord:
    """A stored calibration: the fitted estimator params and the samples it was fitted on."""

    id: int
    session_id: int
    interface_kind: str
    params: dict
    features: np.ndarray
    """(N, D) float32, exactly as stored."""
    targets_xy: np.ndarray | None
    """(N, 2) float64 screen targets, or None when the samples had none."""
    target_labels: np.ndarray | None
    """(N,) int64 discrete target labels, or None when the samples had none."""
    created_at: datetime


# --------------------------------------------------------------------------- helpers


def _jsonable(obj: Any, what: str) -> Any:
    """`obj` as plain JSON types (numpy scalars/arrays converted); a clear error otherwise."""

    def convert(o: Any) -> Any:
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, Path):
            return str(o)
        if isinstance(o, datetime):
            return o.isoformat()
        raise TypeError(f"{type(o).__name__} is not JSON-serialisable")

    try:
        return json.loads(json.dumps(obj, default=convert, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise StoreError(f"{what} must be JSON-serialisable (finite numbers only): {e}") from e


def _timestamp(value: Any, what: str) -> datetime | None:
    """UTC datetime from a datetime, unix seconds or ISO string."""
    if value is None:
        return None
    if isinstance(value, datetime):
        return value if value.tzinfo else value.replace(tzinfo=timezone.utc)
    if isinstance(value, (int, float, np.integer, np.floating)) and math.isfinite(float(value)):
        return datetime.fromtimestamp(float(value), tz=timezone.utc)
    if isinstance(value, str):
        try:
            return _timestamp(datetime.fromisoformat(value), what)
        except ValueError:
            pass
    raise StoreError(f"{what} must be a datetime, unix seconds or ISO string, got {value!r}")


def _utc(value: datetime | None) -> datetime | None:
    """SQLite hands back naive datetimes; everything the store writes is UTC."""
    if value is None:
        return None
    return value if value.tzinfo else value.replace(tzinfo=timezone.utc)


def _iso(value: datetime | None) -> str | None:
    v = _utc(value)
    return v.isoformat() if v else None


def _statuses(status: str | Sequence[str] | None) -> tuple[str, ...] | None:
    if status is None:
        return None
    out = (status,) if isinstance(status, str) else tuple(status)
    bad = [s for s in out if s not in EPISODE_STATUSES]
    if bad:
        raise StoreError(f"unknown episode status {bad}; expected one of {EPISODE_STATUSES}")
    return out


# --------------------------------------------------------------------------- the store


class EpisodeStore:
    """The episode store. `EpisodeStore("runs/study.db")` or `EpisodeStore("postgresql://...")`.

    Thread-safe (one SQLAlchemy engine, a connection per operation): the live server
    writes while the fine-tune worker reads. Use as a context manager or call `close()`.
    """

    def __init__(
        self,
        url: str | Path,
        *,
        busy_timeout_s: float = 30.0,
        sqlite_synchronous: str = "NORMAL",
        echo: bool = False,
    ):
        """busy_timeout_s, sqlite_synchronous: see `studies.store.engine.open_engine`."""
        self.url = normalize_url(url)
        self.is_sqlite = is_sqlite(self.url)
        self.engine: Engine = open_engine(
            self.url,
            busy_timeout_s=busy_timeout_s,
            sqlite_synchronous=sqlite_synchronous,
            echo=echo,
        )

    # ---- lifecycle

    @property
    def display_url(self) -> str:
        """The URL with any password masked (for logs and result files)."""
        return redacted_url(self.url)

    @property
    def file_path(self) -> Path | None:
        """The SQLite database file, or None for a server database or in-memory SQLite."""
        db = make_url(self.url).database
        return Path(db) if self.is_sqlite and db and db != ":memory:" else None

    def __repr__(self) -> str:
        return f"EpisodeStore({self.display_url!r})"

    def __enter__(self) -> EpisodeStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Checkpoint the SQLite WAL into the main file and release all connections."""
        close_engine(self.engine)

    def _write(self) -> AbstractContextManager[Connection]:
        """One write transaction (committed on success, rolled back on any exception)."""
        return write_transaction(self.engine)

    def _read(self) -> AbstractContextManager[Connection]:
        """One read transaction (a consistent snapshot in SQLite WAL)."""
        return read_transaction(self.engine)

    @property
    def schema_version(self) -> int:
        return schema_version(self.engine)

    # ---- participants, studies, sessions

    def add_participant(self, kind: str, label: str | None = None, meta: dict | None = None) -> int:
        """A new participant (kind: simulated | recorded | human). Returns its id."""
        if kind not in PARTICIPANT_KINDS:
            raise StoreError(f"participant kind {kind!r} is not one of {PARTICIPANT_KINDS}")
        with self._write() as conn:
            res = conn.execute(
                Participant.__table__.insert().values(
                    kind=kind,
                    label=label,
                    meta=_jsonable(meta or {}, "participant meta"),
                    created_at=utcnow(),
                )
            )
            return int(res.inserted_primary_key[0])

    # ---- participant links (hashes of link secrets)

    def add_participant_link(self, participant_id: int, secret_sha256: str) -> None:
        """Register a link secret's hash for a participant."""
        with self._write() as conn:
            self._require(conn, Participant, participant_id, "participant")
            conn.execute(
                ParticipantLink.__table__.insert().values(
                    secret_sha256=secret_sha256, participant_id=participant_id, created_at=utcnow()
                )
            )

    def participant_by_link(self, secret_sha256: str) -> int | None:
        """The participant id of a live (not revoked) link hash, by primary key; else None."""
        link = ParticipantLink.__table__.c
        with self._read() as conn:
            pid = conn.execute(
                select(link.participant_id).where(
                    link.secret_sha256 == secret_sha256, link.revoked_at.is_(None)
                )
            ).scalar_one_or_none()
        return None if pid is None else int(pid)

    def revoke_participant_links(self, participant_id: int) -> int:
        """Revoke every live link of a participant. Returns how many were revoked."""
        link = ParticipantLink.__table__.c
        with self._write() as conn:
            res = conn.execute(
                update(ParticipantLink)
                .where(link.participant_id == participant_id, link.revoked_at.is_(None))
                .values(revoked_at=utcnow())
            )
            return int(res.rowcount or 0)

    def participants_without_links(self) -> list[tuple[int, dict]]:
        """(id, meta) of participants with no link row at all (made before the links table)."""
        p, link = Participant.__table__.c, ParticipantLink.__table__.c
        with self._read() as conn:
            rows = conn.execute(
                select(p.id, p.meta)
                .where(
                    p.kind == "human",
                    ~select(link.participant_id).where(link.participant_id == p.id).exists(),
                )
                .order_by(p.id)
            ).all()
        return [(int(r.id), r.meta or {}) for r in rows]

    def get_or_add_participant(self, kind: str, label: str, meta: dict | None = None) -> int:
        """The id of the participant with this kind and label, created if absent."""
        with self._read() as conn:
            pid = conn.execute(
                select(Participant.id)
                .where(Participant.kind == kind, Participant.label == label)
                .order_by(Participant.id)
                .limit(1)
            ).scalar_one_or_none()
        return int(pid) if pid is not None else self.add_participant(kind, label, meta)

    def add_study(self, name: str, protocol: dict | None = None) -> int:
        with self._write() as conn:
            res = conn.execute(
                Study.__table__.insert().values(
                    name=name,
                    protocol=_jsonable(protocol or {}, "study protocol"),
                    created_at=utcnow(),
                )
            )
            return int(res.inserted_primary_key[0])

    def start_session(
        self,
        participant_id: int,
        phase: str,
        interface_kind: str,
        study_id: int | None = None,
        meta: dict | None = None,
    ) -> int:
        """A new session (one participant, one interface, one phase). Returns its id."""
        with self._write() as conn:
            self._require(conn, Participant, participant_id, "participant")
            if study_id is not None:
                self._require(conn, Study, study_id, "study")
            res = conn.execute(
                Session.__table__.insert().values(
                    participant_id=participant_id,
                    study_id=study_id,
                    phase=phase,
                    interface_kind=interface_kind,
                    meta=_jsonable(meta or {}, "session meta"),
                    started_at=utcnow(),
                )
            )
            return int(res.inserted_primary_key[0])

    def end_session(self, session_id: int) -> None:
        """Mark the session ended now; ending it again keeps the first end time."""
        with self._write() as conn:
            self._require(conn, Session, session_id, "session")
            conn.execute(
                update(Session)
                .where(Session.id == session_id, Session.ended_at.is_(None))
                .values(ended_at=utcnow())
            )

    def get_session(self, session_id: int) -> dict:
        with self._read() as conn:
            row = (
                conn.execute(select(Session.__table__).where(Session.id == session_id))
                .mappings()
                .first()
            )
        if row is None:
            raise StoreError(f"no session with id {session_id}")
        out = dict(row)
        out["started_at"], out["ended_at"] = _iso(out["started_at"]), _iso(out["ended_at"])
        return out

    @staticmethod
    def _require(conn: Connection, model: type[Base], id_: int, what: str) -> None:
        if conn.execute(select(model.id).where(model.id == id_)).first() is None:
            raise StoreError(f"no {what} with id {id_}")

    # ---- calibrations

    def add_calibration(
        self,
        session_id: int,
        interface_kind: str,
        params: dict,
        features: np.ndarray,
        targets_xy: np.ndarray | None = None,
        target_labels: np.ndarray | None = None,
    ) -> int:
        """Store a fitted estimator's params and its labelled samples (one transaction)."""
        feats = np.asarray(features)
        if feats.ndim != 2 or len(feats) == 0:
            raise StoreError(f"calibration features must be (N>0, D), got shape {feats.shape}")
        n, d = feats.shape
        vectors = pack_vectors(feats, "calibration features", (n, d))
        xy = None
        if targets_xy is not None:
            xy = np.asarray(targets_xy, dtype=np.float64)
            if xy.shape != (n, 2):
                raise StoreError(f"targets_xy has shape {xy.shape}, expected ({n}, 2)")
        labels = None if target_labels is None else int_array(target_labels, "target_labels", n)
        if xy is None and labels is None:
            raise StoreError("calibration samples need targets_xy or target_labels (or both)")
        params_json = _jsonable(params, "calibration params")
        rows = [
            {
                "idx": i,
                "target_label": None if labels is None else int(labels[i]),
                "target_x": None if xy is None else float(xy[i, 0]),
                "target_y": None if xy is None else float(xy[i, 1]),
                "feature": vectors[i],
            }
            for i in range(n)
        ]
        with self._write() as conn:
            self._require(conn, Session, session_id, "session")
            res = conn.execute(
                Calibration.__table__.insert().values(
                    session_id=session_id,
                    interface_kind=interface_kind,
                    params=params_json,
                    n_samples=n,
                    feature_dim=d,
                    created_at=utcnow(),
                )
            )
            cid = int(res.inserted_primary_key[0])
            for r in rows:
                r["calibration_id"] = cid
            conn.execute(CalibrationSample.__table__.insert(), rows)
        return cid

    def get_calibration(self, calibration_id: int) -> CalibrationRecord:
        recs = self._calibrations(Calibration.id == calibration_id)
        if not recs:
            raise StoreError(f"no calibration with id {calibration_id}")
        return recs[0]

    def calibrations(self, session_id: int) -> list[CalibrationRecord]:
        """All calibrations of a session, oldest first."""
        return self._calibrations(Calibration.session_id == session_id)

    def _calibrations(self, where: Any) -> list[CalibrationRecord]:
        cs = CalibrationSample.__table__.c
        out = []
        with self._read() as conn:
            heads = (
                conn.execute(select(Calibration.__table__).where(where).order_by(Calibration.id))
                .mappings()
                .all()
            )
            for h in heads:
                rows = conn.execute(
                    select(cs.target_label, cs.target_x, cs.target_y, cs.feature)
                    .where(cs.calibration_id == h["id"])
                    .order_by(cs.idx)
                ).all()
                labels, xs, ys, feats = zip(*rows, strict=True) if rows else ((), (), (), ())
                features = unpack_vectors(feats, h["feature_dim"])
                out.append(
                    CalibrationRecord(
                        id=h["id"],
                        session_id=h["session_id"],
                        interface_kind=h["interface_kind"],
                        params=h["params"],
                        features=features.astype(np.float32),
                        targets_xy=None
                        if any(x is None for x in xs)
                        else np.stack([np.array(xs, np.float64), np.array(ys, np.float64)], axis=1),
                        target_labels=None
                        if any(v is None for v in labels)
                        else np.array(labels, np.int64),
                        created_at=_utc(h["created_at"]),
                    )
                )
        return out

    # ---- episodes: whole episodes (simulation, offline collection)

    def add_episode(
        self,
        episode: Episode,
        session_id: int,
        *,
        status: str = "complete",
        interface_kind: str | None = None,
        interface_version: str | None = None,
        seed: int | None = None,
        started_at: Any = None,
        ended_at: Any = None,
    ) -> int:
        """Write one episode and all its steps in one transaction. Returns the episode id.

        interface_kind/version, seed, started_at and ended_at default to the same keys in
        `episode.meta` (interface_kind then to the session's). Timestamps accept datetimes,
        unix seconds or ISO strings.
        """
        if status not in ("complete", "aborted"):
            raise StoreError(f"add_episode status must be 'complete' or 'aborted', got {status!r}")
        meta = dict(episode.meta or {})
        header, rows = self._episode_payload(episode, meta, seed)
        started = (
            _timestamp(
                started_at if started_at is not None else meta.get("started_at"), "started_at"
            )
            or utcnow()
        )
        ended = (
            _timestamp(ended_at if ended_at is not None else meta.get("ended_at"), "ended_at")
            or utcnow()
        )
        with self._write() as conn:
            sess_kind = conn.execute(
                select(Session.interface_kind).where(Session.id == session_id)
            ).scalar_one_or_none()
            if sess_kind is None:
                raise StoreError(f"no session with id {session_id}")
            kind = interface_kind or meta.get("interface_kind") or sess_kind
            version = (
                interface_version
                if interface_version is not None
                else str(meta.get("interface_version", ""))
            )
            res = conn.execute(
                _INSERT_EPISODE,
                dict(
                    session_id=session_id,
                    status=status,
                    interface_kind=str(kind),
                    interface_version=version,
                    started_at=started,
                    ended_at=ended,
                    **header,
                ),
            )
            eid = int(res.inserted_primary_key[0])
            self._insert_steps(conn, eid, rows)
        return eid

    def add_episodes(self, episodes: Sequence[Episode], session_id: int, **kw: Any) -> list[int]:
        """`add_episode` for each (one transaction each, so a failure keeps the earlier ones)."""
        return [self.add_episode(e, session_id, **kw) for e in episodes]

    def _episode_payload(
        self, episode: Episode, meta: dict, seed: int | None
    ) -> tuple[dict, list[tuple]]:
        """Validated episode-row values and step rows (without episode_id)."""
        t = episode.length
        states = np.asarray(episode.states)
        commands = np.asarray(episode.commands)
        if states.ndim != 2 or commands.ndim != 2:
            raise StoreError(
                f"states/commands must be 2-D, got {states.shape} and {commands.shape}"
            )
        sd, cd = states.shape[1], commands.shape[1]
        rows = pack_steps(
            states,
            episode.next_states,
            commands,
            episode.actions,
            episode.rewards,
            state_dim=sd,
            command_dim=cd,
        )
        seed = seed if seed is not None else meta.get("seed")
        header = {
            "domain": str(episode.domain),
            "goal": int(episode.goal),
            "success": bool(episode.success),
            "length": t,
            "state_dim": sd,
            "command_dim": cd,
            "seed": None if seed is None else int(seed),
            "meta": _jsonable(
                {k: v for k, v in meta.items() if k not in RESERVED_META_KEYS}, "episode meta"
            ),
        }
        return header, rows

    _STEP_COLUMNS = ("episode_id", "t", "state", "next_state", "command", "action", "reward")

    @property
    def _driver_mark(self) -> str | None:
        """The DB-API placeholder of the drivers whose hot paths skip Core (SQLite's "?",
        psycopg's "%s"); None: go through Core."""
        return {"sqlite": "?", "postgresql": "%s"}.get(self.engine.dialect.name)

    def _insert_steps(self, conn: Connection, episode_id: int, rows: Sequence[tuple]) -> None:
        """Bulk-insert (t, state, next_state, command, action, reward) rows of one episode.

        SQLite and psycopg take one driver-level executemany of plain tuples (the column
        types need no conversion: bytes, int, float); that halves the write time against
        Core's per-row parameter processing. Other backends go through Core.
        """
        if not rows:
            return
        params = [(episode_id, *r) for r in rows]
        mark = self._driver_mark
        if mark is None:
            conn.execute(
                Step.__table__.insert(),
                [dict(zip(self._STEP_COLUMNS, p, strict=True)) for p in params],
            )
            return
        sql = (
            f"INSERT INTO steps ({', '.join(self._STEP_COLUMNS)}) "
            f"VALUES ({', '.join([mark] * len(self._STEP_COLUMNS))})"
        )
        conn.exec_driver_sql(sql, params)

    # ---- episodes: step by step (the live server)

    def open_episode(
        self,
        session_id: int,
        domain: str,
        goal: int,
        state_dim: int,
        command_dim: int,
        *,
        interface_kind: str | None = None,
        interface_version: str = "",
        seed: int | None = None,
        meta: dict | None = None,
        owner: str | None = None,
    ) -> int:
        """Start recording an episode (status "open"); add steps with `append_steps`.

        `owner`: the live server instance recording it (see `heartbeat` and
        `abort_open_episodes`); the lease is written in the same transaction."""
        with self._write() as conn:
            sess_kind = conn.execute(
                select(Session.interface_kind).where(Session.id == session_id)
            ).scalar_one_or_none()
            if sess_kind is None:
                raise StoreError(f"no session with id {session_id}")
            res = conn.execute(
                EpisodeRow.__table__.insert().values(
                    session_id=session_id,
                    domain=domain,
                    goal=int(goal),
                    interface_kind=interface_kind or sess_kind,
                    interface_version=interface_version,
                    status="open",
                    success=False,
                    length=0,
                    state_dim=int(state_dim),
                    command_dim=int(command_dim),
                    seed=None if seed is None else int(seed),
                    meta=_jsonable(meta or {}, "episode meta"),
                    started_at=utcnow(),
                )
            )
            eid = int(res.inserted_primary_key[0])
            if owner is not None:
                conn.execute(
                    EpisodeLease.__table__.insert().values(
                        episode_id=eid, owner=str(owner)[:128], heartbeat_at=utcnow()
                    )
                )
            return eid

    def append_steps(
        self,
        episode_id: int,
        t0: int,
        states: np.ndarray,
        next_states: np.ndarray,
        commands: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
    ) -> None:
        """Append steps t0 .. t0+n-1 to an open episode (one transaction; n may be 1)."""
        with self._write() as conn:
            self._append_rows(conn, episode_id, t0, states, next_states, commands, actions, rewards)

    def _append_rows(
        self,
        conn: Connection,
        episode_id: int,
        t0: int,
        states: np.ndarray,
        next_states: np.ndarray,
        commands: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
    ) -> None:
        head = self._open_header(conn, episode_id)
        n = len(np.asarray(actions))
        # one step may come as flat vectors: each array is read as n rows
        states, next_states, commands = (
            np.reshape(x, (n, -1)) if n else x for x in (states, next_states, commands)
        )
        rows = pack_steps(
            states,
            next_states,
            commands,
            actions,
            rewards,
            state_dim=head["state_dim"],
            command_dim=head["command_dim"],
            t0=t0,
        )
        try:
            self._insert_steps(conn, episode_id, rows)
        except IntegrityError as e:
            raise StoreError(
                f"episode {episode_id}: steps {t0}..{t0 + n - 1} overlap steps already stored"
            ) from e

    def append_step(
        self,
        episode_id: int,
        t: int,
        state: np.ndarray,
        next_state: np.ndarray,
        command: np.ndarray,
        action: int,
        reward: float,
    ) -> None:
        """Append one step to an open episode."""
        self.append_steps(
            episode_id,
            t,
            np.asarray(state)[None],
            np.asarray(next_state)[None],
            np.asarray(command)[None],
            np.array([action]),
            np.array([reward]),
        )

    def finish_episode(self, episode_id: int, success: bool) -> int:
        """Close an open episode as complete. Returns its length (the steps stored)."""
        return self._close_episode(episode_id, "complete", success=bool(success))

    def abort_episode(self, episode_id: int, reason: str | None = None) -> int:
        """Close an open episode as aborted, keeping whatever steps it had. Returns its length."""
        return self._close_episode(episode_id, "aborted", success=False, reason=reason)

    def end_episode(
        self,
        episode_id: int,
        status: str,
        success: bool,
        *,
        t0: int = 0,
        tail: tuple[np.ndarray, ...] | None = None,
        meta: dict | None = None,
        last_reward: float | None = None,
    ) -> int:
        """Close an open episode in ONE transaction (the live server's episode end).

        `tail` = (states, next_states, commands, actions, rewards) of the steps t0.. not yet
        appended; `last_reward` overwrites the reward of the episode's last step (the live
        server learns success only at the end, after that step may already be stored);
        `meta` replaces the episode's meta (reserved keys dropped). Returns the length.
        """
        if status not in ("complete", "aborted"):
            raise StoreError(f"end_episode status must be 'complete' or 'aborted', got {status!r}")
        with self._write() as conn:
            if tail is not None and len(np.asarray(tail[3])):
                self._append_rows(conn, episode_id, t0, *tail)
            if meta is not None:
                clean = _jsonable(
                    {k: v for k, v in meta.items() if k not in RESERVED_META_KEYS}, "episode meta"
                )
                conn.execute(
                    update(EpisodeRow).where(EpisodeRow.id == episode_id).values(meta=clean)
                )
            n = self._close_in(
                conn, episode_id, status, bool(success), reason=meta and meta.get("abort_reason")
            )
            if last_reward is not None and n:
                conn.execute(
                    update(Step)
                    .where(Step.episode_id == episode_id, Step.t == n - 1)
                    .values(reward=float(last_reward))
                )
            return n

    def heartbeat(self, owner: str) -> int:
        """The live server `owner` is still recording its open episodes: renew their leases.
        Returns how many it holds."""
        with self._write() as conn:
            res = conn.execute(
                update(EpisodeLease)
                .where(EpisodeLease.owner == owner)
                .values(heartbeat_at=utcnow())
            )
            return int(res.rowcount or 0)

    def abort_open_episodes(
        self,
        reason: str = "left open (server stopped)",
        *,
        owner: str | None = None,
        stale_after_s: float | None = None,
        unowned: bool = True,
    ) -> list[int]:
        """Mark still-open episodes aborted, keeping their steps. Returns their ids.

        With neither `owner` nor `stale_after_s`: every open episode (one server per
        database). Otherwise only those owned by `owner` (a restarted server's own), those
        whose lease was not renewed for `stale_after_s` (a crashed server's), and, if
        `unowned`, those with no lease at all (written by code that predates leases):
        never an episode another live server is recording."""
        e, lease = EpisodeRow.__table__.c, EpisodeLease.__table__.c
        query = select(e.id).where(e.status == "open")
        if owner is not None or stale_after_s is not None:
            query = query.outerjoin(EpisodeLease.__table__, lease.episode_id == e.id)
            which = []
            if owner is not None:
                which.append(lease.owner == owner)
            if stale_after_s is not None:
                cutoff = utcnow() - timedelta(seconds=float(stale_after_s))
                which.append(lease.heartbeat_at < cutoff)
            if unowned:
                which.append(lease.episode_id.is_(None))
            query = query.where(or_(*which))
        with self._read() as conn:
            ids = conn.execute(query.order_by(e.id)).scalars().all()
        for eid in ids:
            self._close_episode(eid, "aborted", success=False, reason=reason, must_be_open=False)
        return [int(i) for i in ids]

    def _open_header(self, conn: Connection, episode_id: int) -> Any:
        """The episode's status and dims, checked open. SQLite and psycopg read them with one
        driver-level query: the live server calls this for every appended step, and Core's
        statement compilation and cache-key work cost more than the query (a yappi profile of
        16 participants: 55 % of `append_steps`)."""
        mark = self._driver_mark
        if mark is None:
            row = conn.execute(
                select(EpisodeRow.status, EpisodeRow.state_dim, EpisodeRow.command_dim).where(
                    EpisodeRow.id == episode_id
                )
            ).first()
        else:
            row = conn.exec_driver_sql(
                f"SELECT status, state_dim, command_dim FROM episodes WHERE id = {mark}",
                (int(episode_id),),
            ).first()
        if row is None:
            raise StoreError(f"no episode with id {episode_id}")
        head = {"status": row[0], "state_dim": int(row[1]), "command_dim": int(row[2])}
        if head["status"] != "open":
            raise StoreError(f"episode {episode_id} is {head['status']}, not open")
        return head

    def _close_episode(
        self,
        episode_id: int,
        status: str,
        success: bool,
        reason: str | None = None,
        must_be_open: bool = True,
    ) -> int:
        with self._write() as conn:
            return self._close_in(conn, episode_id, status, success, reason, must_be_open)

    def _close_in(
        self,
        conn: Connection,
        episode_id: int,
        status: str,
        success: bool,
        reason: str | None = None,
        must_be_open: bool = True,
    ) -> int:
        head = conn.execute(
            select(EpisodeRow.status, EpisodeRow.meta).where(EpisodeRow.id == episode_id)
        ).first()
        if head is None:
            raise StoreError(f"no episode with id {episode_id}")
        if head.status != "open":
            if must_be_open:
                raise StoreError(f"episode {episode_id} is {head.status}, not open")
            return 0
        n, t_max = conn.execute(
            select(func.count(), func.max(Step.t)).where(Step.episode_id == episode_id)
        ).one()
        if n and t_max != n - 1:
            raise StoreError(
                f"episode {episode_id} has {n} steps but t runs to {t_max}: "
                "steps are missing; abort it instead"
            )
        meta = dict(head.meta or {})
        if reason:
            meta["abort_reason"] = reason
        conn.execute(
            update(EpisodeRow)
            .where(EpisodeRow.id == episode_id)
            .values(status=status, success=success, length=int(n), ended_at=utcnow(), meta=meta)
        )
        conn.execute(EpisodeLease.__table__.delete().where(EpisodeLease.episode_id == episode_id))
        return int(n)

    # ---- reading

    def _episode_headers(
        self,
        conn: Connection,
        *,
        domain: str | None = None,
        session_ids: Sequence[int] | None = None,
        participant_ids: Sequence[int] | None = None,
        status: str | Sequence[str] | None = "complete",
        phases: Sequence[str] | None = None,
        interface_kinds: Sequence[str] | None = None,
        episode_ids: Sequence[int] | None = None,
        after_id: int | None = None,
        limit: int | None = None,
    ) -> list[Any]:
        e = EpisodeRow.__table__.c
        s = Session.__table__.c
        q = select(
            e.id,
            e.session_id,
            s.participant_id,
            s.phase,
            e.domain,
            e.goal,
            e.interface_kind,
            e.interface_version,
            e.status,
            e.success,
            e.length,
            e.state_dim,
            e.command_dim,
            e.seed,
            e.meta,
            e.started_at,
            e.ended_at,
        ).join(Session.__table__, s.id == e.session_id)
        statuses = _statuses(status)
        if domain is not None:
            q = q.where(e.domain == domain)
        if statuses is not None:
            q = q.where(e.status.in_(statuses))
        if session_ids is not None:
            q = q.where(e.session_id.in_([int(i) for i in session_ids]))
        if participant_ids is not None:
            q = q.where(s.participant_id.in_([int(i) for i in participant_ids]))
        if phases is not None:
            q = q.where(s.phase.in_(list(phases)))
        if interface_kinds is not None:
            q = q.where(e.interface_kind.in_(list(interface_kinds)))
        if episode_ids is not None:
            q = q.where(e.id.in_([int(i) for i in episode_ids]))
        if after_id is not None:
            q = q.where(e.id > after_id)
        q = q.order_by(e.id)
        if limit is not None:
            if limit < 0:
                raise StoreError(f"limit must be >= 0, got {limit}")
            q = q.limit(int(limit))
        return conn.execute(q).all()

    @staticmethod
    def _step_columns(conn: Connection, ids: Sequence[int]) -> tuple[list, ...]:
        """(episode_id, t, state, next_state, command, action, reward) columns, ordered.

        Plain driver SQL: the columns need no type conversion (the drivers hand back bytes,
        int and float), and skipping SQLAlchemy's per-value result processing halves the
        load time of 100K steps. The ids are integers from our own query, inlined as literals.
        """
        cols: tuple[list, ...] = ([], [], [], [], [], [], [])
        for i in range(0, len(ids), _IDS_PER_QUERY):
            chunk = ", ".join(str(int(x)) for x in ids[i : i + _IDS_PER_QUERY])
            rows = conn.exec_driver_sql(
                "SELECT episode_id, t, state, next_state, command, action, reward FROM steps "
                f"WHERE episode_id IN ({chunk}) ORDER BY episode_id, t"
            ).all()
            if rows:
                for col, vals in zip(cols, zip(*rows, strict=True), strict=True):
                    col.extend(vals)
        return cols

    @staticmethod
    def _meta(h: Any) -> dict:
        meta = dict(h.meta or {})
        meta.update(
            episode_id=int(h.id),
            session_id=int(h.session_id),
            participant_id=int(h.participant_id),
            phase=h.phase,
            status=h.status,
            interface_kind=h.interface_kind,
            interface_version=h.interface_version,
            seed=h.seed,
            started_at=_iso(h.started_at),
            ended_at=_iso(h.ended_at),
        )
        return meta

    def _fetch(
        self, conn: Connection, heads: Sequence[Any]
    ) -> tuple[np.ndarray, np.ndarray, tuple[list, ...]]:
        """Bulk-read the steps of `heads`; returns (row -> episode index, t, columns) after
        checking that each episode's steps are exactly t = 0..length-1."""
        ids = [int(h.id) for h in heads]
        cols = self._step_columns(conn, ids)
        eid = np.asarray(cols[0], np.int64)
        ts = np.asarray(cols[1], np.int64)
        ep_index = np.searchsorted(np.asarray(ids, np.int64), eid)
        counts = np.bincount(ep_index, minlength=len(ids)) if len(eid) else np.zeros(len(ids), int)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        if len(eid) and not np.array_equal(ts, np.arange(len(ts)) - starts[ep_index]):
            bad = int(eid[np.flatnonzero(ts != np.arange(len(ts)) - starts[ep_index])[0]])
            raise StoreError(f"episode {bad}: stored steps are not t = 0..length-1")
        for h, n in zip(heads, counts, strict=True):
            if h.status != "open" and int(n) != int(h.length):
                raise StoreError(f"episode {h.id}: header says {h.length} steps, store has {n}")
        return ep_index, ts, cols

    def load_dataset(
        self,
        domain: str,
        session_ids: Sequence[int] | None = None,
        participant_ids: Sequence[int] | None = None,
        status: str | Sequence[str] | None = "complete",
        limit: int | None = None,
        *,
        phases: Sequence[str] | None = None,
        interface_kinds: Sequence[str] | None = None,
    ) -> TrajectoryDataset:
        """Episodes of `domain` (filtered, oldest first) as padded arrays.

        Values are exactly the float32 values stored. `status=None` takes every status;
        the default takes complete episodes only (aborted ones are excluded). meta[i]
        carries episode_id, session_id, participant_id, phase, interface kind/version...
        """
        with self._read() as conn:
            heads = self._episode_headers(
                conn,
                domain=domain,
                session_ids=session_ids,
                participant_ids=participant_ids,
                status=status,
                phases=phases,
                interface_kinds=interface_kinds,
                limit=limit,
            )
            if not heads:
                raise StoreError(
                    f"no {status or 'stored'} episodes of domain {domain!r} "
                    f"match (sessions={session_ids}, participants={participant_ids}, "
                    f"phases={phases})"
                )
            dims = {(h.state_dim, h.command_dim) for h in heads}
            if len(dims) != 1:
                raise StoreError(
                    f"domain {domain!r} episodes have mixed (state_dim, command_dim) "
                    f"{sorted(dims)}; filter them apart"
                )
            ep_index, ts, cols = self._fetch(conn, heads)
        sd, cd = dims.pop()
        n = len(heads)
        lengths = (
            np.bincount(ep_index, minlength=n).astype(np.int64)
            if len(ts)
            else np.zeros(n, np.int64)
        )
        t_max = int(lengths.max()) if n else 0
        ds = TrajectoryDataset(
            domain=domain,
            states=np.zeros((n, t_max, sd), np.float32),
            next_states=np.zeros((n, t_max, sd), np.float32),
            commands=np.zeros((n, t_max, cd), np.float32),
            actions=np.zeros((n, t_max), np.int64),
            rewards=np.zeros((n, t_max), np.float32),
            lengths=lengths,
            success=np.array([bool(h.success) for h in heads], bool),
            goals=np.array([int(h.goal) for h in heads], np.int64),
            meta=[self._meta(h) for h in heads],
        )
        if len(ts):
            steps = unpack_steps(*cols[2:], state_dim=sd, command_dim=cd)
            ds.states[ep_index, ts] = steps.states
            ds.next_states[ep_index, ts] = steps.next_states
            ds.commands[ep_index, ts] = steps.commands
            ds.actions[ep_index, ts] = steps.actions
            ds.rewards[ep_index, ts] = steps.rewards
        return ds

    def iter_episodes(
        self,
        domain: str | None = None,
        session_ids: Sequence[int] | None = None,
        participant_ids: Sequence[int] | None = None,
        status: str | Sequence[str] | None = "complete",
        *,
        phases: Sequence[str] | None = None,
        chunk_size: int = 256,
    ) -> Iterator[Episode]:
        """Matching episodes one by one (oldest first), read `chunk_size` episodes per query."""
        last = None
        while True:
            with self._read() as conn:
                heads = self._episode_headers(
                    conn,
                    domain=domain,
                    session_ids=session_ids,
                    participant_ids=participant_ids,
                    status=status,
                    phases=phases,
                    after_id=last,
                    limit=chunk_size,
                )
                if not heads:
                    return
                ep_index, _, cols = self._fetch(conn, heads)
            yield from self._decode(heads, ep_index, cols)
            last = int(heads[-1].id)

    def get_episode(self, episode_id: int) -> Episode:
        """One episode (any status) by id."""
        with self._read() as conn:
            heads = self._episode_headers(conn, episode_ids=[episode_id], status=None)
            if not heads:
                raise StoreError(f"no episode with id {episode_id}")
            ep_index, _, cols = self._fetch(conn, heads)
        return next(self._decode(heads, ep_index, cols))

    def _decode(
        self, heads: Sequence[Any], ep_index: np.ndarray, cols: tuple[list, ...]
    ) -> Iterator[Episode]:
        counts = (
            np.bincount(ep_index, minlength=len(heads))
            if len(ep_index)
            else np.zeros(len(heads), np.int64)
        )
        start = 0
        for h, n in zip(heads, counts, strict=True):
            sl = slice(start, start + int(n))
            start += int(n)
            steps = unpack_steps(
                *(col[sl] for col in cols[2:]),
                state_dim=int(h.state_dim),
                command_dim=int(h.command_dim),
                copy=True,
            )
            yield Episode(
                domain=h.domain,
                goal=int(h.goal),
                states=steps.states,
                next_states=steps.next_states,
                commands=steps.commands,
                actions=steps.actions,
                rewards=steps.rewards,
                success=bool(h.success),
                meta=self._meta(h),
            )

    def episode_ids(
        self,
        domain: str | None = None,
        status: str | Sequence[str] | None = None,
        session_ids: Sequence[int] | None = None,
    ) -> list[int]:
        with self._read() as conn:
            return [
                int(h.id)
                for h in self._episode_headers(
                    conn, domain=domain, status=status, session_ids=session_ids
                )
            ]

    def counts(self) -> dict[str, int]:
        """Rows per table."""
        with self._read() as conn:
            return {
                name: int(conn.execute(select(func.count()).select_from(table)).scalar_one())
                for name, table in Base.metadata.tables.items()
            }

    # ---- per-session and per-study aggregates (the live server's progress views)

    def session_counts(
        self, session_ids: Sequence[int], *, skip_calibration_kinds: Sequence[str] = ()
    ) -> dict[int, SessionCounts]:
        """What each session holds, counted in one read transaction: episodes and their
        successes by status, calibrations (those of `skip_calibration_kinds` not counted),
        survey answers."""
        e = EpisodeRow.__table__.c
        c = Calibration.__table__.c
        sr = SurveyResponse.__table__.c
        skip = list(skip_calibration_kinds)
        out: dict[int, SessionCounts] = {}
        with self._read() as conn:
            for sid in session_ids:
                rows = conn.execute(
                    select(e.status, func.count(), func.sum(e.success.cast(Integer)))
                    .where(e.session_id == sid)
                    .group_by(e.status)
                ).all()
                n_cal = conn.execute(
                    select(func.count())
                    .select_from(Calibration.__table__)
                    .where(c.session_id == sid, c.interface_kind.not_in(skip))
                ).scalar_one()
                n_survey = conn.execute(
                    select(func.count())
                    .select_from(SurveyResponse.__table__)
                    .where(sr.session_id == sid)
                ).scalar_one()
                out[int(sid)] = SessionCounts(
                    episodes={r[0]: int(r[1]) for r in rows},
                    successes={r[0]: int(r[2] or 0) for r in rows},
                    calibrations=int(n_cal),
                    survey_answers=int(n_survey),
                )
        return out

    def latest_calibration(
        self, participant_id: int, *, skip_kinds: Sequence[str] = ()
    ) -> dict[str, Any] | None:
        """The participant's newest calibration over all their sessions (those of
        `skip_kinds` passed over), without its samples: {id, interface_kind, params,
        n_samples}; None when they have none."""
        c = Calibration.__table__.c
        s = Session.__table__.c
        skip = list(skip_kinds)
        with self._read() as conn:
            row = conn.execute(
                select(c.id, c.interface_kind, c.params, c.n_samples)
                .join(Session.__table__, s.id == c.session_id)
                .where(s.participant_id == participant_id, c.interface_kind.not_in(skip))
                .order_by(c.id.desc())
                .limit(1)
            ).first()
        if row is None:
            return None
        return {
            "id": int(row.id),
            "interface_kind": row.interface_kind,
            "params": row.params,
            "n_samples": int(row.n_samples),
        }

    def complete_episodes_by_study(self) -> dict[int, dict[str, int]]:
        """study id -> {"episodes", "steps"} of its complete episodes (sessions in no study
        are not counted)."""
        e = EpisodeRow.__table__.c
        s = Session.__table__.c
        with self._read() as conn:
            rows = conn.execute(
                select(s.study_id, func.count(), func.sum(e.length))
                .select_from(EpisodeRow.__table__.join(Session.__table__, s.id == e.session_id))
                .where(e.status == "complete", s.study_id.is_not(None))
                .group_by(s.study_id)
            ).all()
        return {int(r[0]): {"episodes": int(r[1]), "steps": int(r[2] or 0)} for r in rows}

    # ---- surveys

    def add_survey_response(
        self, session_id: int, item: str, value: float | None = None, text: str | None = None
    ) -> int:
        """One questionnaire answer (a Likert value, free text, or both)."""
        if value is None and text is None:
            raise StoreError(f"survey item {item!r}: give a value or a text")
        if value is not None and not math.isfinite(float(value)):
            raise StoreError(f"survey item {item!r}: value must be finite, got {value}")
        with self._write() as conn:
            self._require(conn, Session, session_id, "session")
            res = conn.execute(
                SurveyResponse.__table__.insert().values(
                    session_id=session_id,
                    item=item,
                    value=None if value is None else float(value),
                    text=text,
                    created_at=utcnow(),
                )
            )
            return int(res.inserted_primary_key[0])

    def add_survey_answers(
        self,
        session_id: int,
        answers: Sequence[tuple[str, float | None, str | None]],
        end_session: bool = False,
    ) -> list[int]:
        """A whole questionnaire, (item, value, text) per answer, in ONE transaction (and the
        session's end with it): a survey counts as answered once one answer exists, so a
        failure half-way must leave none."""
        for item, value, text_ in answers:
            if value is None and text_ is None:
                raise StoreError(f"survey item {item!r}: give a value or a text")
            if value is not None and not math.isfinite(float(value)):
                raise StoreError(f"survey item {item!r}: value must be finite, got {value}")
        with self._write() as conn:
            self._require(conn, Session, session_id, "session")
            ids = []
            for item, value, text_ in answers:
                res = conn.execute(
                    SurveyResponse.__table__.insert().values(
                        session_id=session_id,
                        item=item,
                        value=None if value is None else float(value),
                        text=text_,
                        created_at=utcnow(),
                    )
                )
                ids.append(int(res.inserted_primary_key[0]))
            if end_session:
                conn.execute(
                    update(Session).where(Session.id == session_id).values(ended_at=utcnow())
                )
            return ids

    def survey_responses(self, session_id: int) -> list[dict]:
        sr = SurveyResponse.__table__.c
        with self._read() as conn:
            rows = (
                conn.execute(
                    select(sr.id, sr.item, sr.value, sr.text, sr.created_at)
                    .where(sr.session_id == session_id)
                    .order_by(sr.id)
                )
                .mappings()
                .all()
            )
        return [{**dict(r), "created_at": _iso(r["created_at"])} for r in rows]

    # ---- fine-tuning guard events

    def add_policy_event(
        self,
        participant_id: int,
        kind: str,
        online_episode: int,
        details: dict | None = None,
        session_id: int | None = None,
    ) -> int:
        """Log one guard event (interface/orbit/guard.py: swap_back | freeze). Returns its id."""
        if kind not in POLICY_EVENT_KINDS:
            raise StoreError(f"policy event kind {kind!r} is not one of {POLICY_EVENT_KINDS}")
        with self._write() as conn:
            self._require(conn, Participant, participant_id, "participant")
            if session_id is not None:
                self._require(conn, Session, session_id, "session")
            res = conn.execute(
                PolicyEvent.__table__.insert().values(
                    participant_id=participant_id,
                    session_id=session_id,
                    kind=kind,
                    online_episode=int(online_episode),
                    details=_jsonable(details or {}, "policy event details"),
                    created_at=utcnow(),
                )
            )
            return int(res.inserted_primary_key[0])

    def policy_events(
        self, participant_id: int | None = None, participant_ids: Sequence[int] | None = None
    ) -> list[dict]:
        """Guard events, oldest first: of one participant, of several, or all (each with the
        participant's label, e.g. a study participant's code)."""
        pe, pa = PolicyEvent.__table__.c, Participant.__table__.c
        q = (
            select(
                pe.id,
                pe.participant_id,
                pa.label.label("participant_label"),
                pe.session_id,
                pe.kind,
                pe.online_episode,
                pe.details,
                pe.created_at,
            )
            .join_from(PolicyEvent.__table__, Participant.__table__, pe.participant_id == pa.id)
            .order_by(pe.id)
        )
        if participant_id is not None:
            q = q.where(pe.participant_id == participant_id)
        if participant_ids is not None:
            q = q.where(pe.participant_id.in_([int(i) for i in participant_ids]))
        with self._read() as conn:
            rows = conn.execute(q).mappings().all()
        return [{**dict(r), "created_at": _iso(r["created_at"])} for r in rows]
