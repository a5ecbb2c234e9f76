"""One call that caps every CPU thread pool a training process uses.

torch.set_num_threads caps torch's own pool only. The compiled kernels
(interface/orbit/gru_kernels.py, iql_kernel.py) call BLAS through numba's np.dot, which is
scipy's OpenBLAS, and numpy has its own: each starts one thread per core. With `--threads 1`
and two runs side by side on a 2-core machine that was 2 x (1 + 2) busy threads on 2 cores (a
second thread of each run at ~40 % CPU, load average 4). threadpoolctl caps both pools at run
time.
"""

from __future__ import annotations

import threadpoolctl
import torch


def limit_threads(n: int) -> int:
    """torch's intra-op pool and every BLAS pool (numpy's, and scipy's that the numba kernels
    call) to n >= 1 threads, for the rest of the process. Returns n."""
    n = max(1, int(n))
    import scipy.linalg.cython_blas  # noqa: F401  (load scipy's OpenBLAS so that it is capped too)

    torch.set_num_threads(n)
    threadpoolctl.threadpool_limits(limits=n, user_api="blas")
    return n
