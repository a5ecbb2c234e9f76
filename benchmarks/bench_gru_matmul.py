"""Where the lander's fine-tuning update goes: the H = 512 GRU's per-step recurrent matmul.

    python benchmarks/bench_gru_matmul.py --threads 2 --out results/train/gru_matmul_lander.json

The between-episode update (n = 20 encoder steps on 16 trajectories) is mostly e_phi's GRU,
forward and backward (`_TimeMajorGRU` in interface/orbit/networks.py): 200 sequential steps,
each a matmul of the a_t <= 16 sequences still running against W_hh (512 x 1536, 3 MB in
float32). This prints, for a_t = 1..16 rows:

* the per-call time of the forward shape (a, 512) x (512, 1536) and the backward shape
  (a, 1536) x (1536, 512) with torch.mm (what the GRU uses), with oneDNN's prepacked weights
  (`torch.ops.mkldnn._linear_pointwise`, what a frozen inductor graph would use) and in bfloat16
  (AMX on this CPU; the GRU does not use it: it would change the numerics);
* one whole forward + backward of `_TimeMajorGRU` on 16 sequences of a lander-like length mix
  (1 of 200 steps, the rest uniform in 20-200), and the same recurrent loop's matmuls alone.

Medians of `--rounds` interleaved rounds; JSON with the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from interface.orbit.networks import _TimeMajorGRU  # noqa: E402

H = 512


def per_call_us(fn, calls: int) -> float:
    t = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - t) / calls * 1e6


def matmul_rows(rows: list[int], rounds: int, calls: int) -> list[dict]:
    w_hh = torch.randn(3 * H, H) * 0.05  # nn.GRU's weight_hh_l0
    w_hh_t = w_hh.t().contiguous()
    packed_fwd = torch.ops.mkldnn._reorder_linear_weight(w_hh, None)
    packed_bwd = torch.ops.mkldnn._reorder_linear_weight(w_hh_t, None)
    w_bf, w_t_bf = w_hh.bfloat16(), w_hh_t.bfloat16()
    out = []
    for a in rows:
        h, d = torch.randn(a, H), torch.randn(a, 3 * H)
        fns = {
            "fwd_mm": lambda h=h: torch.mm(h, w_hh_t),
            "fwd_onednn_prepacked": lambda h=h: torch.ops.mkldnn._linear_pointwise(
                h, packed_fwd, None, "none", [], ""
            ),
            "fwd_bf16": lambda h=h: torch.mm(h.bfloat16(), w_t_bf),
            "bwd_mm": lambda d=d: torch.mm(d, w_hh),
            "bwd_onednn_prepacked": lambda d=d: torch.ops.mkldnn._linear_pointwise(
                d, packed_bwd, None, "none", [], ""
            ),
            "bwd_bf16": lambda d=d: torch.mm(d.bfloat16(), w_bf),
        }
        times: dict[str, list[float]] = {k: [] for k in fns}
        for fn in fns.values():
            per_call_us(fn, 30)  # warm-up
        for _ in range(rounds):
            for k, fn in fns.items():
                times[k].append(per_call_us(fn, calls))
        row = {"rows": a, **{k: round(float(np.median(v)), 1) for k, v in times.items()}}
        row["fwd_mm_gflops"] = round(2 * a * H * 3 * H / row["fwd_mm"] / 1e3, 1)
        print(json.dumps(row))
        out.append(row)
    return out


def whole_gru(rounds: int) -> dict:
    rng = np.random.default_rng(0)
    lens = torch.tensor(rng.integers(20, 201, 16))
    lens[0] = 200
    gru = torch.nn.GRU(65, H)
    weights = (gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0)
    x = torch.randn(int(lens.sum()), 65, requires_grad=True)
    grad = torch.randn(int(lens.sum()), H)
    active = [int((lens > t).sum()) for t in range(int(lens.max()))]
    w_hh, w_hh_t = gru.weight_hh_l0.detach(), gru.weight_hh_l0.detach().t().contiguous()
    hs, ds = [torch.randn(a, H) for a in active], [torch.randn(a, 3 * H) for a in active]

    def loop_matmuls() -> None:
        for h, d in zip(hs[1:], ds[1:], strict=True):
            torch.mm(h, w_hh_t)
            torch.mm(d, w_hh)

    fwd, bwd, mm = [], [], []
    for _ in range(rounds + 1):
        t = time.perf_counter()
        out = _TimeMajorGRU.apply(x, lens, *weights)
        t1 = time.perf_counter()
        out.backward(grad)
        t2 = time.perf_counter()
        loop_matmuls()
        t3 = time.perf_counter()
        fwd.append(t1 - t), bwd.append(t2 - t1), mm.append(t3 - t2)
    med = {k: round(float(np.median(v[1:])) * 1e3, 1) for k, v in [("fwd", fwd), ("bwd", bwd)]}
    res = {
        "real_steps": int(lens.sum()),
        "gru_steps": len(active),
        "mean_rows_per_step": round(float(np.mean(active)), 2),
        "forward_ms": med["fwd"],
        "backward_ms": med["bwd"],
        "recurrent_matmuls_alone_ms": round(float(np.median(mm[1:])) * 1e3, 1),
    }
    print(json.dumps(res))
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    from interface.threads import limit_threads

    limit_threads(args.threads)
    load_start = [round(x, 2) for x in os.getloadavg()]
    result = {
        "command": "python " + " ".join(sys.argv),
        "threads": args.threads,
        "torch": torch.__version__,
        "per_call_us": matmul_rows([1, 2, 4, 8, 12, 16], args.rounds, args.calls),
        "gru_forward_backward": whole_gru(args.rounds),
        "load_average_1_5_15": {"start": load_start, "end": [round(x, 2) for x in os.getloadavg()]},
    }
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
