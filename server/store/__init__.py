"""The episode store: one SQLAlchemy schema for live sessions, simulated collection and training."""

from server.store.models import SCHEMA_VERSION
from server.store.store import (
    CalibrationRecord,
    EpisodeStore,
    SchemaVersionError,
    StoreError,
    normalize_url,
)

__all__ = [
    "SCHEMA_VERSION",
    "CalibrationRecord",
    "EpisodeStore",
    "SchemaVersionError",
    "StoreError",
    "normalize_url",
]
