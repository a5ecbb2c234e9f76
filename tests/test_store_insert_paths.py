"""Episode store, the two ways steps are inserted: SQLite and PostgreSQL take one driver-level
executemany; any other SQLAlchemy backend goes through Core's insert. Both must store the same
rows. Only the driver path ran in the other tests, so the store's mutants that broke the Core
path (or sent SQLite down it) survived (results/mutation/README.md). Here the Core path runs on
the same database by giving the engine's dialect another name, and the episodes written both
ways must read back bit for bit. Every test runs on SQLite and (when reachable) PostgreSQL."""

from __future__ import annotations

import numpy as np
import pytest

from interface.dataset import Episode
from studies.store import EpisodeStore

SD, CD = 3, 5


def _steps(seed: int, n: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    return (
        rng.normal(size=(n, SD)).astype(np.float32),
        rng.normal(size=(n, SD)).astype(np.float32),
        rng.normal(size=(n, CD)).astype(np.float32),
        rng.integers(0, 4, n),
        rng.normal(size=n).astype(np.float32),
    )


def _write_both_ways(store: EpisodeStore, sid: int, seed: int) -> tuple[int, int]:
    """One episode written whole (add_episode), one step by step (open, append, end)."""
    whole = store.add_episode(Episode("nav", 1, *_steps(seed, 4), success=True, meta={}), sid)
    eid = store.open_episode(sid, "nav", 2, SD, CD)
    store.append_steps(eid, 0, *_steps(seed + 1, 3))
    store.end_episode(eid, "complete", True, t0=3, tail=_steps(seed + 2, 2))
    return whole, eid


def _assert_read_back(store: EpisodeStore, whole: int, stepwise: int, seed: int) -> None:
    want = {
        whole: _steps(seed, 4),
        stepwise: tuple(
            np.concatenate(p) for p in zip(_steps(seed + 1, 3), _steps(seed + 2, 2), strict=True)
        ),
    }
    for eid, (s, ns, c, a, r) in want.items():
        ep = store.get_episode(eid)
        assert ep.length == len(a)
        np.testing.assert_array_equal(ep.states, s)
        np.testing.assert_array_equal(ep.next_states, ns)
        np.testing.assert_array_equal(ep.commands, c)
        np.testing.assert_array_equal(ep.actions, a)
        np.testing.assert_array_equal(ep.rewards, r)


@pytest.mark.parametrize("path", ["driver", "core"])
def test_steps_read_back_exactly_through_either_insert_path(store, monkeypatch, path):
    sid = store.start_session(store.add_participant("simulated", "sim"), "B", "orbit")
    if path == "core":
        # a backend the store has no driver-level statement for: Core's insert is used
        monkeypatch.setattr(store.engine.dialect, "name", "otherdb")
    whole, stepwise = _write_both_ways(store, sid, seed=3)
    monkeypatch.undo()
    _assert_read_back(store, whole, stepwise, seed=3)
