"""The episode store: one SQLAlchemy schema for live sessions, simulated collection and training.

    from studies.store import EpisodeStore

    with EpisodeStore("runs/study.db") as store:          # or "postgresql://user@host/db"
        pid = store.add_participant("human")              # simulated | recorded | human
        sid = store.start_session(pid, phase="A", interface_kind="orbit")
        store.add_calibration(sid, "directional", estimator.to_dict(), feats, xy, labels)
        eid = store.add_episode(episode, sid)             # episode row + all steps: one transaction
        data = store.load_dataset("nav", session_ids=[sid])  # TrajectoryDataset, exact float32

Step by step (the live server): `open_episode` -> `append_step(s)` -> `finish_episode` or
`abort_episode` (aborted episodes keep their steps; `load_dataset` skips them unless
`status="aborted"` or `status=None`); `abort_open_episodes()` on start-up closes leftovers.
Files: models.py (the schema), engine.py (URL, SQLite pragmas, transactions, schema check),
codec.py (arrays <-> rows: `pack_steps` / `unpack_steps`), store.py (`EpisodeStore`),
listing.py (studies, sessions, participants), replay.py (a stored participant as a
recorded-gaze user). SQL lives in this package only (tests/test_layering.py). Figures:
benchmarks/bench_store.py, results/collect/.
"""

from studies.store.models import SCHEMA_VERSION
from studies.store.store import (
    CalibrationRecord,
    EpisodeStore,
    SchemaVersionError,
    SessionCounts,
    StoreError,
    normalize_url,
    redacted_url,
)

__all__ = [
    "SCHEMA_VERSION",
    "CalibrationRecord",
    "EpisodeStore",
    "SessionCounts",
    "SchemaVersionError",
    "StoreError",
    "normalize_url",
    "redacted_url",
]
