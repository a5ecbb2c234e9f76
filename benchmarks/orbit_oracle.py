"""ORBIT stages 2-3 with an oracle trajectory embedding: is value or policy learning the bottleneck?

Replaces e_phi(tau) by the true goal position (what a perfect trajectory encoder could give),
trains IQL values on it, then the policy and history encoder with AWR at each --beta2, and
evaluates. It isolates stages 2-3 from stage 1, and measures how selective the AWR weights
are: the mean weight on "good" behaviour actions (cosine with the user's intended velocity >
0.3) against the rest.

    python benchmarks/orbit_oracle.py --value-steps 100000 --beta2 0.3333 --beta2 1 --beta2 3 \
        --out results/diagnostics/oracle_beta2.json
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from interface.domains.navigation import GOALS, NAV_ACTIONS
from interface.orbit.agent import OrbitAgent
from interface.orbit.config import make_config
from interface.orbit.data import TrajectoryTensors
from interface.orbit.experiments import (
    OFFLINE_INTERFACES,
    collect_offline,
    evaluate_interface,
    make_user,
)
from interface.users.intent import intended_velocity

stages = importlib.import_module(
    "interface.orbit.pretrain"
)  # the module (the package re-exports the function)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--value-steps", type=int, default=100_000)
    ap.add_argument("--policy-steps", type=int, default=20_000)
    ap.add_argument("--hist-steps", type=int, default=10_000, help="joint e_eta + policy steps")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--beta2", type=float, action="append", help="repeatable (default 1/3 and 1)")
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    from interface.threads import limit_threads

    limit_threads(1)
    betas = args.beta2 or [1 / 3, 1.0]
    user = make_user("nav")
    data = collect_offline("nav", [user], OFFLINE_INTERFACES["nav"], 100, args.seed)
    cfg = make_config(
        "nav",
        "orbit",
        "paper",
        lr=args.lr,
        value_steps=args.value_steps,
        policy_steps=args.policy_steps,
        history_encoder_steps=args.hist_steps,
        log_every=10**9,
    )
    tensors = TrajectoryTensors.from_dataset(data, cfg)
    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    base = OrbitAgent(cfg)
    oracle = torch.as_tensor(
        GOALS[data.goals] * 2, dtype=torch.float32
    )  # +-1: the VIB prior's scale
    cond = stages.ValueConditioning("full", oracle, tensors.lengths)
    t0 = time.perf_counter()
    stages.train_values(
        base, tensors, cond, cfg, gen, stages.JsonlLogger(None), args.value_steps, progress=False
    )
    value_s = time.perf_counter() - t0
    s = tensors.states[tensors.flat_b, tensors.flat_t].numpy()
    a = tensors.actions[tensors.flat_b, tensors.flat_t].numpy()
    intent = intended_velocity("nav", s, data.goals[tensors.flat_b.numpy()])
    good = (intent @ NAV_ACTIONS.T)[np.arange(len(a)), a] > 0.3
    rows = []
    for beta2 in betas:
        # each agent gets its own config: OrbitAgent keeps a reference, and the greedy switch
        # below must not carry over to the next beta2's sampled evaluation
        agent = OrbitAgent(dataclasses.replace(cfg, beta2=beta2))
        agent.load_state_dict(base.state_dict())
        w = stages.advantage_weights(agent, tensors, cond, agent.cfg)
        stages.train_policy(
            agent, tensors, w, agent.cfg, gen, stages.JsonlLogger(None), progress=False
        )
        agent.eval()
        sampled = evaluate_interface("nav", agent.as_interface(), user, args.episodes, args.seed)
        agent.cfg = dataclasses.replace(agent.cfg, greedy=True)
        greedy = evaluate_interface("nav", agent.as_interface(), user, args.episodes, args.seed)
        wn = w.numpy()
        row = {
            "beta2": beta2,
            "weight_good": float(wn[good].mean()),
            "weight_bad": float(wn[~good].mean()),
            "sampled_success": sampled["success_rate"],
            "greedy_success": greedy["success_rate"],
            "sampled_length": sampled["mean_length"],
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    res = {
        "command": " ".join(["python", *sys.argv]),
        "value_steps": args.value_steps,
        "policy_steps": args.policy_steps,
        "hist_steps": args.hist_steps,
        "good_action_fraction": float(good.mean()),
        "value_train_s": round(value_s, 1),
        "rows": rows,
    }
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
