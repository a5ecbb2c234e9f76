"""The two Table I diagnostics (scripts/advantage_quality.py, scripts/policy_stage_variance.py)
on a tiny sweep folder: the AUC against hand-counted pairs, the re-collected offline data is
the data the cells trained on, and retraining the policy stage leaves stages 1-2 untouched."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from interface.orbit.agent import OrbitAgent
from interface.orbit.data import TrajectoryTensors
from interface.orbit.experiments import run_ablation, sweep_offline_data

REPO = Path(__file__).resolve().parents[1]


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, REPO / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sweep")
    torch.set_num_threads(1)
    run_ablation(
        "nav",
        "tiny",
        [0],
        out,
        ["orbit", "partial_traj_embedding"],
        episodes=4,
        progress=False,
        offline_episodes=3,
    )
    return out


def test_auc_counts_pairs_by_hand():
    aq = load_script("advantage_quality")
    scores = np.array([0.9, 0.1, 0.5, 0.5, 0.3])
    positive = np.array([True, False, True, False, False])
    # positive scores 0.9, 0.5 against negatives 0.1, 0.5, 0.3: 0.9 wins 3; 0.5 wins 2, ties 1
    assert aq.auc(scores, positive) == pytest.approx((3 + 2 + 0.5) / 6)
    assert aq.auc(-scores, positive) == pytest.approx(1 - (3 + 2 + 0.5) / 6)
    assert np.isnan(aq.auc(scores, np.ones(5, bool)))


def test_task_oracle_points_along_the_shortest_path():
    aq = load_script("advantage_quality")
    goals = np.array([0, 0])  # the top-right room's goal, at (0.5, 0.5)
    in_goal_room = np.array([[0.2, 0.5], [0.5, 0.2]])  # left of it / below it, same room
    assert aq.task_oracle(in_goal_room, goals, 4).argmax(1).tolist() == [0, 1]  # right, up
    below_door = np.array([[0.3, -0.4]])  # bottom-right room, under the door at (0.3, 0)
    assert aq.task_oracle(below_door, np.array([0]), 4).argmax(1).tolist() == [1]  # up
    left_of_door = np.array([[-0.5, -0.05]])  # bottom-left room, left of its door to the right
    assert aq.task_oracle(left_of_door, np.array([3]), 4).argmax(1).tolist() == [0]  # right


def test_the_scored_advantages_are_the_ones_pretraining_weighted_with(sweep: Path):
    aq = load_script("advantage_quality")
    from interface.orbit.losses import awr_weights
    from interface.orbit.pretrain import advantage_weights, value_conditioning

    settings = json.loads((sweep / "settings.json").read_text())
    for name in ("orbit", "partial_traj_embedding"):
        agent = OrbitAgent.load(sweep / "ckpt" / f"{name}_seed0.pt")
        tens = TrajectoryTensors.from_dataset(sweep_offline_data(settings, 0), agent.cfg)
        adv, q = aq.step_values(agent, tens)
        cfg = agent.cfg
        expected = advantage_weights(agent, tens, value_conditioning(agent, tens, cfg), cfg)
        got = awr_weights(adv, cfg.beta2, cfg.awr_clip, cfg.beta2_convention)
        assert torch.allclose(got, expected) and q.shape == (tens.n_steps, cfg.n_actions)


def test_the_diagnostics_refuse_data_the_checkpoint_did_not_see(sweep: Path):
    from interface.orbit.experiments import check_trained_on

    settings = json.loads((sweep / "settings.json").read_text())
    data = sweep_offline_data(settings, 0)
    agent = OrbitAgent.load(sweep / "ckpt" / "orbit_seed0.pt")
    check_trained_on(agent, data)
    with pytest.raises(ValueError, match="trained on"):
        check_trained_on(agent, data.subset(np.arange(data.n_episodes - 1)))


def test_advantage_quality_reads_the_data_the_cells_trained_on(sweep: Path, tmp_path: Path):
    settings = json.loads((sweep / "settings.json").read_text())
    data = sweep_offline_data(settings, 0)
    orbit = OrbitAgent.load(sweep / "ckpt" / "orbit_seed0.pt")
    assert orbit.meta["n_steps"] == data.n_steps and orbit.meta["n_episodes"] == data.n_episodes
    aq = load_script("advantage_quality")
    out = tmp_path / "seed0.json"
    x, y = data.states[0, 0]
    assert aq.main([str(sweep), "--seed", "0", f"--spot={x},{y}", "--out", str(out)]) == 0
    rows = {r["variant"]: r for r in json.loads(out.read_text())["rows"]}
    assert rows["orbit"]["values_on"] == "trajectory"
    assert rows["partial_traj_embedding"]["values_on"] == "prefix"
    for r in rows.values():
        assert r["steps"] == data.n_steps
        assert 0 <= r["auc"] <= 1 and 0 < r["ess"] <= 1
        assert -1 <= r["weighted_alignment"] <= 1
        assert 0 <= r["goal_probe_full_embedding"] <= 1
        assert 0 <= r["ppo_user_agrees_with_oracle"] <= 1  # the tiny sweep's user is PPO
        # the outcome split counts the steps of the failed episodes, as the data records them
        failed_steps = data.lengths[~data.success].sum() / data.lengths.sum()
        assert r["data_failed_episodes"] == pytest.approx(failed_steps, abs=1e-4)
        assert 0 <= r["weight_on_failed_episodes"] <= 1
        assert (r["weight_on_failed_episodes"] == 0) == (failed_steps == 0)
        spot = r["spot"]
        assert spot["steps"] >= 1  # at least the first logged step itself
        for key in ("oracle_action_share", "logged_action_share", "awr_weighted_action_share"):
            assert sum(spot[key]) == pytest.approx(1, abs=2e-3)
    assert aq.main([str(sweep), "--summarize", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    cells = {v: json.loads((sweep / "cells" / f"{v}_seed0.json").read_text()) for v in rows}
    assert {r["variant"]: r["test_success"] for r in summary["rows"]} == {
        v: c["success_rate"] for v, c in cells.items()
    }
    assert "| orbit | 0 |" in (tmp_path / "summary.md").read_text()


def test_policy_retraining_keeps_stages_one_and_two(sweep: Path):
    ps = load_script("policy_stage_variance")
    ckpt = sweep / "ckpt" / "orbit_seed0.pt"
    before = OrbitAgent.load(ckpt)
    settings = json.loads((sweep / "settings.json").read_text())
    tens = TrajectoryTensors.from_dataset(sweep_offline_data(settings, 0), before.cfg)
    after = ps.retrain_policy(OrbitAgent.load(ckpt), tens, policy_seed=7)
    sd0, sd1 = before.state_dict(), after.state_dict()
    kept = [k for k in sd0 if k.split(".")[0] in ("traj_encoder", "decoder", "q", "q_target", "v")]
    assert kept and all(torch.equal(sd0[k], sd1[k]) for k in kept)
    retrained = [k for k in sd0 if k.split(".")[0] in ("policy", "hist_encoder")]
    assert any(not torch.equal(sd0[k], sd1[k]) for k in retrained)
    again = ps.retrain_policy(OrbitAgent.load(ckpt), tens, policy_seed=7)
    assert all(torch.equal(again.state_dict()[k], sd1[k]) for k in retrained)  # seeded
    # zero steps: pi and e_eta are a fresh seeded initialisation, not the checkpoint's
    from interface.orbit.networks import HistoryEncoder, Policy, value_cond_dim

    untrained = ps.retrain_policy(OrbitAgent.load(ckpt), tens, policy_seed=7, steps=0)
    torch.manual_seed(7)
    fresh_pi, fresh_eta = Policy(before.cfg, value_cond_dim(before.cfg)), HistoryEncoder(before.cfg)
    for mine, fresh in ((untrained.policy, fresh_pi), (untrained.hist_encoder, fresh_eta)):
        theirs = fresh.state_dict()
        assert mine.state_dict().keys() == theirs.keys()
        for k, v in mine.state_dict().items():
            assert torch.equal(v, theirs[k]), k
    assert not torch.equal(untrained.policy.net[0].weight, before.policy.net[0].weight)
    # another batch scheme for stage 3 only: same seed, other minibatches, other policy
    other = ps.retrain_policy(
        OrbitAgent.load(ckpt), tens, policy_seed=7, policy_batch_trajectories=4
    )
    assert all(torch.equal(other.state_dict()[k], sd0[k]) for k in kept)
    assert any(not torch.equal(other.state_dict()[k], sd1[k]) for k in retrained)


def test_policy_stage_variance_writes_a_row_per_policy(sweep: Path, tmp_path: Path):
    ps = load_script("policy_stage_variance")
    out = tmp_path / "ps.json"
    argv = [str(sweep), "--seed", "0", "--policy-seeds", "3", "--episodes", "4", "--out", str(out)]
    assert ps.main(argv) == 0
    result = json.loads(out.read_text())
    assert result["stream"] == "validation"
    assert [r["policy_seed"] for r in result["rows"]] == ["checkpoint", 3]
    assert all(0 <= r["success_rate"] <= 1 for r in result["rows"])
