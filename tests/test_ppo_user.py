"""The paper's PPO simulated user: committed policies load, act deterministically, and train."""

from __future__ import annotations

import numpy as np
import pytest

from interface.users.ppo import PAPER_PPO, POLICY_DIR, PPOIntent, PPOPolicy, load_policy
from interface.users.simulated import make_simulated_user


@pytest.mark.parametrize("domain", sorted(PAPER_PPO))
def test_committed_policy_loads_from_the_package(domain):
    assert (POLICY_DIR / f"{domain}.npz").is_file(), "every domain with PPO settings ships a user"
    pol = load_policy(domain)
    assert pol.meta["domain"] == domain and pol.meta["net_arch"] == [32, 32]
    assert pol.meta["ent_coef"] == 0.01
    hidden = [w.shape[0] for w, _ in pol.layers[:-1]]
    assert hidden == [32, 32]


def test_ppo_user_commands_are_deterministic_under_a_seed_and_sampled():
    def commands(seed: int) -> np.ndarray:
        user = make_simulated_user("nav", "ppo", projection_seed=0)
        user.reset(np.array([0, 1, 2, 3]), np.random.default_rng(seed))
        states = np.array([[0.3, 0.3], [-0.3, 0.3], [-0.3, -0.3], [0.3, -0.3]], np.float32)
        return np.stack([user.command(states) for _ in range(5)])

    assert np.array_equal(commands(7), commands(7))
    assert not np.array_equal(commands(7), commands(8))
    user = make_simulated_user("nav", "ppo")
    assert user.describe()["intent"] == "ppo"


def test_sampled_actions_follow_the_gaussian_policy():
    """The intent is a sample of N(mean, std) clipped to [-1, 1], not the mean."""
    w = {"w0": np.zeros((2, 6)), "b0": np.array([0.2, -0.1]), "log_std": np.log([0.1, 0.1])}
    pol = PPOPolicy(w, "gaussian")
    intent = PPOIntent("nav", pol)
    rng = np.random.default_rng(0)
    v = intent.velocity(np.zeros((20_000, 2)), np.zeros(20_000, np.int64), rng)
    assert v.mean(0) == pytest.approx([0.2, -0.1], abs=0.005)
    assert v.std(0) == pytest.approx([0.1, 0.1], rel=0.03)


def test_categorical_sampling_matches_the_softmax():
    w = {"w0": np.zeros((3, 6)), "b0": np.log([0.2, 0.3, 0.5])}
    pol = PPOPolicy(w, "categorical")
    a = pol.sample(np.zeros((30_000, 6)), np.random.default_rng(1))
    assert np.bincount(a, minlength=3) / len(a) == pytest.approx([0.2, 0.3, 0.5], abs=0.01)


def test_training_pipeline_writes_a_loadable_policy(tmp_path):
    """A few thousand steps through SB3 with the paper's settings: files, curve, extraction."""
    from interface.users.ppo_train import train_ppo_user

    meta = train_ppo_user("nav", 4096, 0, tmp_path, progress=False)
    pol = PPOPolicy.load(tmp_path / "nav.npz")
    assert meta["timesteps"] == 4096 and (tmp_path / "curve.png").is_file()
    assert 0.0 <= pol.meta["direct_eval"]["success_rate"] <= 1.0
    assert pol.kind == "gaussian"


@pytest.mark.parametrize("domain", sorted(PAPER_PPO))
def test_numpy_actor_equals_sb3s_distribution(domain):
    import torch
    from stable_baselines3 import PPO

    from interface.users.ppo_train import INTENT_ENVS

    env = INTENT_ENVS[domain](2, seed=0)
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=8,
        batch_size=8,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [32, 32], "activation_fn": torch.nn.ReLU},
    )
    pol = PPOPolicy.from_sb3(model)
    obs = np.random.default_rng(0).uniform(-0.6, 0.6, (5, env.observation_space.shape[0]))
    with torch.no_grad():
        dist = model.policy.get_distribution(torch.as_tensor(obs, dtype=torch.float32))
    if pol.kind == "gaussian":
        ref = dist.distribution.mean.numpy()
        assert np.exp(pol.log_std) == pytest.approx(dist.distribution.stddev[0].numpy(), rel=1e-5)
    else:
        ref = dist.distribution.logits.numpy()
        ref = ref - ref.max(1, keepdims=True)
    got = pol.head(obs)
    if pol.kind == "categorical":
        got = got - got.max(1, keepdims=True)
    assert got == pytest.approx(ref, abs=1e-5)
