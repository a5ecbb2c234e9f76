"""OrbitAgent's checkpoint checks and OrbitInterface.act's sliding window, by hand.

Checkpoints: a wrong format version, a state dict with a missing or an unexpected tensor,
and a state dict whose shapes belong to another config are all refused with a message that
says what is wrong. act: the window the policy is conditioned on, step by step, for two
parallel episodes and across a reset, against the product of Gaussian factors computed here
over the last W (s, x) pairs kept in a plain list. Untrained tiny networks: fast.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from interface.orbit import CheckpointError, OrbitAgent, make_config
from interface.orbit.agent import CHECKPOINT_VERSION


@pytest.fixture(scope="module")
def agent() -> OrbitAgent:
    torch.manual_seed(0)
    return OrbitAgent(make_config("nav", "orbit", "tiny", history_window=3, command_dim=5)).eval()


# ------------------------------------------------------------------------- checkpoints
def test_checkpoint_with_another_format_version_is_refused(agent, tmp_path):
    ck = agent.checkpoint()
    ck["format_version"] = 99
    with pytest.raises(CheckpointError, match="format version 99 is not supported"):
        OrbitAgent.from_checkpoint(ck, source="v99.pt")
    del ck["format_version"]
    with pytest.raises(CheckpointError, match="format version None is not supported"):
        OrbitAgent.from_checkpoint(ck)
    ck["format_version"] = CHECKPOINT_VERSION
    path = tmp_path / "ok.pt"
    torch.save(ck, path)
    back = OrbitAgent.load(path)  # the same dict with the right version loads
    assert all(torch.equal(v, agent.state_dict()[k]) for k, v in back.state_dict().items())


@pytest.mark.parametrize("change", ["missing", "unexpected", "other config"])
def test_state_dict_that_does_not_match_its_config_is_refused(agent, tmp_path, change):
    ck = agent.checkpoint()
    sd = ck["state_dict"]
    if change == "missing":
        del sd["policy.net.0.weight"]
        what = "Missing key.*policy.net.0.weight"
    elif change == "unexpected":
        sd["decoder.extra.weight"] = torch.zeros(2)
        what = "Unexpected key.*decoder.extra.weight"
    else:  # the weights of a wider policy under this config
        wide = OrbitAgent(
            make_config("nav", "orbit", "tiny", history_window=3, command_dim=5, policy_hidden=80)
        )
        ck["state_dict"] = wide.checkpoint()["state_dict"]
        what = "size mismatch for policy"
    path = tmp_path / "bad.pt"
    torch.save(ck, path)
    with pytest.raises(CheckpointError, match="bad.pt: checkpoint does not match its config"):
        OrbitAgent.load(path)
    with pytest.raises(CheckpointError, match=what):
        OrbitAgent.load(path)


# ------------------------------------------------------------------------- act's window
def by_hand_logits(agent: OrbitAgent, window: list[tuple[np.ndarray, np.ndarray]]) -> torch.Tensor:
    """Policy logits for the newest step of `window` (the last <= W pairs, oldest first):
    posterior precision = sum_i 1/std_i^2, mean = sum_i mu_i/std_i^2 / precision."""
    with torch.no_grad():
        prec, num = 0.0, 0.0
        for s, x in window:
            mu, std = agent.hist_encoder.factors(torch.as_tensor(s)[None], torch.as_tensor(x)[None])
            prec = prec + 1.0 / std[0] ** 2
            num = num + mu[0] / std[0] ** 2
        s_now = torch.as_tensor(window[-1][0])[None]
        return agent.policy(s_now, (num / prec)[None])[0]


def test_act_conditions_on_the_last_w_steps_of_each_episode(agent):
    W = agent.cfg.history_window
    iface = agent.as_interface(seed=0)
    seen: list[torch.Tensor] = []
    hook = agent.policy.register_forward_hook(lambda m, i, out: seen.append(out.detach()))
    rng = np.random.default_rng(5)
    try:
        iface.reset(2)
        kept: list[list] = [[], []]
        for step in range(2 * W + 1):
            if step == W + 1:  # both episodes end, new ones start: the windows start empty
                iface.reset(2)
                kept = [[], []]
            s = rng.normal(size=(2, 2)).astype(np.float32)
            x = rng.normal(size=(2, 5)).astype(np.float32)
            for e in range(2):
                kept[e] = (kept[e] + [(s[e], x[e])])[-W:]
            acts = iface.act(s, x)
            assert acts.shape == (2,) and acts.dtype == np.int64
            assert len(seen) == 1, "act runs the policy once for the batch"
            got = seen.pop()
            for e in range(2):
                want = by_hand_logits(agent, kept[e])
                assert torch.allclose(got[e], want, atol=1e-5, rtol=1e-5), (step, e)
            seen.clear()  # by_hand_logits' own policy calls
    finally:
        hook.remove()


def test_act_samples_from_the_policy_and_is_reproducible(agent):
    """Same seed, same actions; the action frequencies follow softmax(logits)."""
    rng = np.random.default_rng(6)
    s = rng.normal(size=(1, 2)).astype(np.float32)
    x = rng.normal(size=(1, 5)).astype(np.float32)
    a1, a2 = agent.as_interface(seed=3), agent.as_interface(seed=3)
    a1.reset(4000)
    a2.reset(4000)
    s4, x4 = np.repeat(s, 4000, 0), np.repeat(x, 4000, 0)
    acts = a1.act(s4, x4)
    assert np.array_equal(acts, a2.act(s4, x4))
    p = torch.softmax(by_hand_logits(agent, [(s[0], x[0])]), -1).numpy()
    freq = np.bincount(acts, minlength=4) / len(acts)
    # 4000 draws: each frequency within 5 standard errors of its probability
    assert np.all(np.abs(freq - p) <= 5 * np.sqrt(p * (1 - p) / len(acts)) + 1e-9), (freq, p)
