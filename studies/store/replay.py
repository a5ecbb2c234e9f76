"""A participant of a study in the episode store, replayed as a recorded-gaze user.

What a lab does after a pilot: try a new interface on the people it already recorded.
The CLI form is

    --user store:<db-url>#<study>/<code>

e.g. `--user store:runs/study.db#pilot/P01` (a SQLite path) or
`--user "store:postgresql://orbit@db/orbit#pilot/P01"`. <study> is the study's name (the
newest of that name) or its id; <code> is the participant's label in the store (the code
the experimenter registered, "x2t-P3" for a simulated study's recorded user). The last
`#` splits the URL from the study, the last `/` the study from the code.

What is replayed, as stored: the participant's calibration samples in that study (their
0..3 direction labels) and the 128-D command of every step of their complete episodes in
that study (both interfaces, all phases), each filed under the target the domain intent
points at from that step's state and the episode's goal
(`interface.users.recording_from_episodes`). The store is read here, through its API
(listing + `EpisodeStore`); the user class in interface/users gets plain arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sqlalchemy.engine import make_url

from interface.users import GazeRecording, ReplayedGazeUser, recording_from_episodes
from studies.store.listing import find_study, list_participants, list_sessions
from studies.store.store import EpisodeStore, StoreError, normalize_url

STORE_PREFIX = "store:"


@dataclass(frozen=True)
class StoreUserRef:
    """Where a stored participant lives: database URL, study (name or id), participant code."""

    url: str
    study: str
    code: str


def is_store_user(spec: object) -> bool:
    """True for a `store:...` user spec (anything else is a plain user kind)."""
    return isinstance(spec, str) and spec.startswith(STORE_PREFIX)


def parse_store_user(spec: str) -> StoreUserRef:
    """`store:<db-url>#<study>/<code>` -> StoreUserRef; ValueError says what is missing."""
    form = "store:<db-url>#<study>/<code>"
    if not is_store_user(spec):
        raise ValueError(f"a stored participant is given as {form}, got {spec!r}")
    url, sep, where = spec[len(STORE_PREFIX) :].rpartition("#")
    study, slash, code = where.rpartition("/")
    if not sep or not slash or not url or not study or not code:
        raise ValueError(f"a stored participant is given as {form}, got {spec!r}")
    return StoreUserRef(url, study, code)


def load_store_recording(store: EpisodeStore, study: str | int, code: str) -> GazeRecording:
    """The calibration samples and recorded commands of participant `code` in `study`."""
    info = find_study(store, study)
    sessions = list_sessions(store, info["id"])
    people = list_participants(store, sorted({s["participant_id"] for s in sessions}))
    matches = [p for p in people if p["label"] == code]
    if not matches:
        codes = ", ".join(sorted(str(p["label"]) for p in people)) or "none"
        raise StoreError(
            f"no participant {code!r} with sessions in study {info['name']!r} "
            f"(id {info['id']}; participants: {codes})"
        )
    pids = {p["id"] for p in matches}
    sids = [s["id"] for s in sessions if s["participant_id"] in pids]
    calibrations = [c for sid in sids for c in store.calibrations(sid)]
    usable = [c for c in calibrations if c.target_labels is not None]
    if not usable:
        raise StoreError(
            f"participant {code!r} of study {info['name']!r} has no calibration samples "
            "with direction labels"
        )
    episodes = list(store.iter_episodes(session_ids=sids))
    if not episodes:
        raise StoreError(f"participant {code!r} of study {info['name']!r} has no complete episodes")
    return recording_from_episodes(
        episodes,
        np.concatenate([c.features for c in usable]),
        np.concatenate([c.target_labels for c in usable]),
        source={
            "store": store.display_url,
            "study": info["name"],
            "study_id": info["id"],
            "code": code,
            "participant_id": sorted(pids)[0] if len(pids) == 1 else sorted(pids),
            "episodes": len(episodes),
        },
    )


def store_user(spec: str, domain: str, lag_prob: float = 0.0) -> ReplayedGazeUser:
    """The user for `--user store:<db-url>#<study>/<code>`; ValueError on any bad reference."""
    ref = parse_store_user(spec)
    try:
        url = make_url(normalize_url(ref.url))
        if url.get_backend_name() == "sqlite" and url.database not in (None, "", ":memory:"):
            if not Path(url.database).is_file():  # opening it would create an empty store
                raise StoreError(f"no episode store at {url.database}")
        with EpisodeStore(ref.url) as store:
            recording = load_store_recording(store, ref.study, ref.code)
    except StoreError as e:  # the CLIs report ValueError as bad input (exit 2)
        raise ValueError(str(e)) from e
    return ReplayedGazeUser(domain, recording, lag_prob)


def display_spec(spec: str) -> str:
    """The spec with any password in its URL masked (for result files)."""
    if not is_store_user(spec):
        return spec
    ref = parse_store_user(spec)
    url = ref.url  # a bare SQLite path has no password
    if "://" in url:
        url = make_url(url).render_as_string(hide_password=True)
    return f"{STORE_PREFIX}{url}#{ref.study}/{ref.code}"
