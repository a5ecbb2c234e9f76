"""The per-step loops of the time-major GRU (networks._TimeMajorGRU, hidden sizes above
COMPILED_GRU_MAX_HIDDEN: the lander's and pushing's H = 512) in numba, calling torch's own MKL
sgemm for each step's recurrent matmul.

Why: at H = 512 each step's matmul on the few sequences still running is the arithmetic, but
in torch ops every step also pays ~10 small elementwise ops and the Python between them. Here
a step is one sgemm plus one compiled pass over its gates: the lander's between-episode update
1.10-1.14x faster (benchmarks/bench_gru_loops.py, results/train/README.md). The matmuls go to
the same MKL torch uses (its exported Fortran `sgemm_`) so that no second BLAS with its own
spinning thread pool shares the process (OpenBLAS's idle workers slowed MKL's 2-thread calls
in a probe: the same README).

`available()` is False where torch has no MKL (other platforms, other builds): the caller then
keeps the torch loop. Float32 only. Same maths as the torch loop, in the same order of
operations except that the gates are computed per element (equal to float rounding;
tests/test_gru_time_major.py compares both with nn.GRU).

Layout (time-major, as in _TimeMajorGRU): step t's rows are offs[t] .. offs[t] + active[t] - 1,
and the sequences still running at t + 1 are the first active[t + 1] of step t's.
"""

from __future__ import annotations

import ctypes
import os

import numba
import numpy as np
import torch

from interface.orbit.gru_kernels import _HALF, tanh32


def _load_sgemm():
    """torch's MKL sgemm_ (Fortran interface, 32-bit ints) as a ctypes function, or None
    where torch has no MKL or its sgemm_ does not compute a small product right (e.g. a build
    with 64-bit integers, which would misread these arguments)."""
    if not torch.backends.mkl.is_available():
        return None
    try:
        lib = ctypes.CDLL(os.path.join(os.path.dirname(torch.__file__), "lib", "libtorch_cpu.so"))
        fn = ctypes.CFUNCTYPE(None, *[ctypes.c_void_p] * 13)(("sgemm_", lib))
    except (OSError, AttributeError):
        return None
    # probe: column-major C (3 x 2) = A (3 x 4) B (4 x 2), against numpy
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((4, 3), np.float32), rng.standard_normal((2, 4), np.float32)
    c = np.zeros((2, 3), np.float32)  # row-major (2, 3) is column-major (3, 2)
    ints = np.array([3, 2, 4, 3, 4, 3], np.int32)  # m, n, k, lda, ldb, ldc
    flts, chars = np.array([1.0, 0.0], np.float32), np.frombuffer(b"NN", np.uint8).copy()
    ip, fp, cp = ints.ctypes.data, flts.ctypes.data, chars.ctypes.data
    fn(cp, cp, ip, ip + 4, ip + 8, fp, a.ctypes.data, ip + 12, b.ctypes.data, ip + 16,
       fp + 4, c.ctypes.data, ip + 20)  # fmt: skip
    return fn if np.allclose(c, b @ a, atol=1e-5) else None


_sgemm = _load_sgemm()


def available() -> bool:
    """Whether the compiled loops can run (torch links MKL and exports its sgemm_)."""
    return _sgemm is not None


if _sgemm is not None:
    # Not cached to disk: the sgemm_ address is baked into the compiled code and differs
    # between processes. Compiling both loops takes a few seconds, once per process.
    _jit = numba.njit(cache=False, fastmath=True, error_model="numpy", nogil=True)

    @_jit
    def _gemm(ta, tb, m, n, k, a_ptr, lda, b_ptr, ldb, beta, c_ptr, ldc, ints, flts, chars):
        """Column-major C (m x n) = op(A) op(B) + beta C through sgemm_ (ta, tb: 0 = "N",
        1 = "T"); ints (6,) int32, flts (2,) float32 and chars = b"NT" hold the by-reference
        scalars."""
        ints[0], ints[1], ints[2], ints[3], ints[4], ints[5] = m, n, k, lda, ldb, ldc
        flts[0], flts[1] = 1.0, beta
        ip, fp, cp = ints.ctypes.data, flts.ctypes.data, chars.ctypes.data
        _sgemm(cp + ta, cp + tb, ip, ip + 4, ip + 8, fp, a_ptr, ip + 12, b_ptr, ip + 16,
               fp + 4, c_ptr, ip + 20)  # fmt: skip

    @_jit
    def _forward(gi, w_hh, b_hn, active, offs, out, n, gh, rz, ints, flts, chars):
        """Fills out, n, gh (W_hh h_{t-1}, + b_hn in the n block) and rz (the r, z gates) for
        every row; gi (N, 3H) holds W_ih x + b_ih with r's and z's hidden biases folded in."""
        H = w_hh.shape[1]
        H3 = 3 * H
        h0 = np.zeros(H, np.float32)  # h_{t-1} of step 0
        for t in range(len(active)):
            a, o = active[t], offs[t]
            if t > 0:  # gh_t = h_{t-1} W_hh^T: row-major (a, 3H) is column-major (3H, a)
                po = offs[t - 1]
                hp_ptr = out.ctypes.data + po * H * 4
                gh_ptr = gh.ctypes.data + o * H3 * 4
                _gemm(1, 0, H3, a, H, w_hh.ctypes.data, H, hp_ptr, H, 0.0, gh_ptr, H3,
                      ints, flts, chars)  # fmt: skip
            else:  # h_0 = 0
                gh[o : o + a] = 0.0
            for i in range(a):
                g, x, y = gh[o + i], gi[o + i], rz[o + i]
                for j in range(H):
                    g[2 * H + j] += b_hn[j]
                for j in range(2 * H):  # sigmoid(x) = (1 + tanh(x / 2)) / 2
                    y[j] = _HALF + _HALF * tanh32(_HALF * (x[j] + g[j]))
                hn, hout = n[o + i], out[o + i]
                hp = out[offs[t - 1] + i] if t > 0 else h0
                for j in range(H):
                    v = tanh32(x[2 * H + j] + y[j] * g[2 * H + j])
                    hn[j] = v
                    hout[j] = v + y[H + j] * (hp[j] - v)  # (1 - z) n + z h_{t-1}

    @_jit
    def _backward(dh_all, k_gh, rz, w_hh, active, offs, d_gh, carry, ints, flts, chars):
        """dh's recurrence: adds each step's carry into dh_all (in place) and fills d_gh
        (N, 3H) = k_gh * dh per gate block; rz: the forward's gates (z in its second half);
        carry: (max active, H) work space."""
        H = w_hh.shape[1]
        H3 = 3 * H
        for t in range(len(active) - 1, -1, -1):
            a, o = active[t], offs[t]
            if t + 1 < len(active):
                for i in range(active[t + 1]):
                    dh_all[o + i] += carry[i]
            for i in range(a):
                dh, k, d = dh_all[o + i], k_gh[o + i], d_gh[o + i]
                for g in range(3):
                    for j in range(H):
                        d[g * H + j] = k[g * H + j] * dh[j]
            if t > 0:  # carry = dh z + d_gh_t W_hh, column-major: W_hh^T (H, 3H) d_gh_t^T (3H, a)
                for i in range(a):
                    dh, zz, c = dh_all[o + i], rz[o + i], carry[i]
                    for j in range(H):
                        c[j] = dh[j] * zz[H + j]
                d_ptr = d_gh.ctypes.data + o * H3 * 4
                _gemm(0, 0, H, a, H3, w_hh.ctypes.data, H, d_ptr, H3, 1.0, carry.ctypes.data,
                      H, ints, flts, chars)  # fmt: skip


def _check(active: np.ndarray, offs: np.ndarray, hidden: int, **arrays: np.ndarray) -> None:
    """The loops do pointer arithmetic on rows: refuse anything but C-contiguous float32 of
    the shapes the time-major layout implies (N rows, (3H, H) weights)."""
    for name, a in arrays.items():
        if a.dtype != np.float32 or not a.flags.c_contiguous:
            got = f"{a.dtype}, {'C-contiguous' if a.flags.c_contiguous else 'strided'}"
            raise ValueError(f"{name}: need a C-contiguous float32 array, got {got}")
    if not np.array_equal(offs, np.cumsum(active) - active):
        raise ValueError("offs must be the running sums of active (each step's first row)")
    H, N = hidden, int(active.sum())
    shapes = {"w_hh": (3 * H, H), "b_hn": (H,), "out": (N, H), "n": (N, H), "dh_all": (N, H)}
    shapes.update(rz=(N, 2 * H), gi=(N, 3 * H), gh=(N, 3 * H), k_gh=(N, 3 * H), d_gh=(N, 3 * H))
    for name, a in arrays.items():
        if a.shape != shapes[name]:
            raise ValueError(f"{name}: shape {a.shape} does not fit N = {N}, H = {H}")


def _scratch() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """sgemm_'s by-reference scalars: ints, floats, and the transpose flags b"NT"."""
    return np.zeros(6, np.int32), np.zeros(2, np.float32), np.frombuffer(b"NT", np.uint8).copy()


def forward(
    gi: np.ndarray,
    w_hh: np.ndarray,
    b_hn: np.ndarray,
    active: np.ndarray,
    offs: np.ndarray,
    out: np.ndarray,
    n: np.ndarray,
    gh: np.ndarray,
    rz: np.ndarray,
) -> None:
    """The forward loop over time-major rows (all float32, C-contiguous; w_hh is nn.GRU's
    (3H, H) weight_hh_l0)."""
    _check(active, offs, w_hh.shape[1], gi=gi, w_hh=w_hh, b_hn=b_hn, out=out, n=n, gh=gh, rz=rz)
    _forward(gi, w_hh, b_hn, active, offs, out, n, gh, rz, *_scratch())


def backward(
    dh_all: np.ndarray,
    k_gh: np.ndarray,
    rz: np.ndarray,
    w_hh: np.ndarray,
    active: np.ndarray,
    offs: np.ndarray,
    d_gh: np.ndarray,
) -> None:
    """dh's recurrence over time-major rows: dh_all gets each step's carry added in place,
    d_gh = k_gh * dh per gate block; rz (N, 2H) are the forward's r and z gates."""
    _check(active, offs, w_hh.shape[1], dh_all=dh_all, k_gh=k_gh, rz=rz, w_hh=w_hh, d_gh=d_gh)
    carry = np.empty((int(active[0]) if len(active) else 0, w_hh.shape[1]), np.float32)
    _backward(dh_all, k_gh, rz, w_hh, active, offs, d_gh, carry, *_scratch())
