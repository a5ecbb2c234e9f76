"""The committed Lunar Lander PPO user: the default lander user, deterministic under a seed, a
real trained policy; and a stopped run's checkpoint made into a result (`orbit user finish`)."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from interface.users import default_user, make_user
from interface.users.ppo import PPOPolicy, load_policy
from interface.users.ppo_train import evaluate_policy_success
from server.cli import app


def test_the_lander_default_user_is_the_committed_ppo_user():
    assert default_user("lander") == "ppo"
    user = make_user("lander")
    assert user.describe()["intent"] == "ppo"
    assert user.intent.policy.meta["domain"] == "lander"
    assert default_user("pushing") == "scripted"  # the paper has no PPO pusher


def test_lander_ppo_commands_are_deterministic_under_a_seed_and_sampled():
    rng = np.random.default_rng(0)
    states = np.zeros((5, 8), np.float32)
    states[:, 0] = rng.uniform(-0.5, 0.5, 5)
    states[:, 1] = 1.4  # where the lander starts: high above the ground

    def commands(seed: int) -> np.ndarray:
        user = make_user("lander", "ppo", 0)
        user.reset(np.arange(5), np.random.default_rng(seed))
        return np.stack([user.command(states) for _ in range(8)])

    assert np.array_equal(commands(3), commands(3))
    assert not np.array_equal(commands(3), commands(4))


def test_the_committed_lander_user_lands_in_its_goal_zone():
    """Its recorded direct evaluation is the paper's kind of user, not an untrained policy (which
    lands in the goal zone in 0 of the first 8192 training steps' episodes), and a small fresh
    sample agrees with it."""
    pol = load_policy("lander")
    recorded = pol.meta["direct_eval"]
    assert recorded["episodes"] == 1000 and recorded["success_rate"] >= 0.5
    first = evaluate_policy_success("lander", pol, 32, seed=123)
    assert first == evaluate_policy_success("lander", pol, 32, seed=123)
    assert first["success_rate"] >= recorded["success_rate"] - 0.3


def test_orbit_user_finish_turns_a_checkpoint_into_the_run_result(tmp_path):
    run = tmp_path / "run"
    args = ["user", "train", "--domain", "nav", "--timesteps", "4096", "--out", str(run)]
    log = tmp_path / "progress.log"
    r = CliRunner().invoke(app, [*args, "--checkpoint-every", "1", "--log", str(log)])
    assert r.exit_code == 0, r.output
    ckpts = sorted((run / "checkpoints").glob("nav_*.npz"))
    assert [c.name for c in ckpts] == ["nav_2048.npz", "nav_4096.npz"]
    assert log.read_text().split()[0] == "2048"
    out = tmp_path / "finished"
    ckpt = run / "checkpoints" / "nav_2048.npz"
    args = ["user", "finish", "--checkpoint", str(ckpt), "--out", str(out), "--episodes", "16"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    pol = PPOPolicy.load(out / "nav.npz")
    assert pol.meta["timesteps"] == 2048 and pol.meta["stopped_at"]["checkpoint"] == ckpt.name
    assert pol.meta["direct_eval"]["episodes"] == 16
    assert [c["timesteps"] for c in json.loads((out / "curve.json").read_text())] == [2048]
    saved = PPOPolicy.load(ckpt)
    obs = np.random.default_rng(0).uniform(-0.6, 0.6, (4, 6))
    assert np.array_equal(pol.head(obs), saved.head(obs))
    r = CliRunner().invoke(
        app, ["user", "finish", "--checkpoint", str(tmp_path / "no.npz"), "--out", str(out)]
    )
    assert r.exit_code == 2
