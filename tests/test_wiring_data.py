"""TrajectoryTensors' value-learning targets on a hand-built dataset, exactly.

Episode 0 succeeds on its 3rd step, episode 1 runs out of time after 4 steps, episode 2
succeeds on its only step. "neg": -1 per step and 0 on the success step; "binary": 1 on the
success step. Terminals: the success step always; a timed-out end only when
timeout_bootstraps is False (lander), never when it is True (nav, pushing: V(s_T) bootstraps).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from interface.dataset import Episode, TrajectoryDataset
from interface.orbit import make_config
from interface.orbit.data import TrajectoryTensors, merge

CD = 3


def _episode(rewards: list[float], success: bool, offset: float) -> Episode:
    n = len(rewards)
    s = offset + np.arange(n + 1, dtype=np.float32)[:, None] * np.float32([1, -1])
    return Episode(
        domain="nav",
        goal=0,
        states=s[:-1],
        next_states=s[1:],
        commands=np.full((n, CD), offset, np.float32),
        actions=np.arange(n) % 4,
        rewards=np.array(rewards, np.float32),
        success=success,
        meta={},
    )


@pytest.fixture
def data() -> TrajectoryDataset:
    return TrajectoryDataset.from_episodes(
        [
            _episode([0, 0, 1], True, 0.0),
            _episode([0, 0, 0, 0], False, 10.0),
            _episode([1], True, 20.0),
        ]
    )


def cfg(**kw):
    return make_config("nav", "orbit", "tiny", command_dim=CD, **kw)


T = torch.tensor


def test_neg_rewards_and_bootstrapped_timeouts(data):
    d = TrajectoryTensors.from_dataset(data, cfg(reward_scheme="neg", timeout_bootstraps=True))
    assert torch.equal(d.labels, T([[0.0, 0, 1, 0], [0, 0, 0, 0], [1, 0, 0, 0]]))
    assert torch.equal(d.value_rewards, T([[-1.0, -1, 0, 0], [-1, -1, -1, -1], [0, 0, 0, 0]]))
    assert torch.equal(d.terminals, T([[0.0, 0, 1, 0], [0, 0, 0, 0], [1, 0, 0, 0]]))
    assert d.lengths.tolist() == [3, 4, 1] and d.success.tolist() == [True, False, True]
    assert list(zip(d.flat_b.tolist(), d.flat_t.tolist(), strict=True)) == [
        (0, 0),
        (0, 1),
        (0, 2),
        (1, 0),
        (1, 1),
        (1, 2),
        (1, 3),
        (2, 0),
    ]
    assert torch.equal(d.next_states[1, 3], T([14.0, 6.0]))  # s_{t+1} of the timed-out step


def test_binary_rewards_and_terminal_episode_ends(data):
    d = TrajectoryTensors.from_dataset(data, cfg(reward_scheme="binary", timeout_bootstraps=False))
    assert torch.equal(d.value_rewards, T([[0.0, 0, 1, 0], [0, 0, 0, 0], [1, 0, 0, 0]]))
    assert torch.equal(d.terminals, T([[0.0, 0, 1, 0], [0, 0, 0, 1], [1, 0, 0, 0]]))


def test_the_two_switches_are_independent(data):
    d = TrajectoryTensors.from_dataset(data, cfg(reward_scheme="neg", timeout_bootstraps=False))
    assert torch.equal(d.value_rewards, T([[-1.0, -1, 0, 0], [-1, -1, -1, -1], [0, 0, 0, 0]]))
    assert torch.equal(d.terminals, T([[0.0, 0, 1, 0], [0, 0, 0, 1], [1, 0, 0, 0]]))
    d = TrajectoryTensors.from_dataset(data, cfg(reward_scheme="binary", timeout_bootstraps=True))
    assert torch.equal(d.value_rewards, T([[0.0, 0, 1, 0], [0, 0, 0, 0], [1, 0, 0, 0]]))
    assert torch.equal(d.terminals, T([[0.0, 0, 1, 0], [0, 0, 0, 0], [1, 0, 0, 0]]))
    with pytest.raises(ValueError, match="unknown reward scheme 'pos'"):
        TrajectoryTensors.from_dataset(data, cfg(reward_scheme="pos"))


def test_domain_presets_pick_the_schemes_the_paper_uses():
    nav, lander = make_config("nav"), make_config("lander")
    assert (nav.reward_scheme, nav.timeout_bootstraps) == ("neg", True)
    assert (lander.reward_scheme, lander.timeout_bootstraps) == ("binary", False)


def test_subset_and_merge_keep_the_targets_of_each_step(data):
    d = TrajectoryTensors.from_dataset(data, cfg())
    sub = d.subset(torch.tensor([2, 0]))  # cropped to the longer one, 3 steps
    assert sub.t_max == 3 and sub.lengths.tolist() == [1, 3]
    assert torch.equal(sub.value_rewards, T([[0.0, 0, 0], [-1, -1, 0]]))
    assert torch.equal(sub.terminals, T([[1.0, 0, 0], [0, 0, 1]]))
    both = merge(sub, d.subset(torch.tensor([1])))
    assert both.t_max == 4 and both.lengths.tolist() == [1, 3, 4] and both.n_steps == 8
    assert torch.equal(both.value_rewards[2], T([-1.0, -1, -1, -1]))
    assert torch.equal(both.terminals[1], T([0.0, 0, 1, 0]))
    assert torch.equal(both.states[2, :, 0], T([10.0, 11, 12, 13]))
    ws, wx, mask = d.windows(torch.tensor([1]), torch.tensor([1]), 3)
    assert mask.tolist() == [[False, True, True]]
    assert torch.equal(ws[0, 1:, 0], T([10.0, 11])) and torch.equal(wx[0, 1:, 0], T([10.0, 10]))
