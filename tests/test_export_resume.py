"""Two store reads of the live server that were fixed to nav: the study export's steps.csv and
the online history a resumed participant's fine-tuning gets back. Pushing (4-D states) shows
both: nav's two state columns would hide the puck, a "nav" filter would find no episodes."""

from __future__ import annotations

import csv
import io
import zipfile
from types import SimpleNamespace

import numpy as np
import pytest

from interface.directional import DirectionalInterface
from interface.rollout import rollout
from interface.users import SimulatedUser
from server.live.records import StudyRecords
from server.routers.export import export_study_zip
from studies.store import EpisodeStore


@pytest.fixture
def pushing_study(tmp_path):
    """One participant of a pushing study: a directional and an ORBIT session, 3 episodes each."""
    store = EpisodeStore(tmp_path / "pushing.db")
    study = store.add_study("pushing pilot", {"domain": "pushing"})
    pid = store.add_participant("human", "P01", {"study_id": study, "index": 0, "order": ["A"]})
    user = SimulatedUser("pushing")
    rng = np.random.default_rng(0)
    iface = DirectionalInterface.calibrate("pushing", user, rng)
    by_kind = {}
    for kind in ("directional", "orbit"):
        sid = store.start_session(pid, kind, kind, study_id=study)
        by_kind[kind] = rollout("pushing", iface, user, 3, rng)
        store.add_episodes(by_kind[kind], sid)
        store.end_session(sid)
    yield SimpleNamespace(store=store, study=study, pid=pid, episodes=by_kind)
    store.close()


def test_export_writes_every_state_dimension(pushing_study):
    s = pushing_study
    ctx = SimpleNamespace(records=StudyRecords(s.store), store=s.store)
    z = zipfile.ZipFile(io.BytesIO(export_study_zip(ctx, s.study)))
    rows = list(csv.reader(io.StringIO(z.read("steps.csv").decode())))
    head = rows[0]
    assert head[2:10] == [f"state_{i}" for i in range(4)] + [f"next_state_{i}" for i in range(4)]
    assert head[10:12] == ["action", "reward"] and len(head) == 12 + 128
    episodes = s.episodes["directional"] + s.episodes["orbit"]
    states = np.concatenate([e.states for e in episodes])
    nexts = np.concatenate([e.next_states for e in episodes])
    got = np.array([[float(v) for v in r[2:10]] for r in rows[1:]])
    assert got.shape == (len(states), 8)
    np.testing.assert_allclose(got[:, :4], states, rtol=1e-6, atol=1e-7)  # the puck too
    np.testing.assert_allclose(got[:, 4:], nexts, rtol=1e-6, atol=1e-7)


def test_a_resumed_participant_gets_back_their_orbit_episodes_in_the_studys_domain(
    pushing_study,
):
    s = pushing_study
    history = StudyRecords(s.store).orbit_history(s.pid, "pushing")
    expected = s.episodes["orbit"]
    assert len(history) == len(expected) == 3
    for got, want in zip(history, expected, strict=True):
        assert np.array_equal(got.commands, want.commands)
        assert got.meta["interface_kind"] == want.meta["interface_kind"]
    assert StudyRecords(s.store).orbit_history(s.pid, "nav") == []
