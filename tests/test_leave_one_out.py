"""`orbit recorded --leave-one-out` at tiny scale: one table over the held-out people (JSON +
Markdown + a learning curve each), resumable, refusing a folder of another setting; the table's
checks and the calibration-did-not-carry-over mark on hand-made rows."""

from __future__ import annotations

import json
from dataclasses import asdict

import pytest
from typer.testing import CliRunner

from interface.orbit.experiments import (
    calibration_did_not_carry,
    leave_one_out_markdown,
    leave_one_out_summary,
)
from interface.orbit.guard import GuardConfig
from server.cli import app
from studies.store import EpisodeStore

TINY = [
    "recorded",
    "--leave-one-out",
    "--participants",
    "0,3,5",
    "--scale",
    "tiny",
    "--interfaces",
    "2",
    "--episodes-per",
    "4",
    "--episodes",
    "2",
    "--eval-episodes",
    "6",
    "--beta4",
    "1",
    "--guard",
    "--stream",
    "validation",
]


def test_leave_one_out_command_writes_one_table_and_resumes(tmp_path):
    out = tmp_path / "loo"
    db = f"sqlite:///{tmp_path / 'events.db'}"
    runner = CliRunner()
    r = runner.invoke(app, [*TINY, "--out", str(out), "--store", db])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "leave_one_out.json").read_text())
    assert [row["participant"] for row in res["rows"]] == [0, 3, 5]
    for row in res["rows"]:
        p = row["participant"]
        assert row["train"] == [q for q in (0, 3, 5) if q != p]  # never trained on themselves
        for sess in ("tuned_session", "other_session"):
            for k in ("directional", "pretrained", "finetuned"):
                assert 0.0 <= row[sess][k] <= 1.0
                assert row[sess][f"{k}_steps"] > 0
        assert (out / "curves" / f"P{p}.png").stat().st_size > 1000
        run = json.loads((out / f"P{p}" / "recorded.json").read_text())
        assert run["beta4"] == 1.0 and run["guard"]["config"] == asdict(GuardConfig())
        assert run["orbit_finetuned_target_eval"]["n_episodes"] == 6
        assert run["orbit_finetuned_target_eval"]["stream"] == "validation"
    s = res["settings"]
    assert s["beta4"] == 1.0 and s["guard"] == asdict(GuardConfig()) and s["scale"] == "tiny"
    md = (out / "leave_one_out.md").read_text()
    assert md.count("| P") == 3 and "beta4 = 1.0" in md and "validation stream" in md
    assert "No one ends more than 5 points below" in md
    with EpisodeStore(db) as store:  # the run's sessions are in the store (no swap at tiny scale)
        assert store.counts()["sessions"] == 3
    # a rerun with the same setting skips every finished person
    stamps = {p: (out / f"P{p}" / "recorded.json").stat().st_mtime_ns for p in (0, 3, 5)}
    r = runner.invoke(app, [*TINY, "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert stamps == {p: (out / f"P{p}" / "recorded.json").stat().st_mtime_ns for p in (0, 3, 5)}
    # another setting in the same folder is refused, nothing is mixed in
    other = [*TINY[:-5], "--beta4", "0", "--guard", "--stream", "validation", "--out", str(out)]
    r = runner.invoke(app, other)
    assert r.exit_code == 2 and "another setting" in r.output


def test_processes_holding_out_different_people_share_one_folder(tmp_path):
    """--only-participant splits the people between processes (each person is still pretrained
    on all the others); the table merges every person finished in the folder."""
    out = tmp_path / "loo"
    two = [*TINY, "--out", str(out)]
    two[two.index("--participants") + 1] = "0,3"
    runner = CliRunner()
    r = runner.invoke(app, [*two, "--only-participant", "3"])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "leave_one_out.json").read_text())
    assert [row["participant"] for row in res["rows"]] == [3]
    assert res["rows"][0]["train"] == [0]
    assert not (out / "P0").exists()
    stamp = (out / "P3" / "recorded.json").stat().st_mtime_ns
    r = runner.invoke(app, [*two, "--only-participant", "0"])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "leave_one_out.json").read_text())
    assert [row["participant"] for row in res["rows"]] == [0, 3]  # --participants' order
    assert res["rows"][0]["train"] == [3]
    assert (out / "P3" / "recorded.json").stat().st_mtime_ns == stamp  # not redone
    runs = [json.loads((out / f"P{p}" / "recorded.json").read_text()) for p in (0, 3)]
    assert res["commands"] == sorted({run["command"] for run in runs})  # each process's own
    assert all(f"`{c}`" in (out / "leave_one_out.md").read_text() for c in res["commands"])
    r = runner.invoke(app, [*two, "--only-participant", "5"])
    assert r.exit_code == 2 and "not one of --participants" in r.output


def row(p: int, tuned: tuple[float, float, float], other: tuple[float, float, float]) -> dict:
    def sess(v):
        d, pre, ft = v
        return {
            "directional": d,
            "pretrained": pre,
            "finetuned": ft,
            "directional_steps": 100.0,
            "pretrained_steps": 90.0,
            "finetuned_steps": 80.0,
            "finetuned_minus_pretrained": ft - pre,
        }

    return {
        "participant": p,
        "train": [],
        "tuned_session": sess(tuned),
        "other_session": sess(other),
        "calibration_did_not_carry": calibration_did_not_carry(tuned[0], other[0]),
        "online_first50": 0.5,
        "online_last50": 0.6,
        "guard_swaps": 0,
        "guard_frozen": False,
        "guard_swap_episodes": [],
    }


def test_the_tables_checks_and_the_calibration_mark():
    assert calibration_did_not_carry(0.25, 0.61) and calibration_did_not_carry(0.9, 0.4)
    assert not calibration_did_not_carry(0.55, 0.95)  # both usable
    assert not calibration_did_not_carry(0.3, 0.5)  # poor on both
    rows = [
        row(0, (0.9, 0.8, 0.95), (0.85, 0.8, 0.9)),
        row(5, (0.25, 0.6, 0.99), (0.61, 0.6, 0.72)),
    ]
    sm = leave_one_out_summary(rows)
    assert sm["no_one_ends_more_than_5_points_below_start"]
    assert sm["mean_finetuned_at_least_mean_directional"]
    assert sm["calibration_did_not_carry"] == [5]
    assert sm["tuned_session"]["finetuned"] == pytest.approx((0.95 + 0.99) / 2)
    rows.append(row(7, (0.8, 0.7, 0.64), (0.8, 0.7, 0.9)))  # 6 points below its start
    sm = leave_one_out_summary(rows)
    assert not sm["no_one_ends_more_than_5_points_below_start"]
    assert sm["worst_finetuned_minus_pretrained"] == pytest.approx(-0.06)
    settings = dict(
        scale="tiny",
        config_overrides=None,
        preset="tuned",
        seed=0,
        interfaces=2,
        episodes_per_interface=4,
        online_episodes=2,
        beta4=1.0,
        trust_region_form="pair_mean",
        guard=None,
        eval_episodes=6,
        stream="test",
    )
    md = leave_one_out_markdown(
        {"commands": ["x"], "settings": settings, "rows": rows, "summary": sm}
    )
    assert "| P5 ⚑ |" in md and "| P0 |" in md and "worst -6.0 points" in md
