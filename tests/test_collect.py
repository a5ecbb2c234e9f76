"""`orbit collect`: seeded directional interfaces x episodes into the store, reloaded exactly."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from interface.collection import calibrate_directional
from interface.dataset import TrajectoryDataset
from interface.directional import GazeEstimator
from interface.rollout import rollout
from interface.users import make_user
from server.cli import app
from studies.collection import CollectConfig, run_collection
from studies.store import EpisodeStore


def regenerate(cfg: CollectConfig) -> tuple[list, list]:
    """Re-run the collection's draws outside the store: (episodes, calibration samples)."""
    episodes, calibrations = [], []
    for i in range(cfg.interfaces):
        participant = cfg.participants[i % len(cfg.participants)]
        user = make_user(cfg.domain, cfg.user, participant, session=cfg.gaze_session)
        rng = np.random.default_rng(cfg.seed * 1000 + i)  # interface.streams.offline_seed
        interface, feats, targets, labels = calibrate_directional(
            cfg.domain, user, rng, cfg.samples_per_direction
        )
        calibrations.append((feats, targets, labels))
        episodes += rollout(
            cfg.domain, interface, user, cfg.episodes_per_interface, rng, batch=cfg.batch
        )
    return episodes, calibrations


def test_collect_stores_exactly_what_was_rolled_out(store_url):
    cfg = CollectConfig(domain="nav", db=store_url, interfaces=3, episodes_per_interface=5, seed=5)
    summary = run_collection(cfg, progress=False)
    assert summary["n_episodes"] == 15
    assert summary["rows_added"]["sessions"] == 3 and summary["rows_added"]["calibrations"] == 3
    assert summary["config"]["samples_per_direction"] == 10  # the paper's, in simulation
    assert summary["rows_added"]["calibration_samples"] == 3 * 4 * 10
    assert summary["rows_added"]["steps"] == summary["n_steps"]
    assert [p["seed"] for p in summary["per_interface"]] == [5000, 5001, 5002]

    want_eps, want_cal = regenerate(CollectConfig(**summary["config"]))
    want = TrajectoryDataset.from_episodes(want_eps)
    with EpisodeStore(store_url) as store:
        got = store.load_dataset("nav")
        # every stored array, bitwise for the float32 ones
        for name in ("states", "next_states", "commands", "rewards"):
            assert getattr(got, name).dtype == np.float32
            assert np.array_equal(
                getattr(got, name).view(np.uint32), getattr(want, name).view(np.uint32)
            ), name
        for name in ("actions", "lengths", "success", "goals"):
            assert np.array_equal(getattr(got, name), getattr(want, name)), name
        sessions = [p["session_id"] for p in summary["per_interface"]]
        assert [m["session_id"] for m in got.meta] == [s for s in sessions for _ in range(5)]
        assert {m["interface_kind"] for m in got.meta} == {"directional"}
        assert [m["seed"] for m in got.meta[::5]] == [5000, 5001, 5002]
        for (feats, targets, labels), p in zip(want_cal, summary["per_interface"], strict=True):
            rec = store.get_calibration(p["calibration_id"])
            assert np.array_equal(rec.features.view(np.uint32), feats.view(np.uint32))
            assert np.array_equal(rec.targets_xy, targets)
            assert np.array_equal(rec.target_labels, labels)
            # the stored estimator is the one that chose the actions
            est = GazeEstimator.from_dict(rec.params["estimator"])
            ref = GazeEstimator().fit(feats, targets)
            assert np.allclose(est.predict(feats), ref.predict(feats))


def test_collect_cli_json_and_result_file(tmp_path):
    db, out = tmp_path / "offline.db", tmp_path / "out" / "summary.json"
    args = [
        "collect",
        "--domain",
        "nav",
        "--interfaces",
        "2",
        "--episodes-per-interface",
        "4",
        "--db",
        str(db),
        "--seed",
        "3",
        "--json",
        "--out",
        str(out),
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    printed = json.loads(result.stdout)
    assert json.loads(out.read_text()) == printed
    assert printed["n_episodes"] == 8 and printed["file_size_bytes"] == db.stat().st_size
    assert printed["rows_total"]["episodes"] == 8
    # a second run appends new sessions; nothing already stored is touched
    again = json.loads(CliRunner().invoke(app, args).stdout)
    assert again["rows_added"]["episodes"] == 8 and again["rows_total"]["episodes"] == 16
    assert again["rows_total"]["participants"] == 1  # same simulated person, found again


def test_collect_refuses_bad_input_before_writing(tmp_path):
    db = tmp_path / "never.db"
    for bad in (
        ["--user", "robot"],
        ["--domain", "chess"],
        ["--interfaces", "0"],
        ["--user", "recorded", "--participant", "42"],
    ):
        result = CliRunner().invoke(app, ["collect", "--db", str(db), *bad])
        assert result.exit_code == 2, (bad, result.output)
        assert "orbit collect:" in result.output
    assert not db.exists()


def test_collect_with_recorded_gaze_users(tmp_path):
    cfg = CollectConfig(
        domain="nav",
        db=str(tmp_path / "rec.db"),
        interfaces=2,
        episodes_per_interface=3,
        user="recorded",
        participants=[2, 5],
    )
    summary = run_collection(cfg, progress=False)
    assert [p["participant"] for p in summary["per_interface"]] == ["x2t-P2", "x2t-P5"]
    assert summary["rows_added"]["calibration_samples"] == 2 * 4 * 20  # 20 per target with people
    with EpisodeStore(cfg.db) as store:
        ds = store.load_dataset("nav")
        assert ds.n_episodes == 6
        assert {m["user"]["participant"] for m in ds.meta} == {2, 5}
        assert len({m["participant_id"] for m in ds.meta}) == 2
