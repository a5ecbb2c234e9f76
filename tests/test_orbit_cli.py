"""`orbit pretrain` from a real SQLite episode store, then `orbit evaluate --ckpt` (tiny scale)."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from server.cli import app


def test_pretrain_from_store_then_evaluate(tmp_path):
    runner = CliRunner()
    db = tmp_path / "offline.db"
    r = runner.invoke(
        app,
        [
            "collect",
            "--db",
            str(db),
            "--interfaces",
            "2",
            "--episodes-per-interface",
            "20",
            "--json",
        ],
    )
    assert r.exit_code == 0, r.output
    ckpt = tmp_path / "orbit.pt"
    r = runner.invoke(
        app,
        [
            "pretrain",
            "--db",
            str(db),
            "--domain",
            "nav",
            "--out",
            str(ckpt),
            "--scale",
            "tiny",
            "--json",
        ],
    )
    assert r.exit_code == 0, r.output
    assert ckpt.is_file() and ckpt.with_suffix(".jsonl").is_file()
    log = [json.loads(line) for line in ckpt.with_suffix(".jsonl").read_text().splitlines()]
    assert {rec["stage"] for rec in log} >= {"encoder", "values", "policy", "done"}
    r = runner.invoke(app, ["evaluate", "--ckpt", str(ckpt), "--episodes", "50", "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output)
    assert res["interface"] == "orbit" and res["per_seed"][0]["n_episodes"] == 50


def test_bad_inputs_fail_clearly(tmp_path):
    runner = CliRunner()
    bad = tmp_path / "bad.pt"
    bad.write_text("garbage")
    r = runner.invoke(app, ["evaluate", "--ckpt", str(bad)])
    assert r.exit_code == 2 and "not a readable torch checkpoint" in r.output
    r = runner.invoke(
        app,
        [
            "pretrain",
            "--db",
            str(tmp_path / "x.db"),
            "--out",
            str(tmp_path / "o.pt"),
            "--variant",
            "nonsense",
        ],
    )
    assert r.exit_code == 2 and "unknown variant" in r.output
    assert not (tmp_path / "o.pt").exists()
    r = runner.invoke(
        app,
        ["recorded", "--pretrained", str(bad), "--scale", "tiny", "--out", str(tmp_path / "rec")],
    )
    assert r.exit_code == 2 and "not a readable torch checkpoint" in r.output
    assert not (tmp_path / "rec" / "recorded.json").exists()


def test_recorded_reuses_a_pretrained_checkpoint(tmp_path):
    """`orbit recorded --pretrained` fine-tunes an earlier run's checkpoint with its own beta4."""
    import json

    from interface.orbit.experiments import run_recorded

    first = run_recorded(
        5,
        [0, 1],
        tmp_path / "a",
        scale="tiny",
        interfaces=2,
        episodes_per=5,
        online_episodes=2,
        progress=False,
    )
    assert first["pretrained_from"] is None and first["beta4"] == 1.0  # the paper's
    held = first["target_heldout_session"]
    assert held["session"] == "offline" and held["orbit_finetuned"]["n_episodes"] == 500
    ckpt = tmp_path / "a" / "pretrained.pt"
    again = run_recorded(
        5,
        [0, 1],
        tmp_path / "b",
        scale="tiny",
        interfaces=2,
        episodes_per=5,
        online_episodes=2,
        progress=False,
        pretrained=ckpt,
        beta4=0.0,
    )
    assert again["pretrained_from"] == str(ckpt) and again["beta4"] == 0.0
    assert not (tmp_path / "b" / "pretrain.jsonl").exists()  # no second pretraining
    # same checkpoint, same evaluation seed: the same pretrained score
    assert (
        again["orbit_pretrained_target"]["success_rate"]
        == first["orbit_pretrained_target"]["success_rate"]
    )
    assert json.loads((tmp_path / "b" / "recorded.json").read_text())["beta4"] == 0.0
    # the held-out "pretrained" score is the checkpoint's own (measured before fine-tuning swaps
    # weights)
    from interface.orbit import OrbitAgent
    from interface.orbit.experiments import evaluate_interface, make_user

    fresh = evaluate_interface(
        "nav",
        OrbitAgent.load(ckpt).as_interface(),
        make_user("nav", "recorded", 5, session="offline"),
        500,
        0,
    )
    assert (
        again["target_heldout_session"]["orbit_pretrained"]["success_rate"] == fresh["success_rate"]
    )
