"""The export's command line (`python -m server.routers.export`, what `export_in_child` runs),
called in this process: it must write the archive the server would for that study, from the
database named in the environment (never argv), and refuse to run without one. The child process
tests (tests/test_export_contents.py) run the same code out of mutmut's sight, so every mutant
of `main` had "no tests" (results/mutation/README.md)."""

from __future__ import annotations

import io
import zipfile
from types import SimpleNamespace

import numpy as np
import pytest

from interface.dataset import Episode
from server.live.records import StudyRecords
from server.routers.export import DB_URL_ENV, export_study_zip, main
from studies.protocol import parse_protocol
from studies.store import EpisodeStore


def _study_with_episodes(url: str) -> tuple[int, bytes]:
    """Two studies in one database; returns the second's id and the server's export of it."""
    rng = np.random.default_rng(7)
    with EpisodeStore(url) as store:
        records = StudyRecords(store)
        ids = []
        for name in ("first", "second"):
            protocol = {
                "name": name,
                "domain": "nav",
                "max_steps": 12,
                "phases": [{"id": "A", "interface": "directional", "episodes": 2}],
            }
            study = records.create_study(name, parse_protocol(protocol))
            ref, _ = records.register_participant(study, "P01", records.study_protocol(study))
            sid = store.start_session(ref.participant_id, "A", "directional", study_id=study)
            for n in (3, 2):
                ep = Episode(
                    domain="nav",
                    goal=int(rng.integers(4)),
                    states=rng.normal(size=(n, 2)).astype(np.float32),
                    next_states=rng.normal(size=(n, 2)).astype(np.float32),
                    commands=rng.normal(size=(n, 4)).astype(np.float32),
                    actions=rng.integers(0, 4, n),
                    rewards=rng.normal(size=n).astype(np.float32),
                    success=True,
                    meta={},
                )
                store.add_episode(ep, sid)
            store.add_survey_response(sid, "I felt in control", value=3)
            ids.append(study)
        want = export_study_zip(SimpleNamespace(store=store, records=records), ids[1])
    return ids[1], want


def test_main_writes_the_servers_archive_of_the_study_named(tmp_path, monkeypatch):
    url = f"sqlite:///{tmp_path / 'orbit.db'}"
    study, want = _study_with_episodes(url)
    out = tmp_path / "out.zip"
    monkeypatch.setenv(DB_URL_ENV, url)
    assert main(["--study-id", str(study), "--out", str(out)]) == 0
    got, ref = zipfile.ZipFile(out), zipfile.ZipFile(io.BytesIO(want))
    assert sorted(got.namelist()) == sorted(ref.namelist())
    for name in ref.namelist():  # byte for byte: the export holds no time of its own
        assert got.read(name) == ref.read(name), name


def test_main_refuses_to_run_without_the_database_or_the_study(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv(DB_URL_ENV, raising=False)
    out = tmp_path / "out.zip"
    with pytest.raises(SystemExit) as err:
        main(["--study-id", "1", "--out", str(out)])
    assert err.value.code == 2
    assert DB_URL_ENV in capsys.readouterr().err
    monkeypatch.setenv(DB_URL_ENV, f"sqlite:///{tmp_path / 'orbit.db'}")
    with pytest.raises(SystemExit) as err:
        main(["--out", str(out)])  # which study is not optional
    assert err.value.code == 2
    assert "--study-id" in capsys.readouterr().err
    assert not out.exists()
