"""The trust region of Alg. 1 line 10 (Eqn. 7) against hand-computed KLs, in both forms, and the
FineTuner's use of it (against the frozen pretrained encoder, with the configured form)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from interface.dataset import TrajectoryDataset
from interface.directional import DirectionalInterface
from interface.orbit import losses as L
from interface.orbit.agent import OrbitAgent
from interface.orbit.config import make_config
from interface.orbit.finetune import FineTuner
from interface.rollout import rollout
from interface.users.command_model import CommandModelConfig
from interface.users.simulated import SimulatedUser


def kl_1d(m_p: float, s_p: float, m_q: float, s_q: float) -> float:
    """KL(N(m_p, s_p^2) || N(m_q, s_q^2)), the textbook formula."""
    return math.log(s_q / s_p) + (s_p**2 + (m_p - m_q) ** 2) / (2 * s_q**2) - 0.5


# two steps of one trajectory, 2 latent dims; the second step is padding (must not count)
MU_BAR = [[[0.0, 1.0], [5.0, 5.0]]]
STD_BAR = [[[0.5, 0.2], [1.0, 1.0]]]
MU = [[[0.1, 0.7], [-5.0, 9.0]]]
STD = [[[0.4, 0.3], [3.0, 0.1]]]
MASK = torch.tensor([[True, False]])


def tensors():
    t = lambda x: torch.tensor(x, dtype=torch.float32)  # noqa: E731
    return t(MU_BAR), t(STD_BAR), t(MU).requires_grad_(True), t(STD).requires_grad_(True)


def test_step_mean_is_the_kl_from_frozen_to_tuned_summed_over_dims():
    mu_bar, std_bar, mu, std = tensors()
    got = L.trust_region_loss(mu_bar, std_bar, mu, std, MASK, "step_mean")
    # direction: KL(e_phi_bar || e_phi), the frozen encoder first (Eqn. 7)
    want = kl_1d(0.0, 0.5, 0.1, 0.4) + kl_1d(1.0, 0.2, 0.7, 0.3)
    assert got.item() == pytest.approx(want, rel=1e-5)
    assert want != pytest.approx(kl_1d(0.1, 0.4, 0.0, 0.5) + kl_1d(0.7, 0.3, 1.0, 0.2), rel=1e-2)
    # its gradient in mu is (mu - mu_bar) / sigma^2: the 1 / sigma^2 the diagnosis measures
    (g,) = torch.autograd.grad(got, mu)
    assert g[0, 0].tolist() == pytest.approx([0.1 / 0.4**2, -0.3 / 0.3**2], rel=1e-5)
    assert g[0, 1].tolist() == [0.0, 0.0]  # padding


def test_step_mean_averages_over_valid_steps():
    mu_bar, std_bar, mu, std = (x.repeat(2, 1, 1) for x in tensors())
    mask = torch.tensor([[True, False], [True, True]])
    got = L.trust_region_loss(mu_bar, std_bar, mu, std, mask, "step_mean")
    step0 = kl_1d(0.0, 0.5, 0.1, 0.4) + kl_1d(1.0, 0.2, 0.7, 0.3)
    step1 = kl_1d(5.0, 1.0, -5.0, 3.0) + kl_1d(5.0, 1.0, 9.0, 0.1)
    assert got.item() == pytest.approx((2 * step0 + step1) / 3, rel=1e-5)


def test_variance_weighted_scales_each_dims_kl_by_the_frozen_variance():
    mu_bar, std_bar, mu, std = tensors()
    got = L.trust_region_loss(mu_bar, std_bar, mu, std, MASK, "variance_weighted")
    want = 0.5**2 * kl_1d(0.0, 0.5, 0.1, 0.4) + 0.2**2 * kl_1d(1.0, 0.2, 0.7, 0.3)
    assert got.item() == pytest.approx(want, rel=1e-5)
    # gradient in mu: sigma_bar^2 (mu - mu_bar) / sigma^2, about (mu - mu_bar) near phi_bar
    (g,) = torch.autograd.grad(got, mu)
    want_g = [0.25 * 0.1 / 0.4**2, 0.04 * -0.3 / 0.3**2]
    assert g[0, 0].tolist() == pytest.approx(want_g, rel=1e-5)
    # where sigma_bar = 1 (the prior's scale) both forms agree
    one = torch.ones_like(std_bar)
    a = L.trust_region_loss(mu_bar, one, mu, std, MASK, "variance_weighted")
    b = L.trust_region_loss(mu_bar, one, mu, std, MASK, "step_mean")
    assert a.item() == pytest.approx(b.item(), rel=1e-6)


def test_pair_mean_divides_the_summed_kl_by_the_rpe_pair_count():
    mu_bar, std_bar, mu, std = (x.repeat(2, 1, 1) for x in tensors())
    mask = torch.tensor([[True, False], [True, True]])  # lengths 1 and 2: 1 + 4 (t, t') pairs
    got = L.trust_region_loss(mu_bar, std_bar, mu, std, mask, "pair_mean")
    step0 = kl_1d(0.0, 0.5, 0.1, 0.4) + kl_1d(1.0, 0.2, 0.7, 0.3)
    step1 = kl_1d(5.0, 1.0, -5.0, 3.0) + kl_1d(5.0, 1.0, 9.0, 0.1)
    assert got.item() == pytest.approx((2 * step0 + step1) / 5, rel=1e-5)


def test_unknown_form_is_refused():
    with pytest.raises(ValueError, match="trust-region form"):
        L.trust_region_loss(*tensors(), MASK, "sum")


@pytest.fixture(scope="module")
def tiny_pair():
    rng = np.random.default_rng(0)
    user = SimulatedUser("nav", CommandModelConfig(projection_seed=3))
    iface = DirectionalInterface.calibrate("nav", user, rng, samples_per_direction=10)
    eps = rollout("nav", iface, user, 6, rng)
    cfg = make_config("nav", "orbit", "tiny")
    torch.manual_seed(0)
    return OrbitAgent(cfg).eval(), TrajectoryDataset.from_episodes(eps), eps


@pytest.mark.parametrize("form", L.TRUST_REGION_FORMS)
def test_finetuner_trust_region_is_zero_before_any_step_and_uses_the_form(tiny_pair, form):
    agent, data, eps = tiny_pair
    cfg = dataclasses.replace(agent.cfg, beta4=1.0, trust_region_form=form)
    ft = FineTuner(agent, data, cfg, seed=0)
    ft.update(eps[0], n_steps=0, m_steps=0)  # fill the online buffer only
    batch, off = ft._batch(cfg.encoder_batch)
    k = len(off)
    terms, _, _, _ = ft.encoder_terms(batch, off)
    # e_phi == e_phi_bar: the KL is exactly 0 and pulls nowhere
    assert terms["trust_region"].item() == pytest.approx(0.0, abs=1e-6)
    post = ft.last_posterior
    want = L.trust_region_loss(
        post["mu_bar"], post["std_bar"], post["mu"][:k], post["std"][:k], post["valid"][:k], form
    )
    assert terms["trust_region"].item() == want.item()
    # after some steps the fine-tuned encoder has moved: the term is the KL against the frozen
    # copy (recomputed here from it), not against the moving encoder itself
    ft.update(eps[1], n_steps=5, m_steps=0)
    terms, _, _, _ = ft.encoder_terms(batch, off)
    with torch.no_grad():
        mu_bar, std_bar, _ = ft.frozen_encoder(
            batch.states[:k], batch.commands[:k], batch.labels[:k]
        )
    post = ft.last_posterior
    by_hand = L.trust_region_loss(
        mu_bar, std_bar, post["mu"][:k], post["std"][:k], post["valid"][:k], form
    )
    assert terms["trust_region"].item() == pytest.approx(by_hand.item(), rel=1e-5)
    assert terms["trust_region"].item() > 0


def test_finetuner_refuses_an_unknown_form(tiny_pair):
    agent, data, eps = tiny_pair
    ft = FineTuner(agent, data, dataclasses.replace(agent.cfg, trust_region_form="sum"), seed=0)
    with pytest.raises(ValueError, match="trust-region form"):
        ft.update(eps[0], n_steps=1, m_steps=0)
