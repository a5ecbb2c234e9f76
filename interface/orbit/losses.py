"""ORBIT losses, each a small function (unit-tested against hand-computed values).

Reward-prediction pairs: for trajectory b with T_b steps, the paper's RPE sums over all
(t, t') with t, t' < T_b: the decoder sees (z_t, s_{t'+1}) and predicts r_{t'}. Summing
all T^2 pairs costs ~640K decoder calls per batch of 16, so we estimate the two large
means without bias instead:

* positives (r_{t'} = 1) are few (at most one success step per trajectory): all of them,
  paired with every t, exactly;
* negatives: for each valid (b, t) draw K indices t' uniformly among b's negative steps
  (with replacement). Row (b, t) has n_neg_b negative pairs, so
  mean_neg = sum_{b,t} n_neg_b * mean_k(loss) / sum_{b,t} n_neg_b, an unbiased estimate of
  the mean over all negative pairs (the denominator is exact);
* NDA: z_t from trajectory perm(b) (a derangement, so never b itself), s_{t'+1} from b, label
  0; K draws of t' uniformly over b's T_b steps, weighted by T_b the same way. NDA on the
  positives (lander/pushing) pairs every z_t of perm(b) with b's success state exactly.

`rpe_pair_terms(..., pairs_per_step=0)` computes every pair (the exact sums) and is what the
unit test compares the estimator with.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def gaussian_kl_standard(mu: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, std^2) || N(0, I)), summed over the last dim."""
    var = std.pow(2)
    return 0.5 * (var + mu.pow(2) - 1.0 - var.log()).sum(-1)


def gaussian_kl(
    mu_p: torch.Tensor, std_p: torch.Tensor, mu_q: torch.Tensor, std_q: torch.Tensor
) -> torch.Tensor:
    """KL(N_p || N_q) for diagonal Gaussians, summed over the last dim."""
    var_p, var_q = std_p.pow(2), std_q.pow(2)
    return 0.5 * (var_p / var_q + (mu_q - mu_p).pow(2) / var_q - 1.0 + (var_q / var_p).log()).sum(
        -1
    )


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def vib_loss(mu: torch.Tensor, std: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Eqn. 3, as a mean over (valid) timesteps instead of a sum (the betas are then per step)."""
    kl = gaussian_kl_standard(mu, std)
    return kl.mean() if mask is None else masked_mean(kl, mask)


TRUST_REGION_FORMS = ("step_mean", "variance_weighted", "pair_mean")
"""How Eqn. 7's KL(e_phi_bar || e_phi) is reduced (OrbitConfig.trust_region_form)."""


def gaussian_kl_per_dim(
    mu_p: torch.Tensor, std_p: torch.Tensor, mu_q: torch.Tensor, std_q: torch.Tensor
) -> torch.Tensor:
    """KL(N_p || N_q) of each latent dim of diagonal Gaussians (not summed)."""
    var_p, var_q = std_p.pow(2), std_q.pow(2)
    return 0.5 * (var_p / var_q + (mu_q - mu_p).pow(2) / var_q - 1.0 + (var_q / var_p).log())


def trust_region_loss(
    mu_bar: torch.Tensor,
    std_bar: torch.Tensor,
    mu: torch.Tensor,
    std: torch.Tensor,
    mask: torch.Tensor,
    form: str = "step_mean",
) -> torch.Tensor:
    """Eqn. 7: KL(e_phi_bar(z_t|tau) || e_phi(z_t|tau)) of the frozen pretrained encoder (bar,
    no gradient) against the one being fine-tuned, over the valid steps of `mask`.

    form "step_mean": the KL summed over latent dims, averaged over valid steps (as VIB and
    the RPE means are averages). Its curvature in mu is 1 / sigma^2, so with the small posterior
    sigmas the VIB leaves it pins e_phi to a fraction of a sigma
    (results/diagnostics/trust_region).
    form "variance_weighted": each dim's KL times the frozen posterior's variance sigma_bar^2
    (a constant), summed over dims, averaged over steps. Same zero and minimiser; near it
    0.5 (mu - mu_bar)^2 + (sigma - sigma_bar)^2 per dim, the drift in units of z instead of
    units of each posterior's own sigma; equal to "step_mean" where sigma_bar = 1 (the prior's
    scale).
    form "pair_mean": Eqn. 7's sum over every valid step divided by the number of (t, t') pairs
    Eqn. 1's RPE sum runs over, sum_b T_b^2: the count that turns Eqn. 1 into the mean the RPE
    term is (appendix B), applied to Eqn. 7 too, so the two keep the paper's relative weight.
    About "step_mean" / T (T the mean trajectory length)."""
    if form not in TRUST_REGION_FORMS:
        raise ValueError(
            f"unknown trust-region form {form!r}; expected one of {TRUST_REGION_FORMS}"
        )
    kl = gaussian_kl_per_dim(mu_bar, std_bar, mu, std)
    if form == "variance_weighted":
        kl = kl * std_bar.detach().pow(2)
    if form == "pair_mean":
        m = mask.to(kl.dtype)
        n_pairs = m.sum(-1).pow(2).sum().clamp_min(1.0)
        return (kl.sum(-1) * m).sum() / n_pairs
    return masked_mean(kl.sum(-1), mask)


def derangement(n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """A random permutation with no fixed point (for n >= 2): shuffle, then shift by one."""
    if n < 2:
        raise ValueError("NDA needs at least 2 trajectories per batch")
    dev = generator.device if generator is not None else None
    p = torch.randperm(n, generator=generator, device=dev)
    out = torch.empty_like(p)
    out[p] = p.roll(1)
    return out


def weighted_bce_mean(logits: torch.Tensor, target: float, weights: torch.Tensor) -> torch.Tensor:
    """sum(w * BCE(logit, target)) / sum(w)."""
    loss = F.binary_cross_entropy_with_logits(
        logits, torch.full_like(logits, target), reduction="none"
    )
    return (loss * weights).sum() / weights.sum().clamp_min(1e-12)


def rpe_pair_terms(
    decoder,
    z: torch.Tensor,
    next_states: torch.Tensor,
    labels: torch.Tensor,
    lengths: torch.Tensor,
    use_nda: bool,
    pairs_per_step: int,
    generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """The mean BCE terms of Eqns. 1-2 for one batch.

    decoder: a RewardDecoder (uses its split first layer so pairs are formed by broadcasting
    first-layer activations). z (B,T,k) latents sampled from e_phi, next_states (B,T,sd),
    labels (B,T) in {0,1}, lengths (B,). Returns pos, neg and (when use_nda) nda, nda_pos
    means; a term with no pairs is 0.
    """
    B, T, _ = z.shape
    dev = z.device
    steps = torch.arange(T, device=dev)
    valid = steps[None, :] < lengths[:, None]  # (B,T)
    pos = (labels > 0.5) & valid
    neg = (labels <= 0.5) & valid
    out: dict[str, torch.Tensor] = {}
    zero = z.sum() * 0.0
    hz, hs = decoder.first_layer_parts(z, next_states)  # (B,T,H) each
    pb, pt = pos.nonzero(as_tuple=True)  # P positives

    # positives: every z_t (t < T_b) against each success state of b, exactly
    if len(pb):
        logits = decoder.from_first_layer(hz[pb] + hs[pb, pt].unsqueeze(1))  # (P,T)
        out["pos"] = weighted_bce_mean(logits, 1.0, valid[pb].float())
    else:
        out["pos"] = zero

    def sampled(hz_src: torch.Tensor, zvalid: torch.Tensor, cand: torch.Tensor) -> torch.Tensor:
        """mean over all pairs (zvalid[b,t], cand[b,t']) of BCE(d(z_src[b,t], s'[b,t']), 0)."""
        n_cand = cand.sum(1).float()  # (B,)
        rows = zvalid & (n_cand[:, None] > 0)
        if not rows.any():
            return zero
        if pairs_per_step <= 0:  # exact: all pairs
            logits = decoder.from_first_layer(hz_src.unsqueeze(2) + hs.unsqueeze(1))  # (B,T,T)
            w = (rows.unsqueeze(2) & cand.unsqueeze(1)).float()
            return weighted_bce_mean(logits, 0.0, w)
        K = pairs_per_step
        # Only the R real rows: draw a uniform rank among each row's candidates and look it up
        # in the list of b's candidate steps (cand.nonzero() is sorted by b, then t').
        rb, rt = rows.nonzero(as_tuple=True)
        cand_t = cand.nonzero(as_tuple=True)[1]
        cand_start = torch.cumsum(n_cand.long(), 0) - n_cand.long()
        n_row = n_cand[rb]  # (R,)
        rank = (torch.rand(len(rb), K, generator=generator, device=dev) * n_row[:, None]).long()
        t_pair = cand_t[
            cand_start[rb][:, None] + rank.clamp(max=n_row[:, None].long() - 1)
        ]  # (R,K)
        logits = decoder.from_first_layer(
            hz_src[rb, rt].unsqueeze(1) + hs[rb[:, None], t_pair]
        )  # (R,K)
        w = (n_row / K)[:, None].expand(-1, K)
        return weighted_bce_mean(logits, 0.0, w)

    out["neg"] = sampled(hz, valid, neg)
    if use_nda:
        perm = derangement(B, generator).to(dev)
        hz_n, zvalid = hz[perm], valid[perm]
        out["nda"] = sampled(hz_n, zvalid, valid)
        if len(pb):  # z_t of perm(b) against b's success state
            logits = decoder.from_first_layer(hz_n[pb] + hs[pb, pt].unsqueeze(1))
            out["nda_pos"] = weighted_bce_mean(logits, 0.0, zvalid[pb].float())
        else:
            out["nda_pos"] = zero
    return out


def combine_rpe_terms(terms: dict[str, torch.Tensor], weighting: str) -> torch.Tensor:
    """Appendix B weighting of the mean terms.

    "thirds" (nav): (pos + neg + nda) / 3. "halves" (lander/pushing): pos/2 + neg/6 + nda/6 +
    nda_pos/6. Without NDA the remaining terms keep their weights (pos/neg ratio unchanged).
    """
    if weighting == "thirds":
        w = {"pos": 1 / 3, "neg": 1 / 3, "nda": 1 / 3}
    elif weighting == "halves":
        w = {"pos": 1 / 2, "neg": 1 / 6, "nda": 1 / 6, "nda_pos": 1 / 6}
    else:
        raise ValueError(f"unknown rpe weighting {weighting!r}")
    return sum(w[k] * v for k, v in terms.items() if k in w)


def expectile_loss(q: torch.Tensor, v: torch.Tensor, expectile: float) -> torch.Tensor:
    """IQL L_V: mean |tau - 1(u < 0)| u^2 with u = Q(s,a) - V(s) (Q held fixed)."""
    u = q - v
    weight = torch.where(u < 0, 1.0 - expectile, expectile)
    return (weight * u.pow(2)).mean()


def q_loss(
    q1: torch.Tensor,
    q2: torch.Tensor,
    rewards: torch.Tensor,
    v_next: torch.Tensor,
    terminals: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """IQL L_Q for twin Q: target r + gamma (1 - done) V(s') (target held fixed)."""
    target = (rewards + gamma * (1.0 - terminals) * v_next).detach()
    return F.mse_loss(q1, target) + F.mse_loss(q2, target)


def awr_weights(
    advantage: torch.Tensor, beta2: float, clip: float, convention: str = "temperature"
) -> torch.Tensor:
    """min(exp(A / beta2), clip), no gradient (rlkit IQL: exp(adv / beta), clip_score).

    convention "inverse_temperature": exp(beta2 * A), the reading checkpoints of format
    version 1 were trained with (OrbitConfig.beta2_convention)."""
    a = advantage.detach()
    if convention == "temperature":
        if beta2 <= 0:
            raise ValueError(f"AWR temperature beta2 must be > 0, got {beta2}")
        return torch.exp(a / beta2).clamp(max=clip)
    if convention == "inverse_temperature":
        return torch.exp(beta2 * a).clamp(max=clip)
    raise ValueError(f"unknown beta2 convention {convention!r}")


def awr_loss(logits: torch.Tensor, actions: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Eqn. 5 as a mean: -log pi(a_t | .) * weight."""
    logp = torch.log_softmax(logits, -1).gather(-1, actions.unsqueeze(-1)).squeeze(-1)
    return -(logp * weights).mean()


def discriminator_loss(logits: torch.Tensor, success: torch.Tensor) -> torch.Tensor:
    """Class-balanced BCE: 1/2 mean over successful latents + 1/2 over failed (App. C)."""
    s = success.float()
    l_pos = F.binary_cross_entropy_with_logits(logits, torch.ones_like(logits), reduction="none")
    l_neg = F.binary_cross_entropy_with_logits(logits, torch.zeros_like(logits), reduction="none")
    return 0.5 * masked_mean(l_pos, s > 0.5) + 0.5 * masked_mean(l_neg, s <= 0.5)


def encoder_confusion_loss(logits: torch.Tensor, success: torch.Tensor) -> torch.Tensor:
    """Encoder term (App. C): -log D(z) on latents of failed trajectories (look successful)."""
    loss = F.binary_cross_entropy_with_logits(logits, torch.ones_like(logits), reduction="none")
    return masked_mean(loss, success <= 0.5)
