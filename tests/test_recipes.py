"""One user factory, one offline-data recipe, one seeding rule (interface/users/factory.py,
interface/collection.py, interface/streams.py), shared by `orbit collect` and the experiments;
the CLI modules only parse and print."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from interface.collection import collect_offline
from interface.users import RecordedGazeUser, calibration_samples, make_user
from server.cli import app
from studies.collection import CollectConfig, run_collection
from studies.store import EpisodeStore

REPO = Path(__file__).resolve().parents[1]


def test_orbit_collect_files_the_experiments_offline_data(tmp_path):
    """The store gets exactly the episodes `collect_offline` draws for the same seed."""
    cfg = CollectConfig(db=str(tmp_path / "o.db"), interfaces=3, episodes_per_interface=4, seed=2)
    summary = run_collection(cfg, progress=False)
    assert [p["seed"] for p in summary["per_interface"]] == [2000, 2001, 2002]
    with EpisodeStore(cfg.db) as store:
        stored = store.load_dataset("nav")
    mem = collect_offline("nav", [make_user("nav", "scripted", 0)], 3, 4, seed=2)
    assert stored.n_episodes == mem.n_episodes == 12
    for name in ("states", "next_states", "commands", "rewards"):
        a, b = getattr(stored, name), getattr(mem, name)[:, : stored.states.shape[1]]
        assert np.array_equal(a.view(np.uint32), b.view(np.uint32)), name
    for name in ("actions", "lengths", "success", "goals"):
        got, want = getattr(stored, name), getattr(mem, name)
        if got.ndim == 2:
            want = want[:, : got.shape[1]]
        assert np.array_equal(got, want), name


def test_collect_refuses_a_seed_outside_the_offline_range(tmp_path):
    db = tmp_path / "never.db"
    r = CliRunner().invoke(app, ["collect", "--db", str(db), "--seed", "10"])
    assert r.exit_code == 2 and "offline data: seed must lie in [0, 10)" in r.output
    assert not db.exists()


def test_make_user_is_the_one_factory():
    by_seed = make_user("nav", "scripted", seed=3)
    assert by_seed.describe()["projection_seed"] == 3  # no participant: one seed, one person
    assert make_user("nav", "scripted", 5, seed=3).describe()["projection_seed"] == 5
    assert make_user("nav", "simulated").describe()["intent"] == "scripted"  # the old name
    person = make_user("nav", "recorded", session="offline")
    assert isinstance(person, RecordedGazeUser) and person.describe()["participant"] == 0
    assert calibration_samples(person) == 20 and calibration_samples(by_seed) == 10
    with pytest.raises(ValueError, match="user must be 'ppo', 'scripted' or 'recorded'"):
        make_user("nav", "robot")


def _functions(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    return {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}


def test_the_cli_holds_no_recipes_and_scripts_import_the_library():
    collect = _functions(REPO / "server/cli/collect.py")
    assert collect == {"collect", "evaluate_cmd", "register"}, collect
    tree = ast.parse((REPO / "results/directional/make_results.py").read_text())
    modules = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert "interface.evaluation" in modules
    assert not any(m and m.startswith("server") for m in modules), modules
