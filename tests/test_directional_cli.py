"""`orbit evaluate --interface directional`."""

import json

from typer.testing import CliRunner

from server.cli import app


def run(*args):
    return CliRunner().invoke(app, ["evaluate", *args])


def test_evaluate_prints_json_and_is_deterministic(tmp_path):
    args = ["--domain", "nav", "--episodes", "40", "--seed", "3", "--json"]
    a, b = run(*args), run(*args, "--out", str(tmp_path / "r.json"))
    assert a.exit_code == 0, a.output
    res = json.loads(a.output)
    assert res["interface"] == "directional" and res["episodes_per_seed"] == 40
    assert 0.0 <= res["success_rate"] <= 1.0 and 1 <= res["mean_length"] <= 200
    assert res["samples_per_direction"] == 10
    assert json.loads(b.output)["success_rate"] == res["success_rate"]
    assert json.loads((tmp_path / "r.json").read_text())["mean_length"] == res["mean_length"]


def test_evaluate_several_seeds_and_recorded_user():
    r = run("--episodes", "20", "--seed", "0", "--seed", "1", "--json")
    assert r.exit_code == 0, r.output
    res = json.loads(r.output)
    assert [s["seed"] for s in res["per_seed"]] == [0, 1]
    assert res["per_seed"][0]["user"]["projection_seed"] == 0
    rec = run("--episodes", "20", "--user", "recorded", "--participant", "3", "--json")
    assert rec.exit_code == 0, rec.output
    out = json.loads(rec.output)
    assert out["samples_per_direction"] == 20 and out["per_seed"][0]["user"]["participant"] == 3


def test_evaluate_bad_input_is_a_clear_error():
    r = run("--domain", "mars", "--episodes", "5")
    assert r.exit_code == 2 and "unknown domain" in r.output
    r = run("--interface", "telepathy", "--episodes", "5")
    assert r.exit_code == 2 and "unknown --interface" in r.output
    r = run("--user", "recorded", "--participant", "11", "--episodes", "5")
    assert r.exit_code == 2 and "participant" in r.output
