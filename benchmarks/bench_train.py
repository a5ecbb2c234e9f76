"""ORBIT training speed on this machine: gradient steps/s per stage, one fine-tuning update.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_train.py [--steps 200] [--threads 1]
        [--out F]

Times the real training functions of interface/orbit/pretrain.py (the same code `orbit
pretrain` runs: samplers, schedulers, logging, caching) for a few hundred steps each, on the
paper's navigation offline data recipe (10 directional interfaces x 100 episodes, simulated
user) and the paper's network sizes, and extrapolates to the paper's step counts
(50K / 200K / 200K). Prints one JSON object (and writes it to --out).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import os
import sys
import time
from pathlib import Path

import torch


def timed(fn) -> tuple[float, object]:
    """(seconds, result) of one call."""
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=100, help="e_phi steps; values 5x, policy 2x / 5x")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--domain", default="nav")
    ap.add_argument(
        "--policy-batch-trajectories",
        type=int,
        default=None,
        help="override OrbitConfig.policy_batch_trajectories (0: per-step windows)",
    )
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    from interface.threads import limit_threads

    limit_threads(args.threads)

    from interface.orbit import FineTuner, OrbitAgent, make_config
    from interface.orbit.data import TrajectoryTensors
    from interface.orbit.experiments import OFFLINE_INTERFACES, collect_offline, make_user

    P = importlib.import_module("interface.orbit.pretrain")  # the package re-exports `pretrain`

    t0 = time.perf_counter()
    data = collect_offline(
        args.domain, [make_user(args.domain)], OFFLINE_INTERFACES[args.domain], 100, 0
    )
    collect_s = time.perf_counter() - t0
    over = (
        {}
        if args.policy_batch_trajectories is None
        else {"policy_batch_trajectories": args.policy_batch_trajectories}
    )
    cfg = make_config(args.domain, "orbit", "paper", **over)
    tt = TrajectoryTensors.from_dataset(data, cfg)
    torch.manual_seed(0)
    agent = OrbitAgent(cfg)
    gen = torch.Generator().manual_seed(0)
    log = P.JsonlLogger(None)
    S = args.steps

    def stage(c, fn) -> float:
        fn(dataclasses.replace(c, encoder_steps=2, value_steps=2, policy_steps=2))  # warm-up
        return timed(lambda: fn(c))[0]

    t_enc = stage(
        dataclasses.replace(cfg, encoder_steps=S),
        lambda c: P.train_trajectory_encoder(agent, tt, c, gen, log, progress=False),
    )
    t_embed, cond = timed(lambda: P.value_conditioning(agent, tt, cfg))
    t_val = stage(
        dataclasses.replace(cfg, value_steps=5 * S),
        lambda c: P.train_values(agent, tt, cond, c, gen, log, c.value_steps, progress=False),
    )
    t_adv, w = timed(lambda: P.advantage_weights(agent, tt, cond, cfg))
    # e_eta trains jointly for min(history_encoder_steps, policy_steps): every step, warm-up
    # included
    joint = dataclasses.replace(cfg, policy_steps=2 * S, history_encoder_steps=2 * S)
    t_joint = stage(joint, lambda c: P.train_policy(agent, tt, w, c, gen, log, progress=False))
    t_cache, _ = timed(lambda: P.history_embeddings(agent, tt, cfg))
    cached = dataclasses.replace(cfg, policy_steps=5 * S, history_encoder_steps=0)
    t_cached = (
        stage(cached, lambda c: P.train_policy(agent, tt, w, c, gen, log, progress=False)) - t_cache
    )

    r_enc, r_val, r_joint, r_cached = (
        S / t_enc,
        5 * S / t_val,
        2 * S / t_joint,
        5 * S / max(t_cached, 1e-9),
    )
    hist = cfg.encoder_steps if cfg.history_encoder_steps is None else cfg.history_encoder_steps
    stages_s = {
        "trajectory_encoder": cfg.encoder_steps / r_enc,
        "embed_dataset": t_embed,
        "values": cfg.value_steps / r_val,
        "advantages": t_adv,
        "policy_joint_history_encoder": hist / r_joint,
        "cache_history_embeddings": t_cache,
        "policy_cached": (cfg.policy_steps - hist) / r_cached,
    }

    eps = [data.episode(i) for i in range(11)]

    def update_times(beta4: float) -> dict:
        ft = FineTuner(agent.eval(), data, dataclasses.replace(cfg, beta4=beta4), seed=0)
        ft.update(eps[0])  # warm-up
        times = [ft.update(ep)["update_s"] for ep in eps[1:]]
        return {"mean": round(sum(times) / len(times), 3), "max": round(max(times), 3)}

    result = {
        "command": "python " + " ".join(sys.argv),
        "domain": args.domain,
        "threads": args.threads,
        "policy_batch_trajectories": cfg.policy_batch_trajectories,
        "load_average_1_5_15": [round(x, 2) for x in os.getloadavg()],
        "offline_data": {
            "episodes": data.n_episodes,
            "steps": data.n_steps,
            "collect_s": round(collect_s, 2),
        },
        "steps_per_s": {
            f"trajectory_encoder (batch {cfg.encoder_batch} trajectories)": round(r_enc, 1),
            f"iql_values (batch {cfg.batch_size})": round(r_val, 1),
            "policy + history encoder": round(r_joint, 1),
            "policy, cached e_eta": round(r_cached, 1),
        },
        "paper_steps": {
            "encoder": cfg.encoder_steps,
            "values": cfg.value_steps,
            "policy": cfg.policy_steps,
            "history_encoder_joint": hist,
        },
        "paper_scale_stage_min": {k: round(v / 60, 2) for k, v in stages_s.items()},
        "paper_scale_pretrain_estimate_min": round(sum(stages_s.values()) / 60, 1),
        f"finetune_update_s (n=m=20, 10 updates, preset beta4 = {cfg.beta4:g})": update_times(
            cfg.beta4
        ),
        "finetune_update_s (n=m=20, 10 updates, paper's trust region beta4 = 1)": update_times(1.0),
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
