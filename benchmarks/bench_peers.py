"""Our IQL value stage and AWR policy stage beside d3rlpy's IQL, on the same work.

    .venv/bin/python benchmarks/bench_peers.py --threads 2 [--steps 300] [--rounds 3]
        [--domains nav,lander] [--out results/train/peers.json]

Both sides train on the same transitions: a real offline dataset (`collect_offline`, the
recipe of `orbit collect`: directional interfaces x episodes with the paper's simulated
user), turned into (s, z) observations where z is e_phi's embedding of the trajectory, the
conditioning our Q, V and pi see. The same network sizes (2 x 64 navigation, 2 x 256 Lunar
Lander, the paper's appendix), batch 256, the same dropout (0.01 in Q and V, 0.1 in pi), the
same torch version and thread count. d3rlpy pins gymnasium==1.0.0, so it lives in its own
virtual environment (.venv-peers, made on first use: the local CPU torch wheel first, then
d3rlpy from PyPI) and runs as a subprocess of this script, which is this very file in its
`--d3rlpy-worker` mode (that mode imports only numpy, torch and d3rlpy).

What is the same work, and what is not:
- d3rlpy's IQL step updates Q, V and pi at once: one critic step (twin Q + V, one Adam), one
  actor step (AWR weights from the target Q and V of that batch, then the policy) and the
  target sync. Ours trains them in two stages (values first, then the policy), so we report
  it both ways: per stage (our value step vs d3rlpy's critic step + target sync; our policy
  step vs d3rlpy's actor step), and per "whole IQL step" (our value step + our policy step,
  two batches, vs one d3rlpy update).
- Our actions are discrete (Q(s, .) has one output per action, pi is a softmax); d3rlpy's IQL
  is continuous only, so it gets the one-hot action as a continuous vector (Q(s, a) takes it as
  an input, pi is a Gaussian). The layer sizes differ by that input/output width only.
- Our policy stage precomputes the AWR weights once for the dataset; d3rlpy evaluates the
  target Q and V on every actor batch (its actor step does that extra work).
- The policy step compared is our cached-e_eta step (the policy MLP on (s, e_eta), 150K of
  the paper's 200K policy steps). Our joint pi + e_eta step (the first 50K) has no d3rlpy
  counterpart; it is reported on its own.

Rounds alternate the two sides (ours, d3rlpy, ours, ...) so that the load of the shared
machine falls on both alike; the figure of each side is its median round.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PEERS_VENV = ROOT / ".venv-peers"
PEERS_TORCH = "torch==2.13.0"  # the local CPU wheel: installed first so no CUDA build is pulled
PEERS_D3RLPY = "d3rlpy==2.8.1"
ROUND_TAG = "ROUND "


# ------------------------------------------------------------------ d3rlpy side (its own venv)
def d3rlpy_worker(npz: Path, steps: int, threads: int, seed: int) -> None:
    """Steps/s of d3rlpy's IQL on the transitions in `npz` (run inside .venv-peers): one round
    (one JSON line on stdout) per line read from stdin, so that the driver can alternate rounds
    with our side without paying d3rlpy's import and set-up each time."""
    import d3rlpy
    import numpy as np
    import torch
    from d3rlpy.models.encoders import VectorEncoderFactory
    from d3rlpy.torch_utility import TorchMiniBatch

    torch.set_num_threads(threads)  # d3rlpy's own venv: torch is its one pool
    z = np.load(npz)
    hidden = [int(z["hidden"])] * 2
    d3rlpy.seed(seed)
    dataset = d3rlpy.dataset.MDPDataset(
        observations=z["observations"],
        actions=z["actions"],
        rewards=z["rewards"],
        terminals=z["terminals"],
        timeouts=z["timeouts"],
        action_space=d3rlpy.ActionSpace.CONTINUOUS,
    )
    algo = d3rlpy.algos.IQLConfig(
        batch_size=int(z["batch_size"]),
        actor_learning_rate=3e-4,
        critic_learning_rate=3e-4,
        actor_encoder_factory=VectorEncoderFactory(hidden, dropout_rate=float(z["policy_dropout"])),
        critic_encoder_factory=VectorEncoderFactory(hidden, dropout_rate=float(z["value_dropout"])),
        value_encoder_factory=VectorEncoderFactory(hidden, dropout_rate=float(z["value_dropout"])),
        gamma=float(z["gamma"]),
        tau=float(z["tau"]),
        expectile=float(z["expectile"]),
        weight_temp=float(z["weight_temp"]),
    ).create(device="cpu:0")
    algo.build_with_dataset(dataset)
    impl, cfg = algo.impl, algo.config

    def torch_batch():
        # what QLearningAlgoBase.update does before handing the batch to the impl
        return TorchMiniBatch.from_batch(
            batch=dataset.sample_transition_batch(cfg.batch_size),
            gamma=cfg.gamma,
            compute_returns_to_go=False,
            device="cpu:0",
        )

    def full() -> None:  # fit()'s inner loop: sample, update (critic, actor, target sync)
        algo.update(dataset.sample_transition_batch(cfg.batch_size))

    def critic() -> None:
        impl.update_critic(torch_batch())
        impl.update_critic_target()

    def actor() -> None:
        impl.update_actor(torch_batch())

    for _ in sys.stdin:
        out = {}
        for name, fn in (("iql_step", full), ("critic_step", critic), ("actor_step", actor)):
            for _ in range(20):  # warm-up
                fn()
            t0 = time.perf_counter()
            for _ in range(steps):
                fn()
            out[name] = steps / (time.perf_counter() - t0)
        out["versions"] = {"d3rlpy": d3rlpy.__version__, "torch": torch.__version__}
        out["threads"] = torch.get_num_threads()
        print(ROUND_TAG + json.dumps(out), flush=True)  # d3rlpy logs to stdout too


def ensure_peers_venv() -> Path:
    """.venv-peers/bin/python with d3rlpy, made on first use (a few minutes, from PyPI)."""
    py = PEERS_VENV / "bin" / "python"
    check = [str(py), "-c", "import d3rlpy"]
    if py.exists() and subprocess.run(check, capture_output=True).returncode == 0:
        return py
    print(f"building {PEERS_VENV} ({PEERS_TORCH}, then {PEERS_D3RLPY}) ...", file=sys.stderr)
    subprocess.run([sys.executable, "-m", "venv", str(PEERS_VENV)], check=True)
    pip = [str(py), "-m", "pip", "install", "-q"]
    subprocess.run([*pip, PEERS_TORCH], check=True)
    subprocess.run([*pip, PEERS_D3RLPY], check=True)
    return py


class D3rlpyWorker:
    """The d3rlpy side as a child process of .venv-peers's Python; round() runs one round."""

    def __init__(self, py: Path, npz: Path, steps: int, threads: int, seed: int):
        env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
        env.pop("PYTHONPATH", None)  # the worker must not see this project's packages
        cmd = [str(py), __file__, "--d3rlpy-worker", str(npz), "--steps", str(steps)]
        cmd += ["--threads", str(threads), "--seed", str(seed)]
        self.proc = subprocess.Popen(
            cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )

    def round(self) -> dict:
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()
        while True:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"the d3rlpy worker exited with {self.proc.wait()}")
            if line.startswith(ROUND_TAG):
                return json.loads(line[len(ROUND_TAG) :])

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


# ------------------------------------------------------------------ our side
class OurSide:
    """Our real stage functions (interface/orbit/pretrain.py) on one domain's data."""

    def __init__(self, domain: str, interfaces: int, episodes_per: int, seed: int):
        import dataclasses
        import importlib

        import torch

        from interface.orbit import OrbitAgent, make_config
        from interface.orbit.data import TrajectoryTensors
        from interface.orbit.experiments import collect_offline, make_user

        P = importlib.import_module("interface.orbit.pretrain")  # the package re-exports pretrain()
        self.P, self.torch, self.replace = P, torch, dataclasses.replace
        t0 = time.perf_counter()
        self.data = collect_offline(domain, [make_user(domain)], interfaces, episodes_per, seed)
        self.collect_s = time.perf_counter() - t0
        self.cfg = make_config(domain, "orbit", "paper")
        self.tt = TrajectoryTensors.from_dataset(self.data, self.cfg)
        torch.manual_seed(seed)
        self.agent = OrbitAgent(self.cfg)
        self.gen = torch.Generator().manual_seed(seed)
        self.log = P.JsonlLogger(None)
        self.cond = P.value_conditioning(self.agent, self.tt, self.cfg)  # e_phi(tau) per episode
        self.weights = P.advantage_weights(self.agent, self.tt, self.cond, self.cfg)
        self.hist = P.history_embeddings(self.agent, self.tt, self.cfg)  # cached e_eta, (M, k)

    def transitions(self, path: Path) -> dict:
        """The same transitions for d3rlpy: observation [s_t, e_phi(tau)], one-hot action."""
        import numpy as np

        tt, cfg = self.tt, self.cfg
        b, t = tt.flat_b, tt.flat_t  # episode order, then time: what MDPDataset expects
        obs = self.torch.cat([tt.states[b, t], self.cond(b, t)[0]], -1).numpy()
        actions = np.eye(cfg.n_actions, dtype=np.float32)[tt.actions[b, t].numpy()]
        last = (t == tt.lengths[b] - 1).numpy()
        terminal = tt.terminals[b, t].numpy() > 0.5
        np.savez(
            path,
            observations=obs.astype(np.float32),
            actions=actions,
            rewards=tt.value_rewards[b, t].numpy().astype(np.float32),
            terminals=(last & terminal).astype(np.float32),
            timeouts=(last & ~terminal).astype(np.float32),
            hidden=cfg.value_hidden,
            batch_size=cfg.batch_size,
            value_dropout=cfg.value_dropout,
            policy_dropout=cfg.policy_dropout,
            gamma=cfg.gamma,
            tau=cfg.target_tau,
            expectile=cfg.expectile,
            weight_temp=1.0 / cfg.beta2,  # our beta2 is a temperature, d3rlpy's an inverse one
        )
        if cfg.value_hidden != cfg.policy_hidden:
            raise ValueError("the d3rlpy side builds all three networks with one width")
        return {"transitions": int(len(obs)), "observation_dim": int(obs.shape[1])}

    def rates(self, steps: int) -> dict:
        P, cfg, tt, agent, gen, log = self.P, self.cfg, self.tt, self.agent, self.gen, self.log

        def values(n: int) -> None:
            P.train_values(agent, tt, self.cond, cfg, gen, log, n, progress=False)

        cached = self.replace(cfg, variant="no_history_encoder")  # pi on a given (M, k) table

        def policy_cached(n: int) -> None:
            c = self.replace(cached, policy_steps=n)
            P.train_policy(agent, tt, self.weights, c, gen, log, False, zero_reward_cond=self.hist)

        def policy_joint(n: int) -> None:
            c = self.replace(cfg, policy_steps=n, history_encoder_steps=n)
            P.train_policy(agent, tt, self.weights, c, gen, log, progress=False)

        out = {}
        for name, fn in (
            ("value_step", values),
            ("policy_step", policy_cached),
            ("policy_joint_history_encoder_step", policy_joint),
        ):
            fn(20)  # warm-up
            t0 = time.perf_counter()
            fn(steps)
            out[name] = steps / (time.perf_counter() - t0)
        return out


# ------------------------------------------------------------------ the comparison
def median(rounds: list[dict], key: str) -> float:
    return round(statistics.median(r[key] for r in rounds), 1)


def compare(ours: list[dict], peer: list[dict]) -> dict:
    v, p = median(ours, "value_step"), median(ours, "policy_step")
    iql, crit, act = (
        median(peer, "iql_step"),
        median(peer, "critic_step"),
        median(peer, "actor_step"),
    )
    whole = round(1.0 / (1.0 / v + 1.0 / p), 1)  # one value step + one policy step
    return {
        "steps_per_s": {
            "ours_value_step": v,
            "ours_policy_step (cached e_eta)": p,
            "ours_value_plus_policy_step": whole,
            "ours_policy_joint_history_encoder_step (no peer)": median(
                ours, "policy_joint_history_encoder_step"
            ),
            "d3rlpy_critic_step (Q + V + target sync)": crit,
            "d3rlpy_actor_step (weights + policy)": act,
            "d3rlpy_iql_step (critic + actor + sync)": iql,
        },
        "ratio_ours_over_d3rlpy": {
            "value stage (our value step / d3rlpy critic step)": round(v / crit, 2),
            "policy stage (our policy step / d3rlpy actor step)": round(p / act, 2),
            "whole IQL step (our value + policy / d3rlpy update)": round(whole / iql, 2),
        },
        "rounds": {"ours": ours, "d3rlpy": peer},
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=300, help="timed steps per measurement")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds per side")
    ap.add_argument("--domains", default="nav,lander")
    ap.add_argument("--interfaces", type=int, default=None, help="default: the paper's count")
    ap.add_argument("--episodes-per-interface", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--d3rlpy-worker", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.d3rlpy_worker is not None:
        d3rlpy_worker(args.d3rlpy_worker, args.steps, args.threads, args.seed)
        return

    import torch

    from interface.orbit.experiments import OFFLINE_INTERFACES
    from interface.threads import limit_threads

    limit_threads(args.threads)
    py = ensure_peers_venv()
    result: dict = {
        "command": "python " + " ".join(sys.argv),
        "threads": args.threads,
        "batch_size": 256,
        "timed_steps_per_measurement": args.steps,
        "rounds": args.rounds,
        "torch": torch.__version__,
        "load_average_1_5_15_start": [round(x, 2) for x in os.getloadavg()],
        "domains": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        for domain in [d for d in args.domains.split(",") if d]:
            interfaces = args.interfaces or OFFLINE_INTERFACES[domain]
            ours = OurSide(domain, interfaces, args.episodes_per_interface, args.seed)
            npz = Path(tmp) / f"{domain}.npz"
            info = ours.transitions(npz)
            mine, peer = [], []
            worker = D3rlpyWorker(py, npz, args.steps, args.threads, args.seed)
            for _ in range(args.rounds):
                mine.append(ours.rates(args.steps))
                peer.append(worker.round())
            worker.close()
            cfg = ours.cfg
            result["domains"][domain] = {
                "offline_data": {
                    "interfaces": interfaces,
                    "episodes": ours.data.n_episodes,
                    "collect_s": round(ours.collect_s, 1),
                    **info,
                },
                "hidden": [cfg.value_hidden, cfg.value_hidden],
                "d3rlpy_versions": peer[0]["versions"],
                **compare(mine, peer),
                "load_average_1_5_15_end": [round(x, 2) for x in os.getloadavg()],
            }
            row = result["domains"][domain]
            print(f"{domain}: " + json.dumps(row["steps_per_s"]), file=sys.stderr)
            print(f"{domain}: " + json.dumps(row["ratio_ours_over_d3rlpy"]), file=sys.stderr)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
