"""ORBIT training speed on this machine: gradient steps/s per stage, one fine-tuning update.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_train.py [--steps 200] [--threads 1]

Uses the paper's navigation offline data recipe (10 directional interfaces x 100 episodes,
simulated user) and the paper's network sizes; prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch


def rate(fn, steps: int) -> float:
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--domain", default="nav")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from interface.orbit import FineTuner, OrbitAgent, make_config
    from interface.orbit import losses as L
    from interface.orbit.data import TrajectoryTensors
    from interface.orbit.experiments import OFFLINE_INTERFACES, collect_offline, make_user
    from interface.orbit.pretrain import (
        ValueConditioning,
        encoder_loss,
        full_embedding,
        iql_losses,
        policy_step_loss,
        soft_update,
    )

    t0 = time.perf_counter()
    data = collect_offline(args.domain, [make_user(args.domain)], OFFLINE_INTERFACES[args.domain], 100, 0)
    collect_s = time.perf_counter() - t0
    cfg = make_config(args.domain, "orbit", "paper")
    tt = TrajectoryTensors.from_dataset(data, cfg)
    agent = OrbitAgent(cfg).train()
    gen = torch.Generator().manual_seed(0)
    opt = torch.optim.Adam(agent.parameters(), lr=cfg.lr, fused=True)

    def enc_step():
        batch = tt.subset(tt.sample_trajectories(cfg.encoder_batch, gen))
        loss, *_ = encoder_loss(agent, batch, cfg, gen, True)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    z = full_embedding(torch.zeros(tt.n, tt.t_max, cfg.latent_dim), tt.lengths)
    cond = ValueConditioning("full", z, tt.lengths)

    def value_step():
        b, t = tt.sample_steps(cfg.batch_size, gen)
        c, cn = cond(b, t)
        lv, lq = iql_losses(agent, tt, b, t, c, cn, cfg)
        opt.zero_grad(set_to_none=True)
        (lv + lq).backward()
        opt.step()
        soft_update(agent.q_target, agent.q, cfg.target_tau)

    w = torch.ones(tt.n_steps)
    cache = torch.zeros(tt.n_steps, cfg.latent_dim)

    def policy_step(cached: bool):
        i = torch.randint(0, tt.n_steps, (cfg.batch_size,), generator=gen)
        loss, _ = policy_step_loss(agent, tt, tt.flat_b[i], tt.flat_t[i], w[i], cfg,
                                   cache[i] if cached else None)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    r_enc = rate(enc_step, args.steps)
    r_val = rate(value_step, args.steps * 5)
    r_pol_joint = rate(lambda: policy_step(False), args.steps * 2)
    r_pol_cached = rate(lambda: policy_step(True), args.steps * 5)
    paper_s = (cfg.encoder_steps / r_enc + cfg.value_steps / r_val + cfg.encoder_steps / r_pol_joint
               + (cfg.policy_steps - cfg.encoder_steps) / r_pol_cached)

    ft = FineTuner(agent.eval(), data, seed=0)
    eps = [data.episode(i) for i in range(6)]
    ft.update(eps[0])  # warm-up
    times = []
    for ep in eps[1:]:
        t0 = time.perf_counter()
        ft.update(ep)
        times.append(time.perf_counter() - t0)
    del L
    print(json.dumps({
        "domain": args.domain, "threads": args.threads,
        "load_average_1_5_15": [round(x, 2) for x in os.getloadavg()],
        "offline_data": {"episodes": data.n_episodes, "steps": data.n_steps, "collect_s": round(collect_s, 2)},
        "steps_per_s": {"trajectory_encoder (batch 16 seq)": round(r_enc, 1),
                        "iql_values (batch 256)": round(r_val, 1),
                        "policy + history encoder (batch 256 x window)": round(r_pol_joint, 1),
                        "policy, cached e_eta": round(r_pol_cached, 1)},
        "paper_scale_pretrain_estimate_min": round(paper_s / 60, 1),
        "finetune_update_s (n=m=20)": {"mean": round(sum(times) / len(times), 3), "max": round(max(times), 3)},
    }, indent=2))


if __name__ == "__main__":
    main()
