"""The export of a study with no complete episode: its episodes.npz must hold the same arrays as a
study with episodes (same keys, dtypes and per-step sizes), with zero episodes, so a reader
needs no special case. The export mutants that gave the empty arrays another shape or dtype
survived tests/test_export_contents.py, which checks only the episode count and the sizes of
states and commands (results/mutation/README.md). Real store (SQLite and, when reachable,
PostgreSQL) and the real StudyRecords the server uses."""

from __future__ import annotations

import io
import zipfile
from types import SimpleNamespace

import numpy as np

from interface.dataset import Episode
from server.live.records import StudyRecords
from server.routers.export import export_study_zip
from studies.protocol import parse_protocol
from studies.store import EpisodeStore


def _npz(store: EpisodeStore, records: StudyRecords, name: str, episodes: int) -> dict:
    protocol = {
        "name": name,
        "domain": "nav",
        "max_steps": 12,
        "phases": [{"id": "A", "interface": "directional", "episodes": 2}],
    }
    study = records.create_study(name, parse_protocol(protocol))
    ref, _ = records.register_participant(study, "P01", records.study_protocol(study))
    sid = store.start_session(ref.participant_id, "A", "directional", study_id=study)
    rng = np.random.default_rng(3)
    for _ in range(episodes):
        n = 3
        store.add_episode(
            Episode(
                domain="nav",
                goal=1,
                states=rng.normal(size=(n, 2)).astype(np.float32),
                next_states=rng.normal(size=(n, 2)).astype(np.float32),
                commands=rng.normal(size=(n, 128)).astype(np.float32),
                actions=rng.integers(0, 4, n),
                rewards=rng.normal(size=n).astype(np.float32),
                success=True,
                meta={},
            ),
            sid,
        )
    data = export_study_zip(SimpleNamespace(records=records, store=store), study)
    with np.load(io.BytesIO(zipfile.ZipFile(io.BytesIO(data)).read("episodes.npz"))) as z:
        return {k: z[k] for k in z.files}


def test_an_empty_studys_npz_has_the_arrays_of_a_full_one_with_zero_episodes(store_url):
    with EpisodeStore(store_url) as store:
        records = StudyRecords(store)
        full = _npz(store, records, "full", episodes=2)
        empty = _npz(store, records, "empty", episodes=0)
    assert sorted(empty) == sorted(full)
    assert str(empty["domain"]) == str(full["domain"]) == "nav"
    for key, want in full.items():
        got = empty[key]
        assert got.dtype == want.dtype, key
        if key == "domain":
            continue
        # (episodes, steps, size) per key: zero episodes; zero steps (no episode has any);
        # the per-step sizes of the full study
        assert got.shape[0] == 0, (key, got.shape)
        assert got.shape[2:] == want.shape[2:], (key, got.shape, want.shape)
        if got.ndim >= 2:
            assert got.shape[1] == 0, (key, got.shape)
