"""Compiled (numba) IQL steps for the CPU, one call per gradient step: the value step (gather,
forward, backward, Adam and the target update of twin Q + V) and the policy step once e_eta is
frozen (AWR on the cached embeddings, then Adam).

Why: stage 2's networks are tiny (4 -> 64 -> 64 -> 4 in navigation), so a torch step is ~250
small ops (gathers, dropout, baddbmm, autograd, fused Adam, lerp) whose dispatch costs several
times their arithmetic: ~0.8 ms of a ~4 ms step was matmul kernels. Here the ~30 matmuls go to
BLAS (np.dot) and everything else is plain loops (benchmarks/bench_train.py measures it).

Same maths as `pretrain.iql_losses` + one fused torch Adam over V and Q + `soft_update`:
- L_V = mean |tau - 1(u < 0)| u^2, u = min(Q1', Q2')(s, a) - V(s), Q' the target network;
- L_Q = mean (Q1(s, a) - y)^2 + mean (Q2(s, a) - y)^2, y = r + gamma (1 - done) V(s');
- V(s') and Q' are held fixed; V(s) and V(s') share one forward (one dropout draw over both);
- the networks are in training mode, the target network included, as in the torch path;
- Adam as torch's (bias-corrected, eps outside the square root, no weight decay), one step
  counter for all parameters, then Q' <- Q' + tau (Q - Q').
tests/test_iql_kernel.py checks losses, gradients and updated weights against the torch path
with the same dropout masks.

What differs: the dropout masks come from numba's generator (seeded once per stage from
torch's global generator, where SparseDropout draws from), so a run is deterministic for its
seed but not the torch path's numbers; and float32 sums run in another order.

`joint_policy_step` is `pretrain.policy_step_loss` without a cache (pi and e_eta together on
each sampled step's window of (s, x): e_eta's factor MLP, the product of the window's Gaussians,
beta3's VIB, AWR) plus Adam with each group's learning rate. It runs the factor MLP on the
window rows that exist only (the torch path evaluates the padding before t = 0 and masks it
out), and keeps its Adam moments in the torch optimiser's state. `policy_step` is the same loss
on a cached conditioning once e_eta is frozen, carrying on those moments and the step count.

Parameters are numpy views of the torch tensors (`Tensor.numpy()` shares memory), so the
modules hold the trained weights when the stage ends; nothing is copied back.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

_F = np.float32
_jit = numba.njit(cache=True, fastmath=True, error_model="numpy", nogil=True)


@_jit
def seed(s):
    """Seed numba's generator (per thread) for the dropout draws."""
    np.random.seed(s)


@_jit
def _dropout_(h, p, scale):
    """In place: zero each element with probability p (positions by geometric gaps, as
    SparseDropout), scale the rest by 1 / (1 - p)."""
    if p <= 0.0:  # (scale is 1)
        return
    flat = h.reshape(-1)
    n = flat.shape[0]
    for i in range(n):
        flat[i] *= scale
    pos = np.random.geometric(p) - 1
    while pos < n:
        flat[pos] = _F(0.0)
        pos += np.random.geometric(p)


@_jit
def _relu_(z):
    flat = z.reshape(-1)
    for i in range(flat.shape[0]):
        if flat[i] < 0:
            flat[i] = _F(0.0)


@_jit
def _keep_grad_(dh, h, scale):
    """dh *= d drop(relu(z)) / dz, read off the forward output h: scale where h > 0 (kept and
    positive), else 0 (relu off or dropped)."""
    fd, fh = dh.reshape(-1), h.reshape(-1)
    for i in range(fd.shape[0]):
        fd[i] = fd[i] * scale if fh[i] > 0 else _F(0.0)


@_jit
def _sigmoid_(x):
    flat = x.reshape(-1)
    for i in range(flat.shape[0]):
        flat[i] = _F(1.0) / (_F(1.0) + np.exp(-flat[i]))


@_jit
def _add_bias(z, b):
    for i in range(z.shape[0]):
        for j in range(z.shape[1]):
            z[i, j] += b[j]


@_jit
def _col_sum(g, out):
    out[:] = 0
    for i in range(g.shape[0]):
        for j in range(g.shape[1]):
            out[j] += g[i, j]


@_jit
def _q_forward(x, w1, b1, w2, b2, w3, b3, p, scale, sigmoid):
    """Twin Q (2-member ensemble; w (2, in, out), b (2, 1, out)) in training mode.
    -> q (2, B, A) and the post-dropout hidden layers (2, B, H) x 2."""
    B = x.shape[0]
    H, A = w1.shape[2], w3.shape[2]
    h1 = np.empty((2, B, H), _F)
    h2 = np.empty((2, B, H), _F)
    q = np.empty((2, B, A), _F)
    for e in range(2):
        h1[e] = np.dot(x, w1[e])
        _add_bias(h1[e], b1[e, 0])
    _relu_(h1)
    _dropout_(h1, p, scale)
    for e in range(2):
        h2[e] = np.dot(h1[e], w2[e])
        _add_bias(h2[e], b2[e, 0])
    _relu_(h2)
    _dropout_(h2, p, scale)
    for e in range(2):
        q[e] = np.dot(h2[e], w3[e])
        _add_bias(q[e], b3[e, 0])
    if sigmoid:
        _sigmoid_(q)
    return q, h1, h2


@_jit
def _mlp_forward(x, ws, bs, p, scale):
    """mlp() in training mode (nn.Linear layout, w (out, in)): Linear, ReLU, dropout, Linear,
    ReLU, dropout, Linear. -> output and the two post-dropout hidden layers."""
    h1 = np.dot(x, ws[0].T)
    _add_bias(h1, bs[0])
    _relu_(h1)
    _dropout_(h1, p, scale)
    h2 = np.dot(h1, ws[1].T)
    _add_bias(h2, bs[1])
    _relu_(h2)
    _dropout_(h2, p, scale)
    out = np.dot(h2, ws[2].T)
    _add_bias(out, bs[2])
    return out, h1, h2


@_jit
def _mlp_backward(dout, x, h1, h2, ws, gw, gb, scale):
    """Weight gradients of _mlp_forward's rows for output gradients dout, into gw, gb.
    -> the gradient wrt the first layer's pre-activation (dx = that @ ws[0])."""
    gw[2][:] = np.dot(dout.T, h2)
    _col_sum(dout, gb[2])
    dh = np.dot(dout, ws[2])
    _keep_grad_(dh, h2, scale)
    gw[1][:] = np.dot(dh.T, h1)
    _col_sum(dh, gb[1])
    dh1 = np.dot(dh, ws[1])
    _keep_grad_(dh1, h1, scale)
    gw[0][:] = np.dot(dh1.T, x)
    _col_sum(dh1, gb[0])
    return dh1


@_jit
def _gather(table, b, t, out, col):
    """out[i, col:col + d] = table[b[i], t[i]]."""
    d = table.shape[2]
    for i in range(b.shape[0]):
        src = table[b[i], t[i]]
        for j in range(d):
            out[i, col + j] = src[j]


@_jit
def _adam_(p, g, m, v, lr, b1, b2, eps, bc1, bc2_sqrt):
    fp, fg, fm, fv = p.reshape(-1), g.reshape(-1), m.reshape(-1), v.reshape(-1)
    step = lr / bc1
    for i in range(fp.shape[0]):
        gi = fg[i]
        fm[i] = b1 * fm[i] + (_F(1.0) - b1) * gi
        fv[i] = b2 * fv[i] + (_F(1.0) - b2) * gi * gi
        fp[i] -= step * fm[i] / (np.sqrt(fv[i]) / bc2_sqrt + eps)


@_jit
def _lerp_(target, source, tau):
    ft, fs = target.reshape(-1), source.reshape(-1)
    for i in range(ft.shape[0]):
        ft[i] += tau * (fs[i] - ft[i])


@_jit
def iql_step(
    b,
    t,
    states,
    next_states,
    actions,
    rewards,
    terminals,
    lengths,
    cond,
    cond_per_step,
    q,
    qt,
    vw,
    vb,
    q_m,
    q_v,
    vw_m,
    vw_v,
    vb_m,
    vb_v,
    step,
    hyper,
    sigmoid,
):
    """One IQL gradient step on the sampled steps (b, t), in place on every array.

    Data (numpy views of TrajectoryTensors): states/next_states (N, T, sd), actions (N, T)
    int64, rewards/terminals (N, T), lengths (N,); cond (N, Tc, k): the value conditioning per
    step (cond_per_step: s_t sees cond[b, t], s_{t+1} cond[b, min(t + 1, len - 1)]) or one row
    per trajectory (Tc = 1).
    q, qt: (w1, b1, w2, b2, w3, b3) of Q and Q' (EnsembleLinear layout); vw (w1, w2, w3) and
    vb (b1, b2, b3) of V (nn.Linear layout: w (out, in)); *_m, *_v: Adam's moments, alike.
    step: Adam's step number after this one (1-based). hyper: float32 [lr, adam beta1,
    adam beta2, adam eps, gamma, expectile, tau, dropout p].
    -> (L_V, L_Q)."""
    lr, ab1, ab2, eps = hyper[0], hyper[1], hyper[2], hyper[3]
    gamma, expectile, tau, p = hyper[4], hyper[5], hyper[6], hyper[7]
    scale = _F(1.0) / (_F(1.0) - p)
    B, sd, k = b.shape[0], states.shape[2], cond.shape[2]
    d = sd + k

    # inputs [s, c] for s_t (rows 0..B-1) and s_{t+1} (rows B..2B-1), one array for V
    x = np.empty((2 * B, d), _F)
    tn = np.empty(B, np.int64)
    tc = np.zeros(B, np.int64)
    for i in range(B):
        tn[i] = min(t[i] + 1, lengths[b[i]] - 1)
    _gather(states, b, t, x[:B], 0)
    _gather(next_states, b, t, x[B:], 0)
    if cond_per_step:
        _gather(cond, b, t, x[:B], sd)
        _gather(cond, b, tn, x[B:], sd)
    else:
        _gather(cond, b, tc, x[:B], sd)
        _gather(cond, b, tc, x[B:], sd)
    xs = x[:B]

    # targets: min of Q' at the taken action; V(s')
    q_tgt_all, _, _ = _q_forward(xs, qt[0], qt[1], qt[2], qt[3], qt[4], qt[5], p, scale, sigmoid)
    vout, vh1, vh2 = _mlp_forward(x, vw, vb, p, scale)  # (2B, 1)
    if sigmoid:
        _sigmoid_(vout)
    qo, qh1, qh2 = _q_forward(xs, q[0], q[1], q[2], q[3], q[4], q[5], p, scale, sigmoid)

    # losses and their gradients wrt V(s) and Q(s, a)
    dv = np.zeros((B, 1), _F)
    dq = np.zeros((2, B, q[4].shape[2]), _F)
    lv, lq = 0.0, 0.0
    inv_b = _F(1.0) / _F(B)
    for i in range(B):
        a = actions[b[i], t[i]]
        qt_a = min(q_tgt_all[0, i, a], q_tgt_all[1, i, a])
        vs = vout[i, 0]
        u = qt_a - vs
        w = _F(1.0) - expectile if u < 0 else expectile
        lv += w * u * u
        g = _F(-2.0) * w * u * inv_b
        dv[i, 0] = g * vs * (_F(1.0) - vs) if sigmoid else g
        y = rewards[b[i], t[i]] + gamma * (_F(1.0) - terminals[b[i], t[i]]) * vout[B + i, 0]
        for e in range(2):
            qe = qo[e, i, a]
            lq += (qe - y) * (qe - y)
            g = _F(2.0) * (qe - y) * inv_b
            dq[e, i, a] = g * qe * (_F(1.0) - qe) if sigmoid else g

    # backward: V (rows of s_t only; V(s') is a target)
    gvw = (np.empty_like(vw[0]), np.empty_like(vw[1]), np.empty_like(vw[2]))
    gvb = (np.empty_like(vb[0]), np.empty_like(vb[1]), np.empty_like(vb[2]))
    _mlp_backward(dv, xs, vh1[:B], vh2[:B], vw, gvw, gvb, scale)

    # backward: Q, member by member, as an mlp() whose weights (out, in) are the transposed
    # views of EnsembleLinear's (in, out)
    gq = (
        np.empty_like(q[0]),
        np.empty_like(q[1]),
        np.empty_like(q[2]),
        np.empty_like(q[3]),
        np.empty_like(q[4]),
        np.empty_like(q[5]),
    )
    for e in range(2):
        _mlp_backward(
            dq[e],
            xs,
            qh1[e],
            qh2[e],
            (q[0][e].T, q[2][e].T, q[4][e].T),
            (gq[0][e].T, gq[2][e].T, gq[4][e].T),
            (gq[1][e, 0], gq[3][e, 0], gq[5][e, 0]),
            scale,
        )

    # Adam (one step counter over V and Q, as the one torch optimiser), then the target update
    bc1 = _F(1.0) - ab1**step
    bc2_sqrt = np.sqrt(_F(1.0) - ab2**step)
    for j in range(3):
        _adam_(vw[j], gvw[j], vw_m[j], vw_v[j], lr, ab1, ab2, eps, bc1, bc2_sqrt)
        _adam_(vb[j], gvb[j], vb_m[j], vb_v[j], lr, ab1, ab2, eps, bc1, bc2_sqrt)
    for j in range(6):
        _adam_(q[j], gq[j], q_m[j], q_v[j], lr, ab1, ab2, eps, bc1, bc2_sqrt)
        _lerp_(qt[j], q[j], tau)
    return lv * inv_b, lq * inv_b


@_jit
def _awr_loss_grad(logits, actions, flat_b, flat_t, i, weights, inv_b):
    """AWR's weighted log-likelihood on a batch of logits (B, A) for the real steps i:
    (sum_r -w_r log softmax(logits_r)[a_r], its gradient wrt the logits times inv_b).
    d(-w log softmax_a) / d logits = w (softmax - onehot(a))."""
    B, A = logits.shape
    dlogits = np.empty_like(logits)
    loss = 0.0
    for r in range(B):
        a = actions[flat_b[i[r]], flat_t[i[r]]]
        w = weights[i[r]]
        mx = logits[r, 0]
        for j in range(1, A):
            mx = max(mx, logits[r, j])
        tot = _F(0.0)
        for j in range(A):
            dlogits[r, j] = np.exp(logits[r, j] - mx)
            tot += dlogits[r, j]
        loss -= w * (logits[r, a] - mx - np.log(tot))
        for j in range(A):
            dlogits[r, j] = w * inv_b * dlogits[r, j] / tot
        dlogits[r, a] -= w * inv_b
    return loss, dlogits


@_jit
def policy_step(
    i, flat_b, flat_t, states, actions, cond, weights, ws, bs, w_m, w_v, b_m, b_v, step, lr, hyper
):
    """One AWR step of pi on cached conditioning (the policy stage after e_eta is frozen):
    L = -mean_i w_i log pi(a_i | s_i, c_i), then Adam at learning rate lr.

    i (B,): indices of real steps; flat_b/flat_t (M,) their (trajectory, time); cond (M, k) and
    weights (M,) per real step; ws, bs: pi's mlp (nn.Linear layout); w_m .. b_v: Adam's
    moments; step: Adam's step number after this one; hyper: float32 [adam beta1, adam beta2,
    adam eps, dropout p]. -> L."""
    ab1, ab2, eps, p = hyper[0], hyper[1], hyper[2], hyper[3]
    scale = _F(1.0) / (_F(1.0) - p)
    B, sd, k = i.shape[0], states.shape[2], cond.shape[1]
    x = np.empty((B, sd + k), _F)
    for r in range(B):
        b, t = flat_b[i[r]], flat_t[i[r]]
        for j in range(sd):
            x[r, j] = states[b, t, j]
        for j in range(k):
            x[r, sd + j] = cond[i[r], j]
    logits, h1, h2 = _mlp_forward(x, ws, bs, p, scale)
    inv_b = _F(1.0) / _F(B)
    loss, dlogits = _awr_loss_grad(logits, actions, flat_b, flat_t, i, weights, inv_b)
    gw = (np.empty_like(ws[0]), np.empty_like(ws[1]), np.empty_like(ws[2]))
    gb = (np.empty_like(bs[0]), np.empty_like(bs[1]), np.empty_like(bs[2]))
    _mlp_backward(dlogits, x, h1, h2, ws, gw, gb, scale)
    bc1 = _F(1.0) - ab1**step
    bc2_sqrt = np.sqrt(_F(1.0) - ab2**step)
    for j in range(3):
        _adam_(ws[j], gw[j], w_m[j], w_v[j], lr, ab1, ab2, eps, bc1, bc2_sqrt)
        _adam_(bs[j], gb[j], b_m[j], b_v[j], lr, ab1, ab2, eps, bc1, bc2_sqrt)
    return loss * inv_b


@_jit
def _softplus(x):
    """torch's F.softplus (beta 1, threshold 20)."""
    return x if x > _F(20.0) else np.log1p(np.exp(x))


@_jit
def joint_policy_step(
    i,
    flat_b,
    flat_t,
    states,
    commands,
    actions,
    weights,
    window,
    pws,
    pbs,
    hws,
    hbs,
    w_m,
    w_v,
    b_m,
    b_v,
    step,
    lr_pi,
    lr_hist,
    hyper,
):
    """One joint step of pi and e_eta (the policy stage's first `history_encoder_steps`):
    `pretrain.policy_step_loss` without a cache, then Adam with each group's learning rate.

    e_eta's factor MLP runs on the window rows that are real (t - W < i <= t, i >= 0) only:
    the padded ones the torch path evaluates and then masks out of the product change nothing.
    i (B,): indices of real steps; flat_b/flat_t (M,); states (N, T, sd), commands (N, T, cd),
    actions (N, T); weights (M,) AWR weights; pws/pbs, hws/hbs: pi's and e_eta's factor mlp
    (nn.Linear layout); w_m .. b_v: Adam's moments of (pi's then e_eta's) weights and biases;
    step: Adam's step number after this one; hyper: float32 [adam beta1, adam beta2, adam eps,
    pi's dropout p, beta3, MIN_STD]. -> (loss, AWR term, VIB term)."""
    ab1, ab2, eps, p, beta3, min_std = hyper[0], hyper[1], hyper[2], hyper[3], hyper[4], hyper[5]
    scale = _F(1.0) / (_F(1.0) - p)
    B, sd, cd, W = i.shape[0], states.shape[2], commands.shape[2], window
    k = hws[2].shape[0] // 2
    # the real window rows, sample by sample in window order
    first = np.empty(B + 1, np.int64)
    first[0] = 0
    for r in range(B):
        first[r + 1] = first[r] + min(W, flat_t[i[r]] + 1)
    R = first[B]
    x = np.empty((R, sd + cd), _F)
    for r in range(B):
        b, t = flat_b[i[r]], flat_t[i[r]]
        for q in range(first[r + 1] - first[r]):
            u = t - (first[r + 1] - first[r]) + 1 + q
            row = x[first[r] + q]
            for j in range(sd):
                row[j] = states[b, u, j]
            for j in range(cd):
                row[sd + j] = commands[b, u, j]
    fo, fh1, fh2 = _mlp_forward(x, hws, hbs, _F(0.0), _F(1.0))  # (R, 2k): [mu, pre-std]
    # product of the window's Gaussians, VIB, the policy's input
    mean = np.empty((B, k), _F)
    std = np.empty((B, k), _F)
    tot = np.empty((B, k), _F)
    clamped = np.zeros((B, k), np.bool_)
    xp = np.empty((B, sd + k), _F)
    vib = 0.0
    for r in range(B):
        b, t = flat_b[i[r]], flat_t[i[r]]
        for j in range(sd):
            xp[r, j] = states[b, t, j]
        for c in range(k):
            sp, sm = _F(0.0), _F(0.0)
            for q in range(first[r], first[r + 1]):
                sw = _softplus(fo[q, k + c]) + min_std
                prec = _F(1.0) / (sw * sw)
                sp += prec
                sm += prec * fo[q, c]
            if sp < _F(1e-8):
                sp = _F(1e-8)
                clamped[r, c] = True
            tot[r, c] = sp
            mean[r, c] = sm / sp
            std[r, c] = _F(1.0) / np.sqrt(sp)
            xp[r, sd + c] = mean[r, c]
            var = std[r, c] * std[r, c]
            vib += _F(0.5) * (var + mean[r, c] * mean[r, c] - _F(1.0) - np.log(var))
    inv_b = _F(1.0) / _F(B)
    vib *= inv_b
    # AWR on pi(a | s, mean)
    logits, h1, h2 = _mlp_forward(xp, pws, pbs, p, scale)
    awr, dlogits = _awr_loss_grad(logits, actions, flat_b, flat_t, i, weights, inv_b)
    awr *= inv_b
    gpw = (np.empty_like(pws[0]), np.empty_like(pws[1]), np.empty_like(pws[2]))
    gpb = (np.empty_like(pbs[0]), np.empty_like(pbs[1]), np.empty_like(pbs[2]))
    dh = _mlp_backward(dlogits, xp, h1, h2, pws, gpw, gpb, scale)
    d_mean = np.dot(dh, np.ascontiguousarray(pws[0][:, sd:]))  # (B, k): wrt pi's conditioning
    # back through the product of Gaussians to each factor's [mu, pre-std]
    dfo = np.zeros_like(fo)
    c3 = beta3 * inv_b
    for r in range(B):
        for c in range(k):
            dm = d_mean[r, c] + c3 * mean[r, c]
            ds = c3 * (std[r, c] - _F(1.0) / std[r, c])
            sp = tot[r, c]
            d_tot = (
                _F(0.0)
                if clamped[r, c]
                else -dm * mean[r, c] / sp - _F(0.5) * ds / (sp * np.sqrt(sp))
            )
            for q in range(first[r], first[r + 1]):
                pre = fo[q, k + c]
                sw = _softplus(pre) + min_std
                prec = _F(1.0) / (sw * sw)
                dfo[q, c] = dm * prec / sp
                d_prec = dm * fo[q, c] / sp + d_tot
                sig = _F(1.0) if pre > _F(20.0) else _F(1.0) / (_F(1.0) + np.exp(-pre))
                dfo[q, k + c] = d_prec * _F(-2.0) * prec / sw * sig
    ghw = (np.empty_like(hws[0]), np.empty_like(hws[1]), np.empty_like(hws[2]))
    ghb = (np.empty_like(hbs[0]), np.empty_like(hbs[1]), np.empty_like(hbs[2]))
    _mlp_backward(dfo, x, fh1, fh2, hws, ghw, ghb, _F(1.0))
    bc1 = _F(1.0) - ab1**step
    bc2_sqrt = np.sqrt(_F(1.0) - ab2**step)
    for j in range(3):
        _adam_(pws[j], gpw[j], w_m[j], w_v[j], lr_pi, ab1, ab2, eps, bc1, bc2_sqrt)
        _adam_(pbs[j], gpb[j], b_m[j], b_v[j], lr_pi, ab1, ab2, eps, bc1, bc2_sqrt)
        _adam_(hws[j], ghw[j], w_m[3 + j], w_v[3 + j], lr_hist, ab1, ab2, eps, bc1, bc2_sqrt)
        _adam_(hbs[j], ghb[j], b_m[3 + j], b_v[3 + j], lr_hist, ab1, ab2, eps, bc1, bc2_sqrt)
    return awr + beta3 * vib, awr, vib


def supports(data) -> bool:
    """Whether the kernels can train on `data` (TrajectoryTensors): they read CPU float32
    tensors through numpy views."""
    return data.states.device.type == "cpu" and data.states.dtype == torch.float32


def _np(t):
    """A numpy view of a CPU float32/int64 tensor (shares memory), contiguous."""
    if not t.is_contiguous():
        raise ValueError("the fused IQL step needs contiguous tensors")
    return t.detach().numpy()


def _adam_state(params, optimizer=None) -> tuple[tuple, tuple, int]:
    """Adam's first and second moments for `params`, and its step count: numpy views of a
    torch Adam's own state where `optimizer` has one for a parameter (so it carries on), else
    zeros (a fresh Adam)."""
    first, second, step = [], [], 0
    for p in params:
        st = optimizer.state.get(p, {}) if optimizer is not None else {}
        if st:
            first.append(_np(st["exp_avg"]))
            second.append(_np(st["exp_avg_sq"]))
            step = int(st["step"])
        else:
            first.append(np.zeros_like(_np(p)))
            second.append(np.zeros_like(_np(p)))
    return tuple(first), tuple(second), step


def _seed_from_torch(dropout_seed: int | None) -> None:
    """Seed the kernels' dropout draws: dropout_seed, or one draw from torch's global generator
    (where SparseDropout takes its masks from) when None."""
    if dropout_seed is None:
        dropout_seed = int(torch.randint(0, 2**31 - 1, (1,)).item())
    seed(int(dropout_seed))


class FusedValueStep:
    """`iql_step` bound to one agent, dataset and conditioning table, with its Adam state.

    agent.q / agent.q_target / agent.v are updated in place (their parameters are shared with
    the numpy views), so after the stage the modules hold the trained weights."""

    def __init__(
        self,
        q,
        q_target,
        v,
        data,
        cond_table,
        cond_per_step: bool,
        cfg,
        dropout_seed: int | None = None,
        adam_betas: tuple[float, float] = (0.9, 0.999),
        adam_eps: float = 1e-8,
    ):
        layers = [m for m in q.net if hasattr(m, "weight")]
        t_layers = [m for m in q_target.net if hasattr(m, "weight")]
        v_layers = [m for m in v.v if hasattr(m, "weight")]
        q_params = [p for m in layers for p in (m.weight, m.bias)]
        self.q = tuple(_np(p) for p in q_params)
        self.qt = tuple(_np(p) for m in t_layers for p in (m.weight, m.bias))
        self.vw = tuple(_np(m.weight) for m in v_layers)
        self.vb = tuple(_np(m.bias) for m in v_layers)
        self.q_m, self.q_v, _ = _adam_state(q_params)
        self.vw_m, self.vw_v, _ = _adam_state([m.weight for m in v_layers])
        self.vb_m, self.vb_v, _ = _adam_state([m.bias for m in v_layers])
        table = cond_table if cond_per_step else cond_table[:, None, :]
        self.data = (
            _np(data.states),
            _np(data.next_states),
            _np(data.actions),
            _np(data.value_rewards),
            _np(data.terminals),
            _np(data.lengths),
            np.ascontiguousarray(_np(table.contiguous()), dtype=_F),  # no copy if float32
            bool(cond_per_step),
        )
        self.hyper = np.array(
            [
                cfg.lr,
                adam_betas[0],
                adam_betas[1],
                adam_eps,
                cfg.gamma,
                cfg.expectile,
                cfg.target_tau,
                cfg.value_dropout,
            ],
            _F,
        )
        self.sigmoid = bool(cfg.value_sigmoid)
        self.steps = 0
        _seed_from_torch(dropout_seed)

    def __call__(self, b, t) -> tuple[float, float]:
        """One gradient step on the steps (b, t) (int64 tensors): -> (L_V, L_Q)."""
        self.steps += 1
        return iql_step(
            _np(b),
            _np(t),
            *self.data,
            self.q,
            self.qt,
            self.vw,
            self.vb,
            self.q_m,
            self.q_v,
            self.vw_m,
            self.vw_v,
            self.vb_m,
            self.vb_v,
            self.steps,
            self.hyper,
            self.sigmoid,
        )


class FusedPolicyStep:
    """`policy_step` bound to pi, the dataset, a frozen conditioning cache and the AWR weights.

    optimizer: the torch Adam that trained pi so far (the joint e_eta phase); its moments and
    step count carry on here (shared memory), as if it kept stepping. None: a fresh Adam."""

    def __init__(
        self,
        policy,
        data,
        cache,
        weights,
        cfg,
        dropout_seed: int | None = None,
        optimizer=None,
        adam_betas: tuple[float, float] = (0.9, 0.999),
        adam_eps: float = 1e-8,
    ):
        layers = [m for m in policy.net if hasattr(m, "weight")]
        self.ws = tuple(_np(m.weight) for m in layers)
        self.bs = tuple(_np(m.bias) for m in layers)
        self.w_m, self.w_v, w_step = _adam_state([m.weight for m in layers], optimizer)
        self.b_m, self.b_v, b_step = _adam_state([m.bias for m in layers], optimizer)
        self.steps = max(w_step, b_step)
        self.data = (
            _np(data.flat_b),
            _np(data.flat_t),
            _np(data.states),
            _np(data.actions),
            np.ascontiguousarray(_np(cache.detach().contiguous())),
            np.ascontiguousarray(_np(weights.detach().contiguous())),
        )
        self.hyper = np.array([adam_betas[0], adam_betas[1], adam_eps, cfg.policy_dropout], _F)
        _seed_from_torch(dropout_seed)

    def __call__(self, i, lr: float) -> float:
        """One step on the real steps i (int64 tensor) at learning rate lr: -> the AWR loss."""
        self.steps += 1
        return policy_step(
            _np(i),
            *self.data,
            self.ws,
            self.bs,
            self.w_m,
            self.w_v,
            self.b_m,
            self.b_v,
            self.steps,
            _F(lr),
            self.hyper,
        )


def _torch_adam_state(optimizer, params) -> None:
    """Give `optimizer` (a torch Adam) its state for `params` where it has none yet, as its
    first step would (zero moments, step 0), so that a kernel can step it in place."""
    for p in params:
        if not optimizer.state.get(p):
            fused = bool(optimizer.defaults.get("fused"))
            optimizer.state[p] = {
                "step": torch.zeros((), dtype=torch.float32)
                if fused
                else torch.tensor(0.0, dtype=torch.float32),
                "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format),
            }


class FusedJointStep:
    """`joint_policy_step` bound to pi, e_eta, the dataset and the AWR weights.

    Its Adam moments are the torch optimiser's own state tensors (created here if it has none,
    shared memory) and their step counts are kept up to date, so `FusedPolicyStep` (or torch)
    carries on from them when the joint phase ends, as it would from torch's joint steps."""

    def __init__(
        self,
        policy,
        hist_encoder,
        data,
        weights,
        cfg,
        optimizer,
        dropout_seed: int | None = None,
        adam_betas: tuple[float, float] = (0.9, 0.999),
        adam_eps: float = 1e-8,
    ):
        from interface.orbit.networks import MIN_STD

        p_layers = [m for m in policy.net if hasattr(m, "weight")]
        h_layers = [m for m in hist_encoder.factor if hasattr(m, "weight")]
        if len(p_layers) != 3 or len(h_layers) != 3:
            raise ValueError("the fused joint step is written for 2-hidden-layer MLPs")
        weights_ = [m.weight for m in p_layers + h_layers]
        biases = [m.bias for m in p_layers + h_layers]
        self._params = weights_ + biases
        _torch_adam_state(optimizer, self._params)
        self._steps = [optimizer.state[p]["step"] for p in self._params]
        self.pws = tuple(_np(m.weight) for m in p_layers)
        self.pbs = tuple(_np(m.bias) for m in p_layers)
        self.hws = tuple(_np(m.weight) for m in h_layers)
        self.hbs = tuple(_np(m.bias) for m in h_layers)
        self.w_m, self.w_v, w_step = _adam_state(weights_, optimizer)
        self.b_m, self.b_v, b_step = _adam_state(biases, optimizer)
        self.steps = max(w_step, b_step)
        self.data = (
            _np(data.flat_b),
            _np(data.flat_t),
            _np(data.states),
            _np(data.commands),
            _np(data.actions),
            np.ascontiguousarray(_np(weights.detach().contiguous())),
            int(cfg.history_window),
        )
        self.hyper = np.array(
            [adam_betas[0], adam_betas[1], adam_eps, cfg.policy_dropout, cfg.beta3, MIN_STD], _F
        )
        _seed_from_torch(dropout_seed)

    def __call__(self, i, lr_pi: float, lr_hist: float) -> tuple[float, float, float]:
        """One step on the real steps i (int64 tensor) at each group's learning rate:
        -> (loss, AWR term, e_eta's VIB term)."""
        self.steps += 1
        out = joint_policy_step(
            _np(i),
            *self.data,
            self.pws,
            self.pbs,
            self.hws,
            self.hbs,
            self.w_m,
            self.w_v,
            self.b_m,
            self.b_v,
            self.steps,
            _F(lr_pi),
            _F(lr_hist),
            self.hyper,
        )
        for st in self._steps:
            st.fill_(self.steps)
        return out
