"""The time-major packed GRU (hidden sizes above COMPILED_GRU_MAX_HIDDEN) is nn.GRU: same outputs
and the same gradients for every input and weight, on sequences of mixed lengths. In float32 on
a torch with MKL its step loops are compiled (interface/orbit/gru_blas.py); in float64, or
without MKL, they are torch ops."""

from __future__ import annotations

import pytest
import torch

import interface.orbit.networks as networks
from interface.orbit import gru_blas
from interface.orbit.networks import COMPILED_GRU_MAX_HIDDEN, _TimeMajorGRU, packed_gru


@pytest.mark.parametrize("lengths", [[5, 1, 9, 9, 3], [1], [4, 4, 4], [7, 0, 2]])
def test_time_major_gru_matches_nn_gru(lengths):
    torch.manual_seed(0)
    H, D = COMPILED_GRU_MAX_HIDDEN + 16, 6  # takes the time-major path in packed_gru
    gru = torch.nn.GRU(D, H, batch_first=True)
    lens = torch.tensor(lengths)
    B, T = len(lengths), max(lengths)
    valid = torch.arange(T)[None] < lens[:, None]
    x = torch.randn(int(lens.sum()), D, requires_grad=True)
    out = packed_gru(gru, x, lens)
    ref_grid, _ = gru(torch.zeros(B, T, D).index_put((valid,), x))
    ref = ref_grid[valid]
    assert torch.allclose(out, ref, atol=1e-6)
    w = torch.randn_like(out)
    params = [x, *gru.parameters()]
    got = torch.autograd.grad((out * w).sum(), params)
    want = torch.autograd.grad((ref * w).sum(), params)
    for g, r in zip(got, want, strict=True):
        assert torch.allclose(g, r, rtol=1e-4, atol=1e-5), (g - r).abs().max()


def test_time_major_gru_checks_the_row_count():
    gru = torch.nn.GRU(3, 8)
    w = (gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0)
    with pytest.raises(ValueError, match="lengths sum"):
        _TimeMajorGRU.apply(torch.zeros(5, 3), torch.tensor([2, 2]), *w)


def test_time_major_gru_passes_gradcheck_in_double():
    torch.manual_seed(1)
    gru = torch.nn.GRU(3, 5).double()
    x = torch.randn(6, 3, dtype=torch.float64, requires_grad=True)
    w = [p.detach().clone().requires_grad_(True) for p in gru.parameters()]
    lens = torch.tensor([4, 2])
    assert torch.autograd.gradcheck(lambda *a: _TimeMajorGRU.apply(a[0], lens, *a[1:]), (x, *w))


@pytest.mark.skipif(not gru_blas.available(), reason="torch without MKL: the torch loop runs")
def test_the_compiled_step_loops_match_the_torch_loop(monkeypatch):
    """gru_blas's loops (MKL's sgemm and compiled gates) against the torch-op loop they
    replace, at the lander's H = 512 on lander-like mixed lengths: outputs and every gradient
    to float32 rounding."""
    torch.manual_seed(2)
    H, D = 512, 9
    gru = torch.nn.GRU(D, H)
    lens = torch.tensor([30, 7, 1, 19, 30, 2])
    x = torch.randn(int(lens.sum()), D, requires_grad=True)
    w = (gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0)
    probe = torch.randn(int(lens.sum()), H)

    def run() -> list[torch.Tensor]:
        out = _TimeMajorGRU.apply(x, lens, *w)
        return [out, *torch.autograd.grad((out * probe).sum(), [x, *w])]

    assert networks._compiled_loops(x)
    compiled = run()
    monkeypatch.setattr(networks, "_compiled_loops", lambda t: False)
    reference = run()
    for got, want in zip(compiled, reference, strict=True):
        scale = want.abs().max()
        assert (got - want).abs().max() <= 1e-5 * scale, ((got - want).abs().max(), scale)


@pytest.mark.skipif(not gru_blas.available(), reason="torch without MKL: the torch loop runs")
def test_the_compiled_loops_refuse_arrays_they_cannot_walk_by_row():
    """They do pointer arithmetic on rows: a transposed view, float64, a wrong shape or a
    step layout that does not add up is an error, not a write out of bounds."""
    import numpy as np

    H, N = 4, 3
    ok = {
        "gi": np.zeros((N, 3 * H), np.float32),
        "w_hh": np.zeros((3 * H, H), np.float32),
        "b_hn": np.zeros(H, np.float32),
        "active": np.array([2, 1], np.int64),
        "offs": np.array([0, 2], np.int64),
        "out": np.zeros((N, H), np.float32),
        "n": np.zeros((N, H), np.float32),
        "gh": np.zeros((N, 3 * H), np.float32),
        "rz": np.zeros((N, 2 * H), np.float32),
    }
    gru_blas.forward(**ok)
    for bad, message in [
        ({"w_hh": np.zeros((H, 3 * H), np.float32).T}, "C-contiguous float32"),
        ({"gi": ok["gi"].astype(np.float64)}, "C-contiguous float32"),
        ({"out": np.zeros((N + 1, H), np.float32)}, "does not fit"),
        ({"offs": np.array([0, 1], np.int64)}, "running sums"),
    ]:
        with pytest.raises(ValueError, match=message):
            gru_blas.forward(**{**ok, **bad})
    back = {k: ok[k] for k in ("rz", "w_hh", "active", "offs")}
    back.update(dh_all=np.zeros((N, H), np.float32), k_gh=np.zeros((N, 3 * H), np.float32))
    gru_blas.backward(**back, d_gh=np.zeros((N, 3 * H), np.float32))
    with pytest.raises(ValueError, match="does not fit"):
        gru_blas.backward(**back, d_gh=np.zeros((N, 2 * H), np.float32))
