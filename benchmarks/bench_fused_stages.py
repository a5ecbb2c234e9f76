"""The compiled stages against their torch paths, alternated in one process.

    .venv/bin/python benchmarks/bench_fused_stages.py [--rounds 3] [--threads 2] [--out F]

On this shared host two processes running the same code differ by up to ~25 % in speed, which
hides a stage's change when bench_train.py runs once per tree. Here each stage of
interface/orbit/pretrain.py that has a compiled path (e_phi + d_psi, IQL values, the joint
pi + e_eta steps, pi on the cached e_eta) runs `--rounds` times with `fused=False` and
`fused=True` in turn, on the paper's navigation data and network sizes, and the ratio is of the
medians. `--stages encoder,values` runs some of them only. Prints one JSON object (and writes
it to --out).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import os
import statistics
import time
from pathlib import Path

import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument(
        "--stages", type=lambda s: s.split(","), default=None, help="comma list; default all"
    )
    args = ap.parse_args()
    from interface.threads import limit_threads

    limit_threads(args.threads)
    from interface.orbit import OrbitAgent, make_config
    from interface.orbit.data import TrajectoryTensors
    from interface.orbit.experiments import OFFLINE_INTERFACES, collect_offline, make_user

    P = importlib.import_module("interface.orbit.pretrain")
    data = collect_offline("nav", [make_user("nav")], OFFLINE_INTERFACES["nav"], 100, 0)
    cfg = make_config("nav", "orbit", "paper")
    tt = TrajectoryTensors.from_dataset(data, cfg)
    torch.manual_seed(0)
    agent = OrbitAgent(cfg)
    gen = torch.Generator().manual_seed(0)
    log = P.JsonlLogger(None)
    cond = P.ValueConditioning("full", torch.randn(tt.n, cfg.latent_dim), tt.lengths)
    weights = torch.rand(tt.n_steps, generator=gen) * 3
    steps = {"encoder": 200, "values": 1000, "policy_joint": 200, "policy_cached": 2000}

    def run(stage: str, fused: bool, n: int) -> float:
        if stage == "encoder":
            c = dataclasses.replace(cfg, encoder_steps=n)
            t0 = time.perf_counter()
            P.train_trajectory_encoder(agent, tt, c, gen, log, False, fused=fused)
            return n / (time.perf_counter() - t0)
        if stage == "values":
            t0 = time.perf_counter()
            P.train_values(agent, tt, cond, cfg, gen, log, n, False, fused=fused)
            return n / (time.perf_counter() - t0)
        joint = n if stage == "policy_joint" else 0
        c = dataclasses.replace(cfg, policy_steps=n, history_encoder_steps=joint)
        # history_encoder_steps 0: e_eta is cached at step 0 and pi trains alone on it
        t0 = time.perf_counter()
        P.train_policy(agent, tt, weights, c, gen, log, False, fused=fused)
        return n / (time.perf_counter() - t0)

    result: dict = {
        "command": "python benchmarks/bench_fused_stages.py "
        f"--rounds {args.rounds} --threads {args.threads}"
        + (f" --stages {','.join(args.stages)}" if args.stages else ""),
        "threads": args.threads,
        "load_average_1_5_15_before": [round(x, 2) for x in os.getloadavg()],
        "steps_per_round": steps,
        "steps_per_s": {},
    }
    for stage, n in steps.items():
        if args.stages and stage not in args.stages:
            continue
        for fused in (False, True):
            run(stage, fused, 5)  # compile / warm up
        rates: dict[str, list[float]] = {"torch": [], "fused": []}
        for _ in range(args.rounds):
            for fused in (False, True):
                rates["fused" if fused else "torch"].append(round(run(stage, fused, n), 1))
        med = {k: statistics.median(v) for k, v in rates.items()}
        result["steps_per_s"][stage] = {
            **rates,
            "ratio_of_medians": round(med["fused"] / med["torch"], 2),
        }
    result["load_average_1_5_15_after"] = [round(x, 2) for x in os.getloadavg()]
    text = json.dumps(result, indent=2)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
