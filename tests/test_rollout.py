"""Batched rollouts into Episodes, and evaluation."""

import numpy as np
import pytest

from interface.dataset import TrajectoryDataset
from interface.directional import DirectionalInterface
from interface.rollout import evaluate, rollout
from interface.users import CommandModelConfig, SimulatedUser


class RandomInterface:
    kind, version = "random", "0"

    def __init__(self, n_actions, seed):
        self.n_actions, self.rng = n_actions, np.random.default_rng(seed)

    def reset(self, n):
        pass

    def act(self, states, commands):
        return self.rng.integers(0, self.n_actions, size=len(states))


def directional(seed=0, **cfg):
    user = SimulatedUser("nav", CommandModelConfig(projection_seed=seed, **cfg))
    return DirectionalInterface.calibrate("nav", user, np.random.default_rng(seed), 10), user


def test_rollout_episodes_are_consistent():
    iface, user = directional()
    eps = rollout("nav", iface, user, 40, np.random.default_rng(0), meta={"seed": 0})
    assert len(eps) == 40
    for e in eps:
        assert 1 <= e.length <= 200
        assert np.array_equal(e.states[1:], e.next_states[:-1])
        assert e.commands.shape == (e.length, 128) and e.commands.dtype == np.float32
        assert e.actions.dtype == np.int64 and set(np.unique(e.actions)) <= {0, 1, 2, 3}
        if e.success:
            assert e.rewards[-1] == 1.0 and e.rewards[:-1].sum() == 0
        else:
            assert e.length == 200 and e.rewards.sum() == 0
        assert e.meta["interface_kind"] == "directional" and e.meta["seed"] == 0
        assert e.meta["user"]["kind"] == "simulated"
    ds = TrajectoryDataset.from_episodes(eps)
    assert ds.n_episodes == 40 and ds.n_steps == sum(e.length for e in eps)


def test_rollout_is_deterministic_and_respects_goals():
    outs = []
    for _ in range(2):
        iface, user = directional(1)
        outs.append(
            rollout("nav", iface, user, 30, np.random.default_rng(4), goals=np.arange(30) % 4)
        )
    for a, b in zip(*outs, strict=True):
        assert np.array_equal(a.states, b.states) and np.array_equal(a.commands, b.commands)
        assert np.array_equal(a.actions, b.actions)
    assert [e.goal for e in outs[0]] == [i % 4 for i in range(30)]
    iface, user = directional(1)
    by_seed = rollout("nav", iface, user, 5, 11)
    iface, user = directional(1)
    by_rng = rollout("nav", iface, user, 5, np.random.default_rng(11))
    assert by_seed[0].meta["seed"] == 11 and by_rng[0].meta["seed"] is None
    assert all(np.array_equal(a.actions, b.actions) for a, b in zip(by_seed, by_rng, strict=True))


def test_directional_beats_random_and_clean_commands_beat_noisy():
    rng = np.random.default_rng
    noisy = evaluate("nav", *directional(0), 200, rng(0))
    clean = evaluate("nav", *directional(0, sigma=0.0, lag_prob=0.0), 200, rng(0))
    rand = evaluate("nav", RandomInterface(4, 0), directional(0)[1], 200, rng(0))
    assert rand["success_rate"] < noisy["success_rate"] < clean["success_rate"]
    assert clean["success_rate"] == 1.0
    assert set(noisy) >= {"success_rate", "mean_length", "n_episodes"}


def test_rollout_chunks_and_bad_arguments():
    iface, user = directional()
    assert len(rollout("nav", iface, user, 25, np.random.default_rng(0), batch=10)) == 25
    with pytest.raises(ValueError):
        rollout("nav", iface, user, 0, np.random.default_rng(0))
    with pytest.raises(ValueError):
        rollout("nav", iface, user, 3, np.random.default_rng(0), goals=[0, 1])
