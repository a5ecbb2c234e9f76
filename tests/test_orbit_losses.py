"""Every ORBIT loss against a value computed by hand (math module, not the implementation)."""

from __future__ import annotations

import math

import pytest
import torch

from interface.orbit import losses as L


def softplus(x: float) -> float:
    return math.log1p(math.exp(x))


def t(*v) -> torch.Tensor:
    return torch.tensor(v, dtype=torch.float32)


def test_vib_kl_to_standard_normal():
    # KL = 1/2 sum(var + mu^2 - 1 - log var): dims (mu 1, std 1) and (mu 0, std .5)
    expected = 0.5 * ((1 + 1 - 1 - 0) + (0.25 + 0 - 1 - math.log(0.25)))
    got = L.vib_loss(t([1.0, 0.0]).view(1, 2), t([1.0, 0.5]).view(1, 2))
    assert got.item() == pytest.approx(expected, rel=1e-6)


def test_vib_masks_padding():
    mu = torch.tensor([[[1.0], [100.0]]])
    std = torch.ones(1, 2, 1)
    got = L.vib_loss(mu, std, torch.tensor([[True, False]]))
    assert got.item() == pytest.approx(0.5, rel=1e-6)  # only the first step: 1/2 * mu^2


def test_trust_region_kl_direction():
    # KL(N(0,1) || N(1, 2^2)) = 1/2 (1/4 + 1/4 - 1 + log 4); second step is padding
    mu_bar, std_bar = torch.zeros(1, 2, 1), torch.ones(1, 2, 1)
    mu, std = torch.ones(1, 2, 1), torch.full((1, 2, 1), 2.0)
    got = L.trust_region_loss(mu_bar, std_bar, mu, std, torch.tensor([[True, False]]))
    assert got.item() == pytest.approx(0.5 * (0.25 + 0.25 - 1 + math.log(4)), rel=1e-6)


def test_expectile_loss():
    # u = q - v = [1, -1]: weights tau=.8 and 1-tau=.2 -> mean(.8, .2) = .5
    assert L.expectile_loss(t(1.0, 0.0), t(0.0, 1.0), 0.8).item() == pytest.approx(0.5)
    # u = [2]: .8 * 4
    assert L.expectile_loss(t(2.0), t(0.0), 0.8).item() == pytest.approx(3.2)


def test_q_loss_bootstraps_only_non_terminals():
    # targets: -1 + .5 * 2 = 0 (not terminal), -1 (terminal)
    # q1 = [0, 0]: mse (0 + 1)/2 = .5 ; q2 = [1, 1]: (1 + 4)/2 = 2.5
    got = L.q_loss(t(0.0, 0.0), t(1.0, 1.0), t(-1.0, -1.0), t(2.0, 2.0), t(0.0, 1.0), gamma=0.5)
    assert got.item() == pytest.approx(3.0)


def test_awr_weights_are_exp_a_over_temperature_clipped():
    # beta2 = 1/3 is a temperature: A = ln(2) / 3 -> exp(ln 2) = 2; A = -ln(4)/3 -> 1/4;
    # A = 10 -> e^30, clipped at 100
    w = L.awr_weights(t(0.0, math.log(2.0) / 3, -math.log(4.0) / 3, 10.0), beta2=1 / 3, clip=100.0)
    assert w.tolist() == pytest.approx([1.0, 2.0, 0.25, 100.0], rel=1e-5)
    # lander's 0.02: an advantage of 0.02 * ln 3 weighs 3x (inverse temperature 50, not BC)
    assert L.awr_weights(t(0.02 * math.log(3.0)), 0.02, 100.0).item() == pytest.approx(3.0)


def test_awr_weights_legacy_inverse_temperature_reading():
    w = L.awr_weights(t(0.0, 3 * math.log(2.0), 1000.0), 1 / 3, 100.0, "inverse_temperature")
    assert w.tolist() == pytest.approx([1.0, 2.0, 100.0], rel=1e-5)
    with pytest.raises(ValueError, match="convention"):
        L.awr_weights(t(0.0), 1.0, 100.0, "backwards")


def test_awr_loss():
    # uniform over 2 actions: -log pi = log 2, weights 2 and 1 -> mean(2 log2, log2)
    logits = torch.zeros(2, 2)
    got = L.awr_loss(logits, torch.tensor([0, 1]), t(2.0, 1.0))
    assert got.item() == pytest.approx(1.5 * math.log(2), rel=1e-6)


def test_discriminator_and_confusion_losses():
    logits = t(math.log(3.0), 0.0, math.log(1 / 3))  # p = .75, .5, .25
    success = torch.tensor([True, False, False])
    pos = -math.log(0.75)
    neg = (-math.log(0.5) - math.log(0.75)) / 2
    assert L.discriminator_loss(logits, success).item() == pytest.approx(
        0.5 * pos + 0.5 * neg, rel=1e-6
    )
    # encoder: -log D on failed latents: (-log .5 - log .25) / 2
    conf = (-math.log(0.5) - math.log(0.25)) / 2
    assert L.encoder_confusion_loss(logits, success).item() == pytest.approx(conf, rel=1e-6)


def test_rpe_weighting():
    terms = {"pos": t(3.0), "neg": t(6.0), "nda": t(9.0), "nda_pos": t(18.0)}
    assert L.combine_rpe_terms(terms, "thirds").item() == pytest.approx(6.0)  # (3+6+9)/3
    assert L.combine_rpe_terms(terms, "halves").item() == pytest.approx(1.5 + 1 + 1.5 + 3)
    with pytest.raises(ValueError):
        L.combine_rpe_terms(terms, "bogus")


class SumDecoder:
    """logit(z, s') = z + s' (scalar latent and state): pairs are easy to enumerate by hand."""

    def first_layer_parts(self, z, s):
        return z, s

    def from_first_layer(self, h):
        return h.squeeze(-1)


def toy_batch():
    # traj 0: T=2, success at t'=1; traj 1: T=1, failed. Padding holds junk (9, 5) that must not
    # count.
    z = torch.tensor([[[0.0], [1.0]], [[2.0], [9.0]]])
    s = torch.tensor([[[0.0], [1.0]], [[-1.0], [5.0]]])
    labels = torch.tensor([[0.0, 1.0], [0.0, 0.0]])
    return z, s, labels, torch.tensor([2, 1])


def test_rpe_terms_exact_by_hand():
    z, s, labels, lengths = toy_batch()
    out = L.rpe_pair_terms(
        SumDecoder(),
        z,
        s,
        labels,
        lengths,
        use_nda=True,
        pairs_per_step=0,
        generator=torch.Generator().manual_seed(0),
    )
    # positives: (z=0, s=1) and (z=1, s=1): BCE(x, 1) = softplus(-x)
    assert out["pos"].item() == pytest.approx((softplus(-1) + softplus(-2)) / 2, rel=1e-5)
    # negatives: traj 0 t'=0 with z = 0, 1; traj 1 (z=2, s=-1): BCE(x, 0) = softplus(x)
    assert out["neg"].item() == pytest.approx(
        (softplus(0) + softplus(1) + softplus(1)) / 3, rel=1e-5
    )
    # NDA with B=2 is a swap: traj0 states {0, 1} with traj1's z=2 ; traj1 state -1 with z in {0, 1}
    nda = (softplus(2) + softplus(3) + softplus(-1) + softplus(0)) / 4
    assert out["nda"].item() == pytest.approx(nda, rel=1e-5)
    # NDA on positives: traj0's success state (1) with traj1's z=2
    assert out["nda_pos"].item() == pytest.approx(softplus(3), rel=1e-5)


def test_rpe_without_nda_has_no_nda_terms():
    z, s, labels, lengths = toy_batch()
    out = L.rpe_pair_terms(SumDecoder(), z, s, labels, lengths, use_nda=False, pairs_per_step=0)
    assert set(out) == {"pos", "neg"}


def test_sampled_rpe_is_unbiased():
    """The K-sample estimator averages to the all-pairs value (random batch, ragged lengths)."""
    g = torch.Generator().manual_seed(1)
    B, T = 6, 12
    z = torch.randn(B, T, 1, generator=g)
    s = torch.randn(B, T, 1, generator=g)
    lengths = torch.tensor([12, 7, 3, 12, 9, 5])
    labels = torch.zeros(B, T)
    labels[0, 11] = labels[2, 2] = labels[4, 8] = 1.0
    dec = SumDecoder()
    exact = L.rpe_pair_terms(dec, z, s, labels, lengths, False, 0)
    draws = [
        L.rpe_pair_terms(dec, z, s, labels, lengths, False, 2, g)["neg"].item() for _ in range(800)
    ]
    assert sum(draws) / len(draws) == pytest.approx(exact["neg"].item(), rel=0.01)
    # NDA: with two trajectories the derangement is the swap, so the exact value is fixed
    z2, s2, l2, n2 = z[:2], s[:2], labels[:2], lengths[:2]
    ex_nda = L.rpe_pair_terms(dec, z2, s2, l2, n2, True, 0, g)["nda"].item()
    nda = [L.rpe_pair_terms(dec, z2, s2, l2, n2, True, 2, g)["nda"].item() for _ in range(800)]
    assert sum(nda) / len(nda) == pytest.approx(ex_nda, rel=0.01)


def test_derangement_has_no_fixed_point():
    g = torch.Generator().manual_seed(0)
    for n in (2, 3, 16):
        for _ in range(50):
            p = L.derangement(n, g)
            assert sorted(p.tolist()) == list(range(n))
            assert not (p == torch.arange(n)).any()
    with pytest.raises(ValueError):
        L.derangement(1)
