"""One between-episode fine-tuning update (Alg. 1 lines 7-17), timed for two source trees in
turn on the same machine, so a change is measured against its parent in the same minutes.

    python benchmarks/bench_finetune_update.py --domain lander --tree /tmp/before --tree . \
        --rounds 2 --out results/train/finetune_update_lander.json

Each tree runs in its own subprocess (its own imports), in the order given, `--rounds` times:
collect the domain's offline data (the scripted user, the paper's offline interfaces, 100
episodes each), a paper-config ORBIT agent (untrained: the update's cost does not depend on the
weights), a FineTuner with the paper's beta4 = 1, its trust-region cache of e_phi_bar filled
over every offline trajectory (timed apart: `frozen_cache_fill_s`), one warm-up update, then
updates on offline episodes: full (n = m = 20), n only, m only; then 20 steps of pretraining's
stage 1 (e_phi and d_psi, `train_trajectory_encoder`) on the same data. Prints the seconds of
each update and the stage-1 steps per second, and writes JSON with the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

CHILD = r"""
import dataclasses, json, sys, time, torch
root, domain, threads = sys.argv[1], sys.argv[2], int(sys.argv[3])
sys.path.insert(0, root)
from interface.threads import limit_threads

limit_threads(threads)
from interface.orbit import FineTuner, OrbitAgent, make_config
from interface.orbit.experiments import OFFLINE_INTERFACES, collect_offline, make_user
import interface.orbit.finetune as F
assert F.__file__.startswith(root), F.__file__
data = collect_offline(domain, [make_user(domain, "scripted")], OFFLINE_INTERFACES[domain], 100, 0)
cfg = dataclasses.replace(make_config(domain, "orbit", "paper"), beta4=1.0)
torch.manual_seed(0)
ft = FineTuner(OrbitAgent(cfg).eval(), data, cfg, seed=0)
# the trust region's e_phi_bar cache over every offline trajectory, filled before timing: the
# updates below are steady state in every tree (a tree that fills it lazily pays it over its
# first updates, one that fills it at once in its first); the fill's cost is reported apart
t = time.perf_counter()
for lo in range(0, ft.offline.n, 256):
    ft._frozen_posteriors(torch.arange(lo, min(lo + 256, ft.offline.n)), ft.offline.t_max)
out = {"frozen_cache_fill_s": round(time.perf_counter() - t, 3)}
eps = [data.episode(i) for i in range(7)]
ft.update(eps[0])
for i, (name, n, m) in enumerate([("full", None, None), ("n_only", 20, 0), ("m_only", 0, 20)]):
    ts = []
    for ep in eps[1 + 2 * i : 3 + 2 * i]:
        t = time.perf_counter()
        ft.update(ep, n, m)
        ts.append(round(time.perf_counter() - t, 3))
    out[name] = ts
# pretraining's stage 1 on the same data: e_phi (+ d_psi) steps per second
import importlib
P = importlib.import_module("interface.orbit.pretrain")
agent, gen, log = OrbitAgent(cfg), torch.Generator().manual_seed(0), P.JsonlLogger(None)
tt = F.TrajectoryTensors.from_dataset(data, cfg)
P.train_trajectory_encoder(agent, tt, dataclasses.replace(cfg, encoder_steps=2), gen, log, False)
t = time.perf_counter()
P.train_trajectory_encoder(agent, tt, dataclasses.replace(cfg, encoder_steps=20), gen, log, False)
out["pretrain_encoder_steps_per_s"] = round(20 / (time.perf_counter() - t), 3)
print(json.dumps(out))
"""


def host_speed() -> dict:
    """How fast this host is right now, for comparing figures across days: a pure-Python loop
    and torch's per-op overhead (both single-threaded)."""
    import time

    import torch

    t = time.perf_counter()
    acc = 0
    for i in range(10**6):
        acc += i
    loop = time.perf_counter() - t
    x = torch.randn(256, 64)
    t = time.perf_counter()
    for _ in range(20000):
        x + 1
    op = (time.perf_counter() - t) / 20000
    return {"python_loop_1e6_s": round(loop, 3), "torch_small_op_us": round(op * 1e6, 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--domain", default="lander")
    ap.add_argument("--tree", action="append", required=True, help="a source tree (repeat)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    runs = []
    for r in range(args.rounds):
        for tree in args.tree:
            root = str(Path(tree).resolve())
            res = subprocess.run(
                [sys.executable, "-c", CHILD, root, args.domain, str(args.threads)],
                capture_output=True,
                text=True,
                check=True,
            )
            times = json.loads(res.stdout.strip().splitlines()[-1])
            rev = subprocess.run(
                ["git", "-C", root, "rev-parse", "--short", "HEAD"], capture_output=True, text=True
            ).stdout.strip()
            row = {"round": r, "tree": root, "commit": rev, "seconds": times}
            row["load_average_1_5_15"] = [round(x, 2) for x in os.getloadavg()]
            print(json.dumps(row))
            runs.append(row)
    result = {"command": "python " + " ".join(sys.argv), "domain": args.domain, "runs": runs}
    result["threads"] = args.threads
    result["host_speed"] = host_speed()
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
