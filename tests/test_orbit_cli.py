"""`orbit pretrain` from a real SQLite episode store, then `orbit evaluate --ckpt` (tiny scale)."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from server.cli import app


def test_pretrain_from_store_then_evaluate(tmp_path):
    runner = CliRunner()
    db = tmp_path / "offline.db"
    r = runner.invoke(app, ["collect", "--db", str(db), "--interfaces", "2",
                            "--episodes-per-interface", "20", "--json"])
    assert r.exit_code == 0, r.output
    ckpt = tmp_path / "orbit.pt"
    r = runner.invoke(app, ["pretrain", "--db", str(db), "--domain", "nav", "--out", str(ckpt),
                            "--scale", "tiny", "--json"])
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
    r = runner.invoke(app, ["pretrain", "--db", str(tmp_path / "x.db"), "--out", str(tmp_path / "o.pt"),
                            "--variant", "nonsense"])
    assert r.exit_code == 2 and "unknown variant" in r.output
    assert not (tmp_path / "o.pt").exists()
