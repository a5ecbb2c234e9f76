"""How much of a checkpoint's success is its policy stage's luck? (validation stream only).

    python scripts/policy_stage_variance.py DIR --seed K [--variant orbit]
        [--policy-seeds 101,102] [--episodes 500] [--policy-batch-trajectories N]
        [--fused/--no-fused] [--threads 1] [--out FILE]

Keeps everything stage 1 and 2 of DIR/ckpt/<variant>_seed<K>.pt learned (e_phi, Q, V, hence
the same AWR weights on the same offline data, re-collected with seed K) and trains stage 3
(pi and e_eta, from a fresh initialisation) again under other seeds: only the policy's
initialisation and minibatch order change. Each policy, and the checkpoint's own, is scored on
the validation stream (never the test stream the tables report). A spread across policy seeds
as large as the gap between two rows says that gap is not evidence about stages 1-2.

--policy-batch-trajectories N retrains stage 3 with OrbitConfig.policy_batch_trajectories = N
(how its minibatches are drawn), so two runs with the same policy seeds compare two batch
schemes on the same stages 1-2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from interface.orbit.agent import OrbitAgent  # noqa: E402
from interface.orbit.data import TrajectoryTensors  # noqa: E402
from interface.orbit.experiments import (  # noqa: E402
    check_trained_on,
    evaluate_interface,
    make_user,
    sweep_offline_data,
)
from interface.orbit.networks import HistoryEncoder, Policy, value_cond_dim  # noqa: E402
from interface.orbit.pretrain import (  # noqa: E402
    JsonlLogger,
    advantage_weights,
    train_policy,
    value_conditioning,
)
from interface.orbit.variants import offline_subset, variant_spec  # noqa: E402
from interface.threads import limit_threads  # noqa: E402


def retrain_policy(
    agent: OrbitAgent,
    data: TrajectoryTensors,
    policy_seed: int,
    steps: int | None = None,
    fused: bool | None = None,
    **overrides: object,
) -> OrbitAgent:
    """`agent` with pi and e_eta re-initialised and trained again under `policy_seed` (for
    `steps` policy steps; default the config's), with OrbitConfig `overrides` for stage 3.
    fused: train_policy's compiled steps (None: its default, on for CPU float32)."""
    cfg = agent.cfg if steps is None else dataclasses.replace(agent.cfg, policy_steps=steps)
    cfg = dataclasses.replace(cfg, **overrides)
    spec = variant_spec(cfg)
    if spec.acts_on != "history":
        raise SystemExit(f"{cfg.variant}: only variants whose policy uses e_eta")
    cond = value_conditioning(agent, data, cfg)
    weights = advantage_weights(agent, data, cond, cfg)
    torch.manual_seed(policy_seed)
    agent.policy = Policy(cfg, value_cond_dim(cfg))
    agent.hist_encoder = HistoryEncoder(cfg)
    gen = torch.Generator().manual_seed(policy_seed)
    train_policy(agent, data, weights, cfg, gen, JsonlLogger(None), progress=False, fused=fused)
    return agent.eval()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("dir")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--variant", default="orbit")
    ap.add_argument("--policy-seeds", default="101,102")
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--policy-batch-trajectories", type=int, default=None)
    ap.add_argument(
        "--fused",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="stage 3 with the compiled steps (--fused) or torch's (--no-fused); default: "
        "train_policy's (compiled on the CPU)",
    )
    ap.add_argument("--out")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    limit_threads(a.threads)
    over = (
        {}
        if a.policy_batch_trajectories is None
        else {"policy_batch_trajectories": a.policy_batch_trajectories}
    )
    folder = Path(a.dir)
    settings = json.loads((folder / "settings.json").read_text())
    domain = settings["domain"]
    user = make_user(domain, settings["user"], 0)
    ckpt = folder / "ckpt" / f"{a.variant}_seed{a.seed}.pt"
    agent = OrbitAgent.load(ckpt)
    data = offline_subset(sweep_offline_data(settings, a.seed), variant_spec(agent.cfg), a.seed)
    check_trained_on(agent, data)
    tens = TrajectoryTensors.from_dataset(data, agent.cfg)

    def score(ag: OrbitAgent) -> dict:
        r = evaluate_interface(domain, ag.as_interface(), user, a.episodes, a.seed, "validation")
        return {"success_rate": r["success_rate"], "mean_length": round(r["mean_length"], 1)}

    out = {
        "command": "python scripts/policy_stage_variance.py " + " ".join(argv or sys.argv[1:]),
        "checkpoint": str(ckpt),
        "stream": "validation",
        "episodes": a.episodes,
        "stage_3_overrides": over,
        "fused": a.fused,
        "rows": [],
    }

    def record(row: dict) -> None:  # written after every policy: a long run keeps what it did
        out["rows"].append(row)
        print(json.dumps(row), flush=True)
        if a.out:
            Path(a.out).parent.mkdir(parents=True, exist_ok=True)
            Path(a.out).write_text(json.dumps(out, indent=2) + "\n")

    record({"policy_seed": "checkpoint", **score(agent)})
    for ps in [int(x) for x in a.policy_seeds.split(",")]:
        t0 = time.perf_counter()
        retrained = retrain_policy(OrbitAgent.load(ckpt), tens, ps, fused=a.fused, **over)
        record({"policy_seed": ps, **score(retrained), "train_s": round(time.perf_counter() - t0)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
