"""How far training is from what this CPU can do at all: each stage's matrix-multiply work,
counted, divided by the best matmul throughput measured on this machine.

    python benchmarks/matmul_floor.py --domain lander --threads 2 \
        [--measured results/train/bench_train_lander_....json] --out FILE

Issue 18 asks for the Lunar Lander's paper-scale pretraining in <= 60 min and its
between-episode update in <= 2 s on 2 threads. This prints the least time the paper's work
needs on this host, whatever the code:

* **work**: the floating-point operations of the matmuls (aten::mm / addmm / bmm / baddbmm)
  of one step of each stage, counted by torch's profiler (`with_flops`) on the torch path of
  each stage (`fused=False`, and the H = 512 GRU's torch step loop instead of gru_blas's: the
  compiled code does the same matmuls, but the profiler cannot see inside it), on the
  paper's offline data recipe and network sizes (bench_train.py's). A stage's per-step count
  is the difference between a run of 2K and one of K steps, over K, so one-off work (caches,
  the first batch) drops out. Elementwise work, Adam and the data gathering are left out:
  the floor is lower than any real run.
* **throughput**: the best of several timed repeats of torch.mm and numpy's matmul (each at
  `--threads`) on large shapes, including the GRU's weight-gradient shape. Small-row matmuls
  (a recurrent step on the few sequences still running) run slower than this, so again the
  floor is optimistic.
* **floor** = paper steps x work per step / throughput, per stage and in total; and one
  fine-tuning update (FineTuner.update, n = m = 20, beta4 = 1, its trust-region cache filled
  first, as bench_finetune_update.py does), counted the same way.
* **a tighter floor for e_phi**: its GRU's recurrent matmuls are sequential, one per time step
  on the a_t sequences still running (a_t <= 16), and at so few rows no BLAS reaches the large
  shapes' throughput. So the recurrent part (forward h W_hh^T and backward dh W_hh, one each
  per step) is also bounded by the best measured time of one such call for each a (torch.mm or
  numpy, whichever is faster), summed over the a_t of 400 batches of 16 trajectories drawn from
  the data's lengths; the rest of its work stays at the large-shape throughput. And once more
  with the 2-15-row calls at the full batch's cost per row (what a kernel that did not repack
  W_hh for every call might reach; no library measured here does).

Only for domains whose GRU runs in torch ops (hidden > networks.COMPILED_GRU_MAX_HIDDEN:
lander, pushing); navigation's GRU runs in compiled loops the profiler cannot count.
`--measured` takes a bench_train.py JSON of the same domain and prints the fraction of the
floor's throughput each stage reaches. Writes JSON with the load average.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import os
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch
from threadpoolctl import threadpool_limits
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

MATMUL_OPS = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm"}
"""The ops whose FLOPs count; the profiler also counts aten::mul / add, which are not matmuls."""


def matmul_flops(fn) -> float:
    """Matmul FLOPs torch's profiler counts while `fn()` runs."""
    with profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
        fn()
    return float(sum(e.flops for e in prof.key_averages() if e.key in MATMUL_OPS))


def best_seconds(fn, calls: int, repeats: int = 5) -> float:
    """Best mean seconds of one call of `fn` over `repeats` timings of `calls` calls."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t) / calls)
    return best


def matmul_call(lib: str, x: np.ndarray, y: np.ndarray):
    """x @ y into a preallocated output, with torch.mm or numpy's dot."""
    out = np.empty((x.shape[0], y.shape[1]), np.float32)
    if lib == "torch":
        tx, ty, to = torch.from_numpy(x), torch.from_numpy(y), torch.from_numpy(out)
        return partial(torch.mm, tx, ty, out=to)
    return partial(np.dot, x, y, out=out)


def best_gflops(threads: int) -> dict:
    """Best matmul throughput over a few shapes, torch then numpy (numpy last: OpenBLAS's idle
    workers spin after a call and would slow torch's next one)."""
    shapes = {  # (m, k, n)
        "square_2048": (2048, 2048, 2048),
        "gru_weight_grad_1536x1344x512": (1536, 1344, 512),
        "batch_256_by_256": (256, 256, 256),
    }
    out: dict[str, dict] = {}
    rng = np.random.default_rng(0)
    for lib in ("torch", "numpy"):
        with threadpool_limits(threads if lib == "numpy" else 1, user_api="blas"):
            for name, (m, k, n) in shapes.items():
                x = rng.standard_normal((m, k), dtype=np.float32)
                y = rng.standard_normal((k, n), dtype=np.float32)
                calls = max(1, int(2e9 // (2 * m * k * n)))  # ~2 GFLOP a timing
                t = best_seconds(matmul_call(lib, x, y), calls)
                out.setdefault(lib, {})[name] = round(2 * m * k * n / t / 1e9, 1)
    return out


def small_row_matmul_us(hidden: int, max_rows: int, threads: int, calls: int = 200) -> dict:
    """Best time (us) of one recurrent-step matmul per row count a = 1..max_rows: forward
    (a, H) x (H, 3H) plus backward (a, 3H) x (3H, H), torch.mm or numpy, whichever is faster."""
    rng = np.random.default_rng(0)
    w = rng.standard_normal((hidden, 3 * hidden), dtype=np.float32)
    w_t = np.ascontiguousarray(w.T)
    best: dict[int, float] = {}
    for lib in ("torch", "numpy"):  # numpy last, as in best_gflops
        with threadpool_limits(threads if lib == "numpy" else 1, user_api="blas"):
            for a in range(1, max_rows + 1):
                fwd = rng.standard_normal((a, hidden), dtype=np.float32)
                bwd = rng.standard_normal((a, 3 * hidden), dtype=np.float32)
                t = best_seconds(matmul_call(lib, fwd, w), calls)
                t += best_seconds(matmul_call(lib, bwd, w_t), calls)
                best[a] = min(best.get(a, float("inf")), t * 1e6)
    return {a: round(v, 1) for a, v in best.items()}


def recurrent_calls_per_step(lengths: np.ndarray, batch: int, draws: int = 400) -> np.ndarray:
    """Mean number of recurrent steps with a rows (index a) in one batch of `batch` trajectories
    drawn uniformly with replacement (as the encoder stage samples), t >= 1 (h_0 = 0 needs none)."""
    rng = np.random.default_rng(0)
    counts = np.zeros(batch + 1)
    for _ in range(draws):
        lens = np.sort(rng.choice(lengths, batch))[::-1]
        active = (lens[None, :] > np.arange(1, int(lens[0]))[:, None]).sum(1)
        counts += np.bincount(active, minlength=batch + 1)
    return counts / draws


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--domain", default="lander")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=10, help="K of the 2K - K difference")
    ap.add_argument("--measured", type=Path, default=None, help="a bench_train.py JSON")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    from interface.threads import limit_threads

    limit_threads(args.threads)
    import interface.orbit.networks as networks
    from interface.orbit import FineTuner, OrbitAgent, make_config
    from interface.orbit.data import TrajectoryTensors
    from interface.orbit.experiments import OFFLINE_INTERFACES, collect_offline, make_user
    from interface.orbit.networks import COMPILED_GRU_MAX_HIDDEN

    P = importlib.import_module("interface.orbit.pretrain")  # the package re-exports `pretrain`
    # the GRU's step loops in torch ops, where the profiler sees their matmuls (gru_blas calls
    # MKL through ctypes, out of its sight)
    networks._compiled_loops = lambda t: False
    cfg = make_config(args.domain, "orbit", "paper")
    if cfg.traj_gru_hidden <= COMPILED_GRU_MAX_HIDDEN:
        raise SystemExit(
            f"{args.domain}: its GRU ({cfg.traj_gru_hidden} units) runs in compiled loops that "
            "torch's profiler cannot count; this benchmark is for lander and pushing"
        )
    load_before = [round(x, 2) for x in os.getloadavg()]
    peak = best_gflops(args.threads)
    peak_gflops = max(v for lib in peak.values() for v in lib.values())

    data = collect_offline(
        args.domain, [make_user(args.domain)], OFFLINE_INTERFACES[args.domain], 100, 0
    )
    tt = TrajectoryTensors.from_dataset(data, cfg)
    torch.manual_seed(0)
    agent = OrbitAgent(cfg)
    gen = torch.Generator().manual_seed(0)
    log = P.JsonlLogger(None)
    K = args.steps

    def per_step(run) -> float:
        """Matmul FLOPs of one step: (count over 2K steps - count over K) / K."""
        run(2)  # warm-up
        return (matmul_flops(lambda: run(2 * K)) - matmul_flops(lambda: run(K))) / K

    def encoder(n: int) -> None:
        c = dataclasses.replace(cfg, encoder_steps=n)
        P.train_trajectory_encoder(agent, tt, c, gen, log, progress=False, fused=False)

    work = {"trajectory_encoder": per_step(encoder)}
    cond = P.value_conditioning(agent, tt, cfg)
    work["values"] = per_step(
        lambda n: P.train_values(agent, tt, cond, cfg, gen, log, n, progress=False, fused=False)
    )
    w = P.advantage_weights(agent, tt, cond, cfg)

    def policy(n: int, joint: bool) -> None:
        c = dataclasses.replace(cfg, policy_steps=n, history_encoder_steps=n if joint else 0)
        P.train_policy(agent, tt, w, c, gen, log, progress=False, fused=False)

    work["policy_joint_history_encoder"] = per_step(lambda n: policy(n, True))
    work["policy_cached"] = per_step(lambda n: policy(n, False))

    hist = cfg.encoder_steps if cfg.history_encoder_steps is None else cfg.history_encoder_steps
    steps = {
        "trajectory_encoder": cfg.encoder_steps,
        "values": cfg.value_steps,
        "policy_joint_history_encoder": hist,
        "policy_cached": cfg.policy_steps - hist,
    }
    floor_min = {k: steps[k] * work[k] / (peak_gflops * 1e9) / 60 for k in steps}

    # e_phi's recurrent matmuls at their real row counts
    H, B = cfg.traj_gru_hidden, cfg.encoder_batch
    calls = recurrent_calls_per_step(tt.lengths.numpy(), B)
    row_us = small_row_matmul_us(H, B, args.threads)
    rec_s = sum(calls[a] * row_us[a] for a in range(1, B + 1)) / 1e6
    rec_flops = sum(calls[a] * a for a in range(1, B + 1)) * 2 * (2 * H * 3 * H)
    rest_s = (work["trajectory_encoder"] - rec_flops) / (peak_gflops * 1e9)
    tight_min = dict(
        floor_min, trajectory_encoder=steps["trajectory_encoder"] * (rec_s + rest_s) / 60
    )
    # and if every row count ran at the full batch's cost per row (no BLAS measured here does
    # that at 2-15 rows: each call repacks the 3 MB W_hh for few rows)
    per_row_us = row_us[B] / B
    rec_even_s = sum(calls[a] * max(row_us[1], per_row_us * a) for a in range(1, B + 1)) / 1e6
    even_min = dict(
        floor_min, trajectory_encoder=steps["trajectory_encoder"] * (rec_even_s + rest_s) / 60
    )

    # one fine-tuning update at steady state (the trust region's e_phi_bar cache filled)
    ft = FineTuner(agent.eval(), data, dataclasses.replace(cfg, beta4=1.0), seed=0)
    for lo in range(0, ft.offline.n, 256):
        ft._frozen_posteriors(torch.arange(lo, min(lo + 256, ft.offline.n)), ft.offline.t_max)
    eps = [data.episode(i) for i in range(4)]
    ft.update(eps[0])
    update_flops = float(np.mean([matmul_flops(lambda ep=ep: ft.update(ep)) for ep in eps[1:]]))
    n_enc = cfg.finetune_n
    update_tight_s = n_enc * rec_s + (update_flops - n_enc * rec_flops) / (peak_gflops * 1e9)

    result = {
        "command": "python " + " ".join(sys.argv),
        "domain": args.domain,
        "threads": args.threads,
        "torch": torch.__version__,
        "load_average_1_5_15": {
            "start": load_before,
            "end": [round(x, 2) for x in os.getloadavg()],
        },
        "offline_data": {
            "episodes": data.n_episodes,
            "steps": data.n_steps,
            "mean_length": round(data.n_steps / data.n_episodes, 1),
        },
        "best_matmul_gflops": peak,
        "floor_gflops": peak_gflops,
        "matmul_gflop_per_step": {k: round(v / 1e9, 4) for k, v in work.items()},
        "paper_steps": steps,
        "floor_min": {k: round(v, 2) for k, v in floor_min.items()},
        "floor_total_min": round(sum(floor_min.values()), 1),
        "encoder_recurrent": {
            "mean_calls_per_step_by_rows": {a: round(float(calls[a]), 1) for a in range(1, B + 1)},
            "best_us_per_call_fwd_plus_bwd_by_rows": row_us,
            "s_per_step": round(rec_s, 4),
            "gflop_per_step": round(rec_flops / 1e9, 3),
        },
        "tight_floor_min": {k: round(v, 2) for k, v in tight_min.items()},
        "tight_floor_total_min": round(sum(tight_min.values()), 1),
        "tight_floor_total_min_if_2_to_15_rows_ran_at_the_full_batch_rate": round(
            sum(even_min.values()), 1
        ),
        "finetune_update": {
            "encoder_steps": n_enc,
            "matmul_gflop": round(update_flops / 1e9, 2),
            "floor_s": round(update_flops / (peak_gflops * 1e9), 2),
            "tight_floor_s": round(update_tight_s, 2),
        },
    }
    if args.measured:
        m = json.loads(args.measured.read_text())
        measured_min = m["paper_scale_stage_min"]
        result["measured"] = {
            "file": str(args.measured),
            "stage_min": {k: measured_min[k] for k in steps},
            "fraction_of_floor_throughput": {
                k: round(floor_min[k] / measured_min[k], 3) for k in steps
            },
        }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
