"""Compiled (numba) forward and backward passes of the trajectory encoder's one-layer GRU.

Why: e_phi's GRU runs ~200 sequential steps on a batch of only 16 trajectories, so on a CPU
its cost is per-step overhead, not arithmetic: nn.GRU's autograd records ~20 small ops per
step, and the native forward alone spends ~25 us a step dispatching them. These loops fuse
each step into one pass over the gates (benchmarks/bench_train.py measures the effect), and
skip the padding past each trajectory's length (half of a navigation batch).

Same maths as torch.nn.GRU (gate order r, z, n; n = tanh(W_in x + b_in + r (W_hn h + b_hn))),
except that tanh is Eigen's float32 rational approximation (|error| < 3e-7 over all floats)
because libm's scalar tanh/exp do not vectorize; tests/test_orbit_training.py checks outputs
and gradients against nn.GRU. Float32 only.

Layout: packed, like x[valid] for a (B,T) mask of real steps: sequence b's steps are rows
start[b] .. start[b] + lengths[b] - 1. gi (N,3H) are the input-side gate pre-activations
W_ih x + b_ih, computed outside in one large matmul. Sequences are visited in `order`
(lengths descending), so those still running at step t are a prefix of `order` and their
W_hh products are one matmul.
"""

from __future__ import annotations

import numba
import numpy as np

_F = np.float32
_CLAMP = _F(7.90531110763549805)  # tanh(x) rounds to +-1 in float32 beyond this
_A13, _A11, _A9, _A7, _A5, _A3, _A1 = (
    _F(-2.76076847742355e-16),
    _F(2.00018790482477e-13),
    _F(-8.60467152213735e-11),
    _F(5.12229709037114e-08),
    _F(1.48572235717979e-05),
    _F(6.37261928875436e-04),
    _F(4.89352455891786e-03),
)
_B6, _B4, _B2, _B0 = (
    _F(1.19825839466702e-06),
    _F(1.18534705686654e-04),
    _F(2.26843463243900e-03),
    _F(4.89352518554385e-03),
)
_HALF, _ONE = _F(0.5), _F(1.0)

# error_model="numpy": no ZeroDivisionError check on p / q, which would stop vectorisation.
# nogil: the loops touch no Python objects, so a server thread can run while one trains.
_jit = numba.njit(cache=True, fastmath=True, error_model="numpy", nogil=True)


@numba.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def tanh32(x):
    """tanh by a 13/6 rational polynomial on [-7.9, 7.9] (Eigen's fast float tanh)."""
    x = min(max(x, -_CLAMP), _CLAMP)
    x2 = x * x
    p = ((((((x2 * _A13 + _A11) * x2 + _A9) * x2 + _A7) * x2 + _A5) * x2 + _A3) * x2 + _A1) * x
    q = ((x2 * _B6 + _B4) * x2 + _B2) * x2 + _B0
    return p / q


# Below this many rows the recurrent product is a register-blocked loop, not BLAS: at 1-9 rows
# of a 64-unit GRU, np.dot's sgemm call costs 2-3x the loop (its packing and dispatch are sized
# for large matrices); at 16 rows the two are even. Half of a navigation batch's steps have
# fewer than 9 sequences still running.
SMALL_MM_ROWS = 12


@_jit
def _mm_rows(a, w, out, na, accumulate):
    """out[:na] (+)= a[:na] @ w for a small number of rows na, four rows at a time."""
    K, J = w.shape
    if na >= SMALL_MM_ROWS:
        if accumulate:
            out[:na] += np.dot(a[:na], w)
        else:
            out[:na] = np.dot(a[:na], w)
        return
    i = 0
    while i + 4 <= na:
        o0, o1, o2, o3 = out[i], out[i + 1], out[i + 2], out[i + 3]
        if not accumulate:
            for j in range(J):
                o0[j] = _F(0.0)
                o1[j] = _F(0.0)
                o2[j] = _F(0.0)
                o3[j] = _F(0.0)
        for k in range(K):
            a0, a1, a2, a3 = a[i, k], a[i + 1, k], a[i + 2, k], a[i + 3, k]
            wk = w[k]
            for j in range(J):
                wj = wk[j]
                o0[j] += a0 * wj
                o1[j] += a1 * wj
                o2[j] += a2 * wj
                o3[j] += a3 * wj
        i += 4
    while i < na:
        o = out[i]
        if not accumulate:
            for j in range(J):
                o[j] = _F(0.0)
        for k in range(K):
            aik, wk = a[i, k], w[k]
            for j in range(J):
                o[j] += aik * wk[j]
        i += 1


@_jit
def _n_running(order, lengths, t):
    """How many rows (in `order`) are still inside their sequence at step t."""
    n = 0
    while n < order.shape[0] and lengths[order[n]] > t:
        n += 1
    return n


@_jit
def gru_forward(gi, w_hh_t, b_hh, order, lengths, start):
    """-> out (N,H) hidden states, and what the backward needs: rz (N,2H) gate values r|z,
    n (N,H), ghn (N,H) = W_hn h + b_hn."""
    N, H3 = gi.shape
    H = H3 // 3
    out = np.zeros((N, H), _F)
    rz_s = np.zeros((N, 2 * H), _F)
    n_s = np.zeros((N, H), _F)
    ghn_s = np.zeros((N, H), _F)
    gru_forward_into(gi, w_hh_t, b_hh, order, lengths, start, out, rz_s, n_s, ghn_s)
    return out, rz_s, n_s, ghn_s


@_jit
def gru_forward_into(gi, w_hh_t, b_hh, order, lengths, start, out, rz_s, n_s, ghn_s):
    """gru_forward writing the rows of the sequences in `order` only, into given arrays: two
    threads can run disjoint sets of sequences into the same arrays (the loops hold no GIL)."""
    H3 = gi.shape[1]
    B, H = order.shape[0], H3 // 3
    h = np.zeros((B, H), _F)  # row i is sequence order[i]
    gh = np.zeros((B, H3), _F)
    for t in range(lengths[order[0]] if B else 0):
        na = _n_running(order, lengths, t)
        _mm_rows(h, w_hh_t, gh, na, False)
        for i in range(na):
            row = start[order[i]] + t
            gib, ghi, hi, rz = gi[row], gh[i], h[i], rz_s[row]
            for j in range(2 * H):  # sigmoid(x) = (1 + tanh(x / 2)) / 2
                rz[j] = _HALF + _HALF * tanh32(_HALF * (gib[j] + ghi[j] + b_hh[j]))
            ob, nb, gb = out[row], n_s[row], ghn_s[row]
            for j in range(H):
                ghn = ghi[2 * H + j] + b_hh[2 * H + j]
                n = tanh32(gib[2 * H + j] + rz[j] * ghn)
                hi[j] = n + rz[H + j] * (hi[j] - n)
                ob[j] = hi[j]
                nb[j] = n
                gb[j] = ghn


@_jit
def gru_backward(grad_out, out, rz_s, n_s, ghn_s, w_hh, order, lengths, start):
    """BPTT. -> d_gh (N,3H) gradient wrt W_hh h_{t-1} + b_hh, d_gi (N,3H) wrt W_ih x_t + b_ih."""
    N, H = grad_out.shape
    d_gh = np.zeros((N, 3 * H), _F)
    d_gi = np.zeros((N, 3 * H), _F)
    gru_backward_into(grad_out, out, rz_s, n_s, ghn_s, w_hh, order, lengths, start, d_gh, d_gi)
    return d_gh, d_gi


@_jit
def gru_backward_into(grad_out, out, rz_s, n_s, ghn_s, w_hh, order, lengths, start, d_gh, d_gi):
    """gru_backward for the sequences in `order` only, into given arrays (as gru_forward_into)."""
    H = grad_out.shape[1]
    B = order.shape[0]
    dh = np.zeros((B, H), _F)  # dL/dh_t carried back, row i is sequence order[i]
    dgh_now = np.zeros((B, 3 * H), _F)  # step t's d_gh rows, in `order`, for one matmul
    h0 = np.zeros(H, _F)
    for t in range((lengths[order[0]] if B else 0) - 1, -1, -1):
        na = _n_running(order, lengths, t)
        for i in range(na):
            row = start[order[i]] + t
            g, rz, nv, ghn = grad_out[row], rz_s[row], n_s[row], ghn_s[row]
            hp = out[row - 1] if t > 0 else h0
            dhi, dgh_i, dgh_row, dgi_row = dh[i], dgh_now[i], d_gh[row], d_gi[row]
            for j in range(H):  # h = n + z (h_prev - n)
                d = dhi[j] + g[j]
                r, z, n = rz[j], rz[H + j], nv[j]
                dn = d * (_ONE - z) * (_ONE - n * n)  # d pre-tanh n
                dgh_i[j] = dn * ghn[j] * r * (_ONE - r)  # d pre-sigmoid r
                dgh_i[H + j] = d * (hp[j] - n) * z * (_ONE - z)  # d pre-sigmoid z
                dgh_i[2 * H + j] = dn * r  # d (W_hn h + b_hn)
                dgi_row[2 * H + j] = dn  # d (W_in x + b_in)
                dhi[j] = d * z
            for j in range(3 * H):
                dgh_row[j] = dgh_i[j]
            for j in range(2 * H):  # r and z: W_ih x and W_hh h enter the same pre-activation
                dgi_row[j] = dgh_i[j]
        _mm_rows(dgh_now, w_hh, dh, na, True)
