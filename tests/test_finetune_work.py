"""Fine-tuning does less work per update without changing what it computes: the trust region's
cached frozen posteriors, and policy steps drawn by trajectory (prefix-sum e_eta windows)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from interface.orbit import FineTuner, make_config, pretrain
from interface.orbit import losses as L
from interface.orbit.experiments import collect_offline, make_user
from interface.orbit.pretrain import prefix_policy_loss


@pytest.fixture(scope="module")
def nav_data():
    user = make_user("nav", "scripted", 0)
    return collect_offline("nav", [user], n_interfaces=2, episodes_per=30, seed=0)


@pytest.fixture(scope="module")
def tiny_agent(nav_data):
    return pretrain(nav_data, make_config("nav", "orbit", "tiny"), seed=0, progress=False)


def test_cached_frozen_posteriors_equal_a_frozen_pass_on_the_batch(tiny_agent, nav_data):
    cfg = dataclasses.replace(tiny_agent.cfg, beta4=1.0)
    ft = FineTuner(tiny_agent, nav_data, config=cfg, seed=0)
    ft.update(nav_data.episode(0), n_steps=2, m_steps=0)  # the cache fills as batches draw
    # move the live encoder: the cache must hold e_phi_bar, not e_phi
    ft.update(nav_data.episode(1), n_steps=3, m_steps=0)
    for _ in range(3):
        batch, off = ft._batch(cfg.encoder_batch)
        k = len(off)
        mu_c, std_c = ft._frozen_posteriors(off, batch.t_max)
        with torch.no_grad():
            mu_d, std_d, _ = ft.frozen_encoder(
                batch.states[:k], batch.commands[:k], batch.labels[:k]
            )
        valid = torch.arange(batch.t_max)[None, :] < batch.lengths[:k, None]
        assert mu_c.shape == mu_d.shape
        assert torch.allclose(mu_c[valid], mu_d[valid], atol=1e-5)
        assert torch.allclose(std_c[valid], std_d[valid], atol=1e-5)
        # and so the trust-region term is the one a per-step frozen pass gives
        with torch.no_grad():
            ft.agent.traj_encoder.eval()
            mu, std, _ = ft.agent.traj_encoder(
                batch.states[:k], batch.commands[:k], batch.labels[:k]
            )
        tr_cached = L.trust_region_loss(mu_c, std_c, mu, std, valid)
        tr_direct = L.trust_region_loss(mu_d, std_d, mu, std, valid)
        assert tr_cached.item() == pytest.approx(tr_direct.item(), rel=1e-4, abs=1e-7)
        assert tr_direct.item() > 0  # the live encoder has moved
    assert bool(ft._frozen_cache["done"].any())


def test_cached_frozen_posteriors_pad_past_the_offline_length(tiny_agent, nav_data):
    ft = FineTuner(tiny_agent, nav_data, config=dataclasses.replace(tiny_agent.cfg, beta4=1.0))
    off = torch.tensor([0, 1])
    T = ft.offline.t_max + 7  # an online episode longer than every offline one
    mu, std = ft._frozen_posteriors(off, T)
    assert mu.shape == (2, T, tiny_agent.cfg.latent_dim)
    assert torch.all(mu[:, -7:] == 0) and torch.all(std[:, -7:] == 1)


def test_policy_steps_by_trajectory_draw_half_offline_and_match_windows(
    tiny_agent, nav_data, monkeypatch
):
    import interface.orbit.finetune as F

    cfg = dataclasses.replace(tiny_agent.cfg, policy_batch_trajectories=8, policy_dropout=0.0)
    ft = FineTuner(tiny_agent, nav_data, config=cfg, seed=0)
    for i in range(3):
        ft.update(nav_data.episode(i), n_steps=1, m_steps=2)  # runs end to end
    pool, k = ft._policy_pool()
    weights = torch.rand(pool.n_steps, generator=torch.Generator().manual_seed(0)) + 0.5
    drawn = []

    def recording(agent, data, traj, row, t, w, c):
        drawn.append((traj[row], t))
        return prefix_policy_loss(agent, data, traj, row, t, w, c)

    monkeypatch.setattr(F, "prefix_policy_loss", recording)
    ft.agent.eval()  # no dropout anywhere: the two losses must agree
    loss, _ = ft._policy_loss_by_trajectory(pool, k, weights)
    b, t = drawn[0]
    assert len(b) == cfg.batch_size
    assert int((b < k).sum()) == cfg.batch_size // 2  # half the steps from offline trajectories
    assert bool((t < pool.lengths[b]).all())  # real steps only
    # the same (b, t) steps through the explicit-window loss give the same loss
    want, _ = F.policy_step_loss(ft.agent, pool, b, t, weights[pool.flat_index[b, t]], cfg)
    assert loss.item() == pytest.approx(want.item(), rel=1e-4)
