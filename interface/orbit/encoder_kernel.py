"""Compiled (numba) step of stage 1 for the CPU: e_phi and d_psi on one batch of trajectories,
forward, backward and Adam in one call (`encoder_step`).

Why: after the GRU became compiled loops (gru_kernels.py), a navigation e_phi step was still
~18 ms, of which the GRU's own loops were ~5 ms; the rest was ~300 small torch ops (packing,
the head, the VIB, the decoder over the sampled (t, t') pairs, their backward, Adam) whose
dispatch and autograd bookkeeping cost more than their arithmetic
(benchmarks/bench_fused_stages.py measures the effect).

Same maths as `pretrain.encoder_loss` + torch's Adam, for the configurations `supports` accepts
(no dropout in e_phi, no discriminator, sampled negative pairs: the navigation presets):
- e = relu(W_e [s, x] + b_e); the GRU over [e, r] (gru_kernels); (mu, pre) = head(h);
  std = softplus(pre) + MIN_STD; z = mu + std * eps;
- VIB: mean over real steps of KL(N(mu, std^2) || N(0, I)) summed over latent dims;
- RPE (losses.rpe_pair_terms): the positive and NDA-positive terms over every z_t of a
  trajectory (its own, or its derangement partner's) against each success state, the negative
  and NDA terms over `pairs_per_step` sampled t' per real (b, t), each a weighted mean BCE;
  combined with `combine_rpe_terms`' weights;
- loss = RPE + beta1 VIB; Adam as torch's, one step counter, LambdaLR's cosine learning rate.

The random draws are torch's, made by the caller from the same generator in the same order as
the torch path (trajectories, eps, the negative ranks, the derangement, the NDA ranks), so for
a seed the two paths compute the same step up to float32 rounding (tests/test_encoder_kernel.py
checks losses and weights over several steps). Decoder pairs are formed only where their
weight is non-zero (torch evaluates the padding and weights it by 0).

With two or more threads the GRU's sequences run in two halves at once, on the calling thread
and one worker (the loops hold no GIL, and each half writes only its own rows), and so do the
recurrent and the input-side weight gradients; BLAS is held to one thread meanwhile
(`FusedEncoderStep.blas_limit`). The result is the same as in one thread.

Parameters are numpy views of the torch tensors, so the modules hold the trained weights when
the stage ends.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext

import numba
import numpy as np
import threadpoolctl
import torch

from interface.orbit import gru_kernels
from interface.orbit import losses as L
from interface.orbit.iql_kernel import _adam_, _add_bias, _col_sum, _np, _softplus
from interface.orbit.networks import COMPILED_GRU_MAX_HIDDEN, MIN_STD

_F = np.float32
_jit = numba.njit(cache=True, fastmath=True, error_model="numpy", nogil=True)

RPE_COEFS = {"thirds": (1 / 3, 1 / 3, 1 / 3, 0.0), "halves": (1 / 2, 1 / 6, 1 / 6, 1 / 6)}
"""combine_rpe_terms' weights of (pos, neg, nda, nda_pos)."""


def supports(cfg, data) -> bool:
    """Whether `encoder_step` computes this configuration's stage-1 step."""
    return (
        data.states.device.type == "cpu"
        and data.states.dtype == torch.float32
        and cfg.traj_dropout == 0.0
        and not cfg.use_discriminator
        and cfg.rpe_pairs_per_step > 0
        and cfg.traj_gru_hidden <= COMPILED_GRU_MAX_HIDDEN  # where networks uses these loops
        and cfg.rpe_weighting in RPE_COEFS
    )


@_jit
def _bce(x, y):
    """BCE with logits, as F.binary_cross_entropy_with_logits."""
    return max(x, _F(0.0)) - x * y + np.log1p(np.exp(-abs(x)))


@_jit
def _pairs(idx, lens, start, lab, neg_t, neg_start, neg_n, rank_neg, perm, rank_nda, use_nda, K):
    """Decoder pairs with a non-zero weight: (z row, s' row, weight, target, term), term 0..3 =
    pos, neg, nda, nda_pos; and each term's total weight."""
    B = lens.shape[0]
    n_pos_pairs = 0
    n_ndapos_pairs = 0
    for b in range(B):
        for t in range(lens[b]):
            if lab[start[b] + t] > _F(0.5):
                n_pos_pairs += lens[b]
                if use_nda:
                    n_ndapos_pairs += lens[perm[b]]
    M = n_pos_pairs + rank_neg.shape[0] * K + n_ndapos_pairs
    if use_nda:
        M += rank_nda.shape[0] * K
    zrow = np.empty(M, np.int64)
    srow = np.empty(M, np.int64)
    w = np.empty(M, _F)
    y = np.empty(M, _F)
    term = np.empty(M, np.int64)
    totals = np.zeros(4, np.float64)
    m = 0
    for b in range(B):  # positives: every z_t of b against each success state of b
        for pt in range(lens[b]):
            if lab[start[b] + pt] > _F(0.5):
                for t in range(lens[b]):
                    zrow[m], srow[m], w[m], y[m], term[m] = start[b] + t, start[b] + pt, 1, 1, 0
                    m += 1
                totals[0] += lens[b]
    r = 0
    for b in range(B):  # negatives: K sampled failure steps t' of b per real (b, t)
        n = neg_n[idx[b]]
        if n == 0:
            continue
        wk = _F(n) / _F(K)
        for t in range(lens[b]):
            for j in range(K):
                rk = min(int(rank_neg[r, j] * _F(n)), n - 1)
                zrow[m], srow[m] = start[b] + t, start[b] + neg_t[neg_start[idx[b]] + rk]
                w[m], y[m], term[m] = wk, 0, 1
                m += 1
            totals[1] += n
            r += 1
    if use_nda:
        r = 0
        for b in range(B):  # z_t of perm(b) against K sampled states t' of b
            n = lens[b]
            if n == 0:
                continue
            wk = _F(n) / _F(K)
            for t in range(lens[perm[b]]):
                for j in range(K):
                    rk = min(int(rank_nda[r, j] * _F(n)), n - 1)
                    zrow[m], srow[m] = start[perm[b]] + t, start[b] + rk
                    w[m], y[m], term[m] = wk, 0, 2
                    m += 1
                totals[2] += n
                r += 1
        for b in range(B):  # z_t of perm(b) against b's success states
            for pt in range(lens[b]):
                if lab[start[b] + pt] > _F(0.5):
                    for t in range(lens[perm[b]]):
                        zrow[m], srow[m] = start[perm[b]] + t, start[b] + pt
                        w[m], y[m], term[m] = 1, 0, 3
                        m += 1
                    totals[3] += lens[perm[b]]
    return zrow, srow, w, y, term, totals


@_jit
def _forward_to_gru(idx, states, commands, labels, next_states, lengths, eps, ws, bs):
    """Pack the batch's real steps (sequence b is rows start[b] .. start[b] + lens[b] - 1) and
    run e_phi up to the GRU's input gates. -> lens, start, order, x [s, x], xg [relu(e), r],
    s', labels, eps per row, gi = W_ih xg + b_ih."""
    W_e, W_ih, b_e, b_ih = ws[0], ws[1], bs[0], bs[1]
    B, sd, cd, k = idx.shape[0], states.shape[2], commands.shape[2], eps.shape[2]
    E = W_e.shape[0]
    lens = np.empty(B, np.int64)
    start = np.empty(B, np.int64)
    N = 0
    for b in range(B):
        lens[b] = lengths[idx[b]]
        start[b] = N
        N += lens[b]
    x = np.empty((N, sd + cd), _F)
    xg = np.empty((N, E + 1), _F)
    sn = np.empty((N, sd), _F)
    lab = np.empty(N, _F)
    ep = np.empty((N, k), _F)
    for b in range(B):
        for t in range(lens[b]):
            row = start[b] + t
            x[row, :sd] = states[idx[b], t]
            x[row, sd:] = commands[idx[b], t]
            sn[row] = next_states[idx[b], t]
            lab[row] = labels[idx[b], t]
            xg[row, E] = labels[idx[b], t]
            ep[row] = eps[b, t]
    order = np.argsort(-lens, kind="mergesort")  # longest first, stable (as networks.py)
    e = np.dot(x, W_e.T)
    _add_bias(e, b_e)
    for i in range(N):
        for j in range(E):
            xg[i, j] = max(e[i, j], _F(0.0))
    gi = np.dot(xg, W_ih.T)
    _add_bias(gi, b_ih)
    return lens, start, order, x, xg, sn, lab, ep, gi


@_jit
def _loss_and_head_grads(
    idx,
    lens,
    start,
    sn,
    lab,
    ep,
    out,
    neg_t,
    neg_start,
    neg_n,
    rank_neg,
    perm,
    rank_nda,
    use_nda,
    ws,
    bs,
    gw,
    gb,
    hyper,
):
    """From the GRU's outputs: the head, the sample z, the VIB, d_psi over the pairs and the
    loss; the gradients of d_psi and the head into gw[3:], gb[3:]. -> the loss, its terms
    (pos, neg, nda, nda_pos, vib) and d loss / d GRU output."""
    beta1, min_std = hyper[3], hyper[4]
    W_h, W_1, W_2, W_3 = ws[3], ws[4], ws[5], ws[6]
    b_h, b_1, b_2, b_3 = bs[3], bs[4], bs[5], bs[6]
    N, k, K = out.shape[0], ep.shape[1], rank_neg.shape[1]
    head = np.dot(out, W_h.T)
    _add_bias(head, b_h)
    mu = np.ascontiguousarray(head[:, :k])
    pre = head[:, k:]
    std = np.empty((N, k), _F)
    z = np.empty((N, k), _F)
    vib = 0.0
    for i in range(N):
        for j in range(k):
            s = _softplus(pre[i, j]) + min_std
            std[i, j] = s
            z[i, j] = mu[i, j] + s * ep[i, j]
            vib += 0.5 * (s * s + mu[i, j] * mu[i, j] - 1.0 - 2.0 * np.log(s))
    inv_n = 1.0 / max(N, 1)
    vib *= inv_n

    # d_psi over the pairs: its first layer split as W_z z + (W_s s' + b_1)
    W_z = np.ascontiguousarray(W_1[:, :k])
    W_s = np.ascontiguousarray(W_1[:, k:])
    hz = np.dot(z, W_z.T)
    hs = np.dot(sn, W_s.T)
    _add_bias(hs, b_1)
    zrow, srow, pw, py, term, totals = _pairs(
        idx, lens, start, lab, neg_t, neg_start, neg_n, rank_neg, perm, rank_nda, use_nda, K
    )
    M, D = zrow.shape[0], W_2.shape[0]
    a1 = np.empty((M, D), _F)
    for m in range(M):
        hzm, hsm = hz[zrow[m]], hs[srow[m]]
        for j in range(D):
            a1[m, j] = max(hzm[j] + hsm[j], _F(0.0))
    a2 = np.dot(a1, W_2.T)
    _add_bias(a2, b_2)
    for m in range(M):
        for j in range(D):
            a2[m, j] = max(a2[m, j], _F(0.0))
    logit = np.dot(a2, W_3[0]) + b_3[0]
    sums = np.zeros(4, np.float64)
    coef = np.zeros(4, _F)  # d loss / d (weight x BCE) per term
    for c in range(4):
        if totals[c] > 0:
            coef[c] = hyper[5 + c] / _F(totals[c])
    dlogit = np.empty(M, _F)
    for m in range(M):
        sums[term[m]] += pw[m] * _bce(logit[m], py[m])
        sig = _F(1.0) / (_F(1.0) + np.exp(-logit[m]))
        dlogit[m] = coef[term[m]] * pw[m] * (sig - py[m])
    terms = np.zeros(4, np.float64)
    for c in range(4):
        if totals[c] > 0:
            terms[c] = sums[c] / totals[c]
    rpe = 0.0
    for c in range(4):
        if c < 3 or use_nda:
            rpe += hyper[5 + c] * terms[c]
    loss = rpe + beta1 * vib

    # backward: d_psi
    Mb = M  # the pairs with a gradient: NDA-positive pairs come last, and "thirds" drops them
    if coef[3] == 0:
        while Mb > 0 and term[Mb - 1] == 3:
            Mb -= 1
    a1, a2, dlogit = a1[:Mb], a2[:Mb], dlogit[:Mb]
    gw[6][0] = np.dot(dlogit, a2)
    gb[6][0] = np.sum(dlogit)
    da2 = np.empty((Mb, D), _F)
    for m in range(Mb):
        for j in range(D):
            da2[m, j] = dlogit[m] * W_3[0, j] if a2[m, j] > 0 else _F(0.0)
    gw[5][:] = np.dot(da2.T, a1)
    _col_sum(da2, gb[5])
    da1 = np.dot(da2, W_2)
    dhz = np.zeros((N, D), _F)
    dhs = np.zeros((N, D), _F)
    for m in range(Mb):
        zr, sr = zrow[m], srow[m]
        for j in range(D):
            if a1[m, j] > 0:
                g = da1[m, j]
                dhz[zr, j] += g
                dhs[sr, j] += g
    gw[4][:, :k] = np.dot(dhz.T, z)
    gw[4][:, k:] = np.dot(dhs.T, sn)
    _col_sum(dhs, gb[4])
    dz = np.dot(dhz, W_z)

    # backward: the sample, the VIB and the head
    dhead = np.empty((N, 2 * k), _F)
    cv = _F(beta1 * inv_n)
    for i in range(N):
        for j in range(k):
            s, pj = std[i, j], pre[i, j]
            dhead[i, j] = dz[i, j] + cv * mu[i, j]
            dstd = dz[i, j] * ep[i, j] + cv * (s - _F(1.0) / s)
            dsp = _F(1.0) if pj > _F(20.0) else _F(1.0) / (_F(1.0) + np.exp(-pj))
            dhead[i, k + j] = dstd * dsp
    gw[3][:] = np.dot(dhead.T, out)
    _col_sum(dhead, gb[3])
    dout = np.dot(dhead, W_h)
    return loss, terms[0], terms[1], terms[2], terms[3], vib, dout


@_jit
def _recurrent_grads(lens, start, out, d_gh, gw, gb):
    """W_hh's and b_hh's gradients into gw[2], gb[2] (h_{t-1} is 0 at each sequence's start)."""
    N, H = out.shape
    h_prev = np.empty((N, H), _F)
    for b in range(lens.shape[0]):
        for t in range(lens[b]):
            row = start[b] + t
            if t == 0:
                h_prev[row] = 0
            else:
                h_prev[row] = out[row - 1]
    gw[2][:] = np.dot(d_gh.T, h_prev)
    _col_sum(d_gh, gb[2])


@_jit
def _input_grads(x, xg, d_gi, ws, gw, gb):
    """W_ih's, b_ih's and the embedding's gradients into gw[0:2], gb[0:2]."""
    N, E = x.shape[0], ws[0].shape[0]
    gw[1][:] = np.dot(d_gi.T, xg)
    _col_sum(d_gi, gb[1])
    dxg = np.dot(d_gi, np.ascontiguousarray(ws[1][:, :E]))
    for i in range(N):
        for j in range(E):
            if xg[i, j] <= 0:
                dxg[i, j] = 0
    gw[0][:] = np.dot(dxg.T, x)
    _col_sum(dxg, gb[0])


@_jit
def _adam_all(ws, bs, gw, gb, w_m, w_v, b_m, b_v, step, lr, hyper):
    """Adam over e_phi and d_psi (one step counter, as the one torch optimiser)."""
    ab1, ab2, aeps = hyper[0], hyper[1], hyper[2]
    bc1 = _F(1.0) - ab1**step
    bc2_sqrt = np.sqrt(_F(1.0) - ab2**step)
    for j in range(7):
        _adam_(ws[j], gw[j], w_m[j], w_v[j], lr, ab1, ab2, aeps, bc1, bc2_sqrt)
        _adam_(bs[j], gb[j], b_m[j], b_v[j], lr, ab1, ab2, aeps, bc1, bc2_sqrt)


def _over_halves(pool, halves, fn, args, at) -> None:
    """fn(*args) with args[at] set to each set of sequences in `halves`, all but the first on
    the pool, at the same time as the first."""

    def call(h):
        return fn(*args[:at], h, *args[at + 1 :])

    later = [pool.submit(call, h) for h in halves[1:]]
    call(halves[0])
    for f in later:
        f.result()


def encoder_step(
    idx,
    states,
    commands,
    labels,
    next_states,
    lengths,
    neg_t,
    neg_start,
    neg_n,
    eps,
    rank_neg,
    perm,
    rank_nda,
    use_nda,
    ws,
    bs,
    gw,
    gb,
    w_m,
    w_v,
    b_m,
    b_v,
    step,
    lr,
    hyper,
    pool=None,
):
    """One stage-1 step on trajectories idx, in place on every parameter and moment.

    Data (numpy views of TrajectoryTensors): states/next_states (N, T, sd), commands (N, T, cd),
    labels (N, T), lengths (N,); neg_t, neg_start, neg_n: every trajectory's failure steps
    (label <= 0.5) listed one trajectory after another, where each starts and how many.
    Draws: eps (B, T_b, k), rank_neg (R, K) uniforms for the negatives' rows, perm (B,) the
    derangement, rank_nda (R', K) for NDA's rows. ws: (W_e, W_ih, W_hh, W_head, W_1, W_2, W_3)
    in nn.Linear/nn.GRU layout, bs the biases alike; gw, gb: arrays alike for the gradients;
    *_m, *_v Adam's moments alike. step: Adam's step number after this one (1-based). hyper:
    float32 [adam beta1, adam beta2, adam eps, beta1 (VIB), MIN_STD, c_pos, c_neg, c_nda,
    c_nda_pos]. pool: a one-worker ThreadPoolExecutor, to run the GRU's sequences in two halves
    at once (the GRU is ~40 % of a navigation step and its loops hold no GIL); None: in turn.
    -> (loss, pos, neg, nda, nda_pos, vib)."""
    lens, start, order, x, xg, sn, lab, ep, gi = _forward_to_gru(
        idx, states, commands, labels, next_states, lengths, eps, ws, bs
    )
    N, H = gi.shape[0], ws[2].shape[1]
    w_hh, b_hh = ws[2], bs[2]
    out = np.empty((N, H), _F)
    rz, n_, ghn = np.empty((N, 2 * H), _F), np.empty((N, H), _F), np.empty((N, H), _F)
    # halves alternate along the longest-first order, so each has about half of the steps
    halves = (order[0::2].copy(), order[1::2].copy()) if pool is not None else (order,)
    f_args = (gi, np.ascontiguousarray(w_hh.T), b_hh, None, lens, start, out, rz, n_, ghn)
    _over_halves(pool, halves, gru_kernels.gru_forward_into, f_args, 3)
    *result, dout = _loss_and_head_grads(
        idx,
        lens,
        start,
        sn,
        lab,
        ep,
        out,
        neg_t,
        neg_start,
        neg_n,
        rank_neg,
        perm,
        rank_nda,
        use_nda,
        ws,
        bs,
        gw,
        gb,
        hyper,
    )
    d_gh, d_gi = np.empty((N, 3 * H), _F), np.empty((N, 3 * H), _F)
    b_args = (dout, out, rz, n_, ghn, w_hh, None, lens, start, d_gh, d_gi)
    _over_halves(pool, halves, gru_kernels.gru_backward_into, b_args, 6)
    # the recurrent and the input-side weight gradients are independent: both at once
    later = pool.submit(_recurrent_grads, lens, start, out, d_gh, gw, gb) if pool else None
    if later is None:
        _recurrent_grads(lens, start, out, d_gh, gw, gb)
    _input_grads(x, xg, d_gi, ws, gw, gb)
    if later is not None:
        later.result()
    _adam_all(ws, bs, gw, gb, w_m, w_v, b_m, b_v, step, lr, hyper)
    return tuple(result)


class FusedEncoderStep:
    """`encoder_step` bound to e_phi, d_psi and a dataset, with a fresh Adam's state.

    Each call draws from `gen` what `pretrain.encoder_loss` draws, in the same order, so the
    fused and the torch stage 1 are the same run for a seed (up to float32 rounding).
    threads: 2 or more runs the GRU's two halves of sequences at once (default: torch's thread
    count, which `--threads` sets)."""

    def __init__(
        self,
        traj_encoder,
        decoder,
        data,
        cfg,
        adam_betas=(0.9, 0.999),
        adam_eps=1e-8,
        threads: int | None = None,
    ):
        gru = traj_encoder.gru
        dec = [m for m in decoder.net if hasattr(m, "weight")]
        if len(dec) != 3:
            raise ValueError("the fused encoder step is written for a 2-hidden-layer decoder")
        weights = [traj_encoder.embed.weight, gru.weight_ih_l0, gru.weight_hh_l0]
        weights += [traj_encoder.head.weight] + [m.weight for m in dec]
        biases = [traj_encoder.embed.bias, gru.bias_ih_l0, gru.bias_hh_l0]
        biases += [traj_encoder.head.bias] + [m.bias for m in dec]
        self.ws = tuple(_np(p) for p in weights)
        self.bs = tuple(_np(p) for p in biases)
        self.gw = tuple(np.empty_like(w) for w in self.ws)
        self.gb = tuple(np.empty_like(b) for b in self.bs)
        self.w_m = tuple(np.zeros_like(w) for w in self.ws)
        self.w_v = tuple(np.zeros_like(w) for w in self.ws)
        self.b_m = tuple(np.zeros_like(b) for b in self.bs)
        self.b_v = tuple(np.zeros_like(b) for b in self.bs)
        self.steps = 0
        # every trajectory's failure steps, for the negatives' sampled t'
        self.lengths = lens = _np(data.lengths)
        valid = np.arange(data.t_max)[None, :] < lens[:, None]
        fail = valid & (data.labels.numpy() <= 0.5)
        self.neg_n = fail.sum(1).astype(np.int64)
        self.neg_start = (np.cumsum(self.neg_n) - self.neg_n).astype(np.int64)
        self.neg_t = np.nonzero(fail)[1].astype(np.int64)
        self.data = (
            _np(data.states),
            _np(data.commands),
            _np(data.labels),
            _np(data.next_states),
            lens,
            self.neg_t,
            self.neg_start,
            self.neg_n,
        )
        self.batch, self.k, self.K = cfg.encoder_batch, cfg.latent_dim, cfg.rpe_pairs_per_step
        self.use_nda = bool(cfg.use_nda)
        c = RPE_COEFS[cfg.rpe_weighting]
        self.hyper = np.array([adam_betas[0], adam_betas[1], adam_eps, cfg.beta1, MIN_STD, *c], _F)
        self.n = data.n
        # with 2+ threads, the GRU's sequences run in two halves at once (encoder_step)
        self.pool = ThreadPoolExecutor(1) if (threads or torch.get_num_threads()) > 1 else None

    def blas_limit(self):
        """A context to run the stage in: with the GRU's halves on two threads, BLAS on one.
        OpenBLAS's idle workers spin for a while after each call and took the core the second
        half needed (in an A/B within one process a step took 10.5 ms so, 9.3 ms with BLAS on
        one thread, 10.3 ms with neither; the matmuls here are too small to gain from two)."""
        if self.pool is None:
            return nullcontext()
        return threadpoolctl.threadpool_limits(limits=1, user_api="blas")

    def close(self) -> None:
        """Stop the GRU's worker thread (if any); the step is not to be called after."""
        if self.pool is not None:
            self.pool.shutdown()
            self.pool = None

    def draws(self, gen: torch.Generator) -> tuple:
        """The step's random numbers, from gen in the torch path's order."""
        idx = torch.randint(0, self.n, (self.batch,), generator=gen).numpy()
        lens = self.lengths[idx]
        eps = torch.randn((len(idx), int(lens.max()), self.k), generator=gen).numpy()
        r_neg = int(lens[self.neg_n[idx] > 0].sum())
        rank_neg = (
            torch.rand(r_neg, self.K, generator=gen).numpy() if r_neg else np.empty((0, self.K), _F)
        )
        perm = np.zeros(len(idx), np.int64)
        rank_nda = np.empty((0, self.K), _F)
        if self.use_nda:
            perm = L.derangement(len(idx), gen).numpy()
            r_nda = int(lens[perm][lens > 0].sum())
            if r_nda:
                rank_nda = torch.rand(r_nda, self.K, generator=gen).numpy()
        return idx, eps, rank_neg, perm, rank_nda

    def __call__(self, gen: torch.Generator, lr: float) -> dict[str, float]:
        """One step at learning rate lr: -> the loss and its terms (encoder_loss' log keys)."""
        idx, eps, rank_neg, perm, rank_nda = self.draws(gen)
        self.steps += 1
        loss, pos, neg, nda, nda_pos, vib = encoder_step(
            idx,
            *self.data,
            eps,
            rank_neg,
            perm,
            rank_nda,
            self.use_nda,
            self.ws,
            self.bs,
            self.gw,
            self.gb,
            self.w_m,
            self.w_v,
            self.b_m,
            self.b_v,
            self.steps,
            _F(lr),
            self.hyper,
            self.pool,
        )
        logs = {"loss": loss, "rpe_pos": pos, "rpe_neg": neg}
        if self.use_nda:
            logs.update(rpe_nda=nda, rpe_nda_pos=nda_pos)
        logs["vib"] = vib
        return logs
