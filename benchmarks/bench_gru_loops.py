"""The H = 512 GRU's step loops compiled (interface/orbit/gru_blas.py) against the torch-op
loop they replace, alternating in one process so that both see the same minutes of this
shared host.

    python benchmarks/bench_gru_loops.py --threads 2 --rounds 4 \
        --out results/train/gru_loops_lander.json

On the lander's paper config and offline data (the scripted user, 20 x 100 episodes, as
bench_finetune_update.py): one between-episode update (FineTuner.update, n = m = 20,
beta4 = 1, the trust region's cache filled first), and pretraining's stage 1 (e_phi + d_psi,
the same 10 batches in every timing). Each round times both modes, two updates each, in
alternating order (ABBA); prints medians and the ratio, and writes JSON with every timing and
the load average.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    from interface.threads import limit_threads

    limit_threads(args.threads)
    import interface.orbit.networks as networks
    from interface.orbit import FineTuner, OrbitAgent, gru_blas, make_config
    from interface.orbit.data import TrajectoryTensors
    from interface.orbit.experiments import OFFLINE_INTERFACES, collect_offline, make_user

    if not gru_blas.available():
        raise SystemExit("torch has no MKL here: the compiled loops cannot run")
    P = importlib.import_module("interface.orbit.pretrain")  # the package re-exports `pretrain`
    load_before = [round(x, 2) for x in os.getloadavg()]
    data = collect_offline(
        "lander", [make_user("lander", "scripted")], OFFLINE_INTERFACES["lander"], 100, 0
    )
    cfg = dataclasses.replace(make_config("lander", "orbit", "paper"), beta4=1.0)
    torch.manual_seed(0)
    agent = OrbitAgent(cfg)
    ft = FineTuner(agent.eval(), data, cfg, seed=0)
    for lo in range(0, ft.offline.n, 256):
        ft._frozen_posteriors(torch.arange(lo, min(lo + 256, ft.offline.n)), ft.offline.t_max)
    episodes = iter([data.episode(i) for i in range(2 + 4 * args.rounds)])
    tt = TrajectoryTensors.from_dataset(data, cfg)
    gen = torch.Generator().manual_seed(0)
    log = P.JsonlLogger(None)
    compiled = networks._compiled_loops
    modes = {"torch_loop": lambda t: False, "compiled": compiled}

    def stage_1_steps_per_s() -> float:
        c = dataclasses.replace(cfg, encoder_steps=10)
        gen.manual_seed(0)  # the same 10 batches in both modes
        t = time.perf_counter()
        P.train_trajectory_encoder(agent, tt, c, gen, log, progress=False)
        return 10 / (time.perf_counter() - t)

    for fn in modes.values():  # warm-up in each mode (the first compiles the loops)
        networks._compiled_loops = fn
        ft.update(next(episodes))
        stage_1_steps_per_s()
    networks._compiled_loops = compiled
    update_s: dict[str, list[float]] = {m: [] for m in modes}
    stage_1: dict[str, list[float]] = {m: [] for m in modes}
    try:
        for r in range(args.rounds):
            order = list(modes.items()) if r % 2 == 0 else list(modes.items())[::-1]  # ABBA
            for mode, fn in order:
                networks._compiled_loops = fn
                for _ in range(2):
                    t = time.perf_counter()
                    ft.update(next(episodes))
                    update_s[mode].append(round(time.perf_counter() - t, 3))
                stage_1[mode].append(round(stage_1_steps_per_s(), 2))
    finally:
        networks._compiled_loops = compiled
    med_u = {m: round(statistics.median(v), 3) for m, v in update_s.items()}
    med_s = {m: round(statistics.median(v), 2) for m, v in stage_1.items()}
    result = {
        "command": "python " + " ".join(sys.argv),
        "threads": args.threads,
        "torch": torch.__version__,
        "load_average_1_5_15": {
            "start": load_before,
            "end": [round(x, 2) for x in os.getloadavg()],
        },
        "update_s": update_s,
        "update_s_median": med_u,
        "update_speedup": round(med_u["torch_loop"] / med_u["compiled"], 3),
        "stage_1_steps_per_s": stage_1,
        "stage_1_steps_per_s_median": med_s,
        "stage_1_speedup": round(med_s["compiled"] / med_s["torch_loop"], 3),
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
