"""`limit_threads` caps torch's pool and both OpenBLAS pools (numpy's, and scipy's that the numba
kernels' np.dot calls), which torch.set_num_threads alone leaves at one thread per core."""

from __future__ import annotations

import threadpoolctl
import torch

from interface.orbit import iql_kernel  # noqa: F401  (the kernels' BLAS is loaded, as in training)
from interface.threads import limit_threads


def test_limit_threads_caps_torch_and_every_blas_pool():
    before_torch = torch.get_num_threads()
    before = threadpoolctl.threadpool_info()
    try:
        assert limit_threads(1) == 1
        blas = [p for p in threadpoolctl.threadpool_info() if p["user_api"] == "blas"]
        assert any("scipy" in p["filepath"] for p in blas)  # the pool numba's np.dot uses
        assert [p["num_threads"] for p in blas] == [1] * len(blas)
        assert torch.get_num_threads() == 1
        assert limit_threads(0) == 1  # never below one
    finally:
        torch.set_num_threads(before_torch)
        for p in before:
            if p["user_api"] == "blas":
                threadpoolctl.threadpool_limits(limits={p["prefix"]: p["num_threads"]})
