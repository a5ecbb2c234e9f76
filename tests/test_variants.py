"""The variant registry (interface/orbit/variants.py): each spec builds the agent it describes,
the tables read their rows from it, and the offline subset has one rule for every command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from interface.orbit import OrbitAgent, make_config
from interface.orbit.variants import (
    TRAINED_VARIANTS,
    VARIANTS,
    default_ablation,
    get_variant,
    offline_subset,
    paper_table,
)
from server.cli import app

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", TRAINED_VARIANTS)
def test_a_spec_builds_the_networks_it_names(name):
    spec = get_variant(name)
    agent = OrbitAgent(make_config("nav", name, "tiny"))
    modules = dict(agent.named_children())
    assert ("traj_encoder" in modules) == spec.trajectory_encoder
    assert ("decoder" in modules) == spec.trajectory_encoder
    assert ("hist_encoder" in modules) == spec.history_encoder
    assert ("q" in modules and "v" in modules) == spec.has_values
    cond = agent.cfg.command_dim if spec.acts_on == "command" else agent.cfg.latent_dim
    first = next(agent.policy.parameters())
    assert first.shape[1] == agent.cfg.state_dim + cond  # pi sees (s, what it conditions on)
    for key, value in spec.config.items():
        assert getattr(agent.cfg, key) == value


def test_only_rows_that_train_make_a_config():
    assert set(TRAINED_VARIANTS) == set(VARIANTS) - {"directional", "orbit_greedy", "orbit_sampled"}
    for name in ("directional", "orbit_greedy", "nonsense"):
        with pytest.raises(ValueError, match="unknown variant"):
            make_config("nav", name, "tiny")


def test_the_tables_read_the_registry():
    nav = paper_table("nav")
    assert list(nav)[:5] == ["directional", "bc", "filtered_bc", "vanilla_iql", "orbit"]
    assert nav["orbit"] == (95.2, 1.0, 66, 2) and nav["no_pretraining"] == (17.9, 0.3, 176, 1)
    assert "orbit_greedy" not in nav and len(nav) == 13
    assert paper_table("lander") == {"directional": (66.9, 1.8), "orbit": (85.5, 1.1)}
    assert paper_table("pushing") == {"directional": (57.9, 4.8), "orbit": (73.0,)}
    assert default_ablation("lander") == ["directional", "orbit", "orbit_sampled"]
    nav_rows = default_ablation("nav")
    assert "orbit_sampled" not in nav_rows and set(nav_rows) | {"orbit_sampled"} == set(VARIANTS)
    assert VARIANTS["orbit"].row == "**ORBIT (Ours)**"
    assert [v.question for v in VARIANTS.values() if v.question][:3] == ["Q1", "Q2", "Q3"]


class _Data:
    """Just enough of a TrajectoryDataset for the subset rule."""

    def __init__(self, n: int):
        self.n_episodes = n
        self.kept: list[int] | None = None

    def subset(self, idx):
        out = _Data(len(idx))
        out.kept = [int(i) for i in idx]
        return out


def test_the_offline_subset_is_seeded_random_and_keeps_episode_order():
    spec = get_variant("offline_100")
    a, b, c = (offline_subset(_Data(1000), spec, seed) for seed in (0, 0, 1))
    assert a.n_episodes == 100 and a.kept == b.kept and a.kept != c.kept
    assert a.kept == sorted(a.kept) and len(set(a.kept)) == 100
    want = np.sort(np.random.default_rng(0).choice(1000, 100, replace=False))
    assert a.kept == want.tolist()  # the rule `orbit ablate` has always used
    small = _Data(60)
    assert offline_subset(small, spec, 0) is small  # fewer episodes than asked: all of them
    full = _Data(1000)
    assert offline_subset(full, get_variant("orbit"), 0) is full


def test_orbit_pretrain_takes_the_same_offline_subset(tmp_path):
    """`orbit pretrain --variant offline_100` trains on the seeded subset `orbit ablate` uses."""
    from studies.store import EpisodeStore

    runner = CliRunner()
    db = tmp_path / "offline.db"
    r = runner.invoke(
        app, ["collect", "--db", str(db), "--interfaces", "2", "--episodes-per-interface", "60"]
    )
    assert r.exit_code == 0, r.output
    with EpisodeStore(db) as store:
        data = store.load_dataset("nav")
    assert data.n_episodes == 120
    spec = get_variant("offline_100")
    first_100 = data.subset(range(100))  # what `orbit pretrain` took before the one rule
    steps = []
    for seed in (0, 1):
        ckpt = tmp_path / f"s{seed}.pt"
        args = ["pretrain", "--db", str(db), "--out", str(ckpt), "--variant", "offline_100"]
        args += ["--scale", "tiny", "--seed", str(seed), "--json"]
        r = runner.invoke(app, args)
        assert r.exit_code == 0, r.output
        assert json.loads(r.output)["episodes"] == 100
        meta = torch.load(ckpt, weights_only=True)["meta"]
        want = offline_subset(data, spec, seed)
        assert meta["n_steps"] == want.n_steps
        assert meta["dataset_success_rate"] == pytest.approx(float(want.success.mean()))
        steps.append(meta["n_steps"])
    assert steps[0] != steps[1] and first_100.n_steps not in steps


@pytest.mark.parametrize("path", sorted(REPO.glob("results/*/ckpt/*.pt")), ids=lambda p: p.name)
def test_checkpoints_in_results_still_load_and_act(path):
    agent = OrbitAgent.load(path)
    spec = get_variant(agent.cfg.variant)
    assert spec.trains and ("hist_encoder" in dict(agent.named_children())) == spec.history_encoder
    iface = agent.as_interface()
    iface.reset(2)
    a = iface.act(np.zeros((2, agent.cfg.state_dim)), np.zeros((2, agent.cfg.command_dim)))
    assert a.shape == (2,) and a.dtype == np.int64
