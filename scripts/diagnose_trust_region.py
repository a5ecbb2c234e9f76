"""Why the paper's trust region (beta4 = 1) made online fine-tuning worse: measurements.

Two modes, each writing one JSON file (results/diagnostics/trust_region/README.md reads them):

probe   Fine-tune a pretrained checkpoint for a few online episodes with the paper's trust
        region and, at every encoder step (Alg. 1 line 10), measure each term separately:
        the gradient norm of RPE, beta1 * VIB and beta4 * TR on e_phi's parameters and on the
        posterior means mu, the KL split into its mean part 0.5 sum (mu - mu_bar)^2 / sigma^2
        and its variance part, and the posterior sigmas of the frozen and the tuned encoder.
online  The outcome: `--episodes` online episodes with one trust-region setting (beta4, form),
        then a 500-episode evaluation, all on `--stream` (choices are made on "validation").
plot    Figures from those JSON files (`--inputs`): per-update gradient norms of each term
        (probe files) and 20-episode online success (online files).

    python scripts/diagnose_trust_region.py probe --ckpt CKPT --user recorded --target 5 \
        --train 0,1,2,3,4,6,7 --out results/diagnostics/trust_region/probe_recorded_p5.json
    python scripts/diagnose_trust_region.py online --ckpt CKPT --user recorded --target 5 \
        --train 0,1,2,3,4,6,7 --beta4 1 --form step_mean --out .../online_....json

`--ckpt` is made when missing (pretraining on the --train users' offline data at --scale and
--preset, seed 0, the same recipe as `orbit recorded`). A simulated user (--user ppo|scripted)
is pretrained on projection seed 0 and fine-tuned with projection seed --target.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from interface.orbit import losses as L  # noqa: E402
from interface.orbit.agent import OrbitAgent  # noqa: E402
from interface.orbit.config import make_config  # noqa: E402
from interface.orbit.experiments import (  # noqa: E402
    OFFLINE_INTERFACES,
    collect_offline,
    evaluate_interface,
    make_user,
    run_online,
)
from interface.orbit.finetune import FineTuner  # noqa: E402
from interface.orbit.pretrain import pretrain  # noqa: E402
from interface.rollout import rollout  # noqa: E402
from interface.streams import stream_seed  # noqa: E402


def offline_data(args: argparse.Namespace):
    """The offline dataset the checkpoint was (or is) pretrained on, rebuilt from its seed."""
    if args.user == "recorded":
        people = [int(p) for p in args.train.split(",")]
        users = [make_user("nav", "recorded", p, session="offline") for p in people]
        return collect_offline("nav", users, 12, 100, 0)
    return collect_offline(
        "nav", [make_user("nav", args.user, 0)], OFFLINE_INTERFACES["nav"], 100, 0
    )


def online_user(args: argparse.Namespace):
    if args.user == "recorded":
        return make_user("nav", "recorded", args.target, session=args.session)
    return make_user("nav", args.user, args.target)


def load_or_pretrain(args: argparse.Namespace, data) -> OrbitAgent:
    ckpt = Path(args.ckpt)
    if ckpt.is_file():
        return OrbitAgent.load(ckpt)
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    cfg = make_config("nav", "orbit", args.scale, args.preset)
    agent = pretrain(data, cfg, 0, log_path=ckpt.with_suffix(".jsonl"), progress=False)
    agent.save(ckpt)
    return agent


def grad_norm(grads: tuple) -> float:
    return float(torch.sqrt(sum((g.double() ** 2).sum() for g in grads if g is not None)))


def flat(grads: tuple) -> torch.Tensor:
    return torch.cat([g.reshape(-1) for g in grads if g is not None])


def quantiles(x: torch.Tensor) -> dict[str, float]:
    q = torch.quantile(x.double(), torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64))
    return {"p10": float(q[0]), "median": float(q[1]), "p90": float(q[2])}


class Probe:
    """FineTuner.encoder_probe: per-term gradients and the KL's anatomy at every encoder step."""

    def __init__(self, ft: FineTuner):
        self.ft = ft
        self.params = [p for p in ft.agent.traj_encoder.parameters() if p.requires_grad]
        self.rows: list[dict] = []
        self.update = 0

    def __call__(self, terms: dict, loss: torch.Tensor, post: dict) -> None:
        cfg = self.ft.cfg
        weighted = {"rpe": terms["rpe"], "vib_x_beta1": cfg.beta1 * terms["vib"]}
        if "trust_region" in terms:
            weighted["tr_x_beta4"] = cfg.beta4 * terms["trust_region"]
        mu, std, valid, k = post["mu"], post["std"], post["valid"], int(post["k"])
        row: dict = {"update": self.update, "k_offline": k}
        g_theta, g_mu = {}, {}
        for name, term in weighted.items():
            g_theta[name] = torch.autograd.grad(
                term, self.params, retain_graph=True, allow_unused=True
            )
            (g_mu[name],) = torch.autograd.grad(term, mu, retain_graph=True, allow_unused=True)
        off = valid.clone()
        off[k:] = False
        on = valid.clone()
        on[:k] = False
        row["n_valid_steps"] = {"offline": int(off.sum()), "online": int(on.sum())}
        for name in weighted:
            row[f"{name}_value"] = float(weighted[name].detach())
            row[f"{name}_grad_phi"] = grad_norm(g_theta[name])
            gm = g_mu[name]
            if gm is None:
                gm = torch.zeros_like(mu)
            per_step = gm.norm(dim=-1)  # |d term / d mu_t| at each step
            row[f"{name}_grad_mu_offline_mean"] = float(per_step[off].mean()) if off.any() else 0.0
            row[f"{name}_grad_mu_online_mean"] = float(per_step[on].mean()) if on.any() else 0.0
        if "tr_x_beta4" in weighted:
            a, b = flat(g_theta["rpe"]), flat(g_theta["tr_x_beta4"])
            row["cos_rpe_tr_phi"] = float(torch.dot(a, b) / (a.norm() * b.norm() + 1e-30))
            mu_bar, std_bar = post["mu_bar"], post["std_bar"]
            d2 = (mu[:k] - mu_bar).pow(2)
            var = std[:k].pow(2)
            mean_part = 0.5 * (d2 / var).sum(-1)
            var_part = 0.5 * (std_bar.pow(2) / var - 1 + (var / std_bar.pow(2)).log()).sum(-1)
            m = valid[:k]
            row["kl_mean_part"] = float(mean_part[m].mean())
            row["kl_var_part"] = float(var_part[m].mean())
            for part, x in (("mean_part", mean_part), ("var_part", var_part)):
                g = torch.autograd.grad(
                    cfg.beta4 * x[m].mean(), self.params, retain_graph=True, allow_unused=True
                )
                row[f"tr_{part}_grad_phi"] = grad_norm(g)
            row["sigma_tuned_offline"] = quantiles(std[:k].detach()[m].reshape(-1))
            row["sigma_ratio_offline"] = quantiles((std[:k].detach() / std_bar)[m].reshape(-1))
            row["delta_mu_offline"] = quantiles(d2.sum(-1).sqrt()[m])
            row["sigma_bar_offline"] = quantiles(std_bar[m].reshape(-1))
            row["kl_per_step_offline"] = quantiles((mean_part + var_part)[m])
            row["tr_sum_over_steps"] = float((mean_part + var_part)[m].sum())
        row["sigma_offline"] = quantiles(std.detach()[off].reshape(-1))
        if on.any():
            row["sigma_online"] = quantiles(std.detach()[on].reshape(-1))
        self.rows.append(row)


def online_codes_moved(ft: FineTuner, episodes: list) -> float:
    """Mean |e_phi(tau) - e_phi_bar(tau)| (final embedding) over the online episodes so far:
    how far fine-tuning moved the codes of this person's trajectories."""
    from interface.orbit.data import TrajectoryTensors

    data = TrajectoryTensors.from_episodes(episodes, ft.cfg, t_max=max(e.length for e in episodes))
    with torch.no_grad():
        ft.agent.traj_encoder.eval()
        mu, _, _ = ft.agent.traj_encoder(data.states, data.commands, data.labels)
        mu_bar, _, _ = ft.frozen_encoder(data.states, data.commands, data.labels)
    last = (data.lengths - 1).clamp_min(0)
    idx = torch.arange(data.n)
    return float((mu[idx, last] - mu_bar[idx, last]).norm(dim=-1).mean())


def probe(args: argparse.Namespace) -> dict:
    data = offline_data(args)
    agent = load_or_pretrain(args, data)
    cfg = dataclasses.replace(agent.cfg, beta4=args.beta4, trust_region_form=args.form)
    ft = FineTuner(agent, data, cfg, seed=0)
    pr = Probe(ft)
    ft.encoder_probe = pr
    user = online_user(args)
    live = agent.as_interface()
    rng = np.random.default_rng(stream_seed("online", 0, args.stream))
    eps, moved = [], []
    for u in range(args.updates):
        pr.update = u
        ep = rollout("nav", live, user, 1, rng)[0]
        eps.append(ep)
        ft.update(ep)
        live.load_policy_state_dict(ft.policy_state_dict())
        moved.append(online_codes_moved(ft, eps))
    return {
        "mode": "probe",
        "command": " ".join(["python", *sys.argv]),
        "checkpoint": args.ckpt,
        "user": args.user,
        "target": args.target,
        "session": args.session if args.user == "recorded" else None,
        "stream": args.stream,
        "beta1": cfg.beta1,
        "beta4": cfg.beta4,
        "trust_region_form": cfg.trust_region_form,
        "latent_dim": cfg.latent_dim,
        "finetune_n": cfg.finetune_n,
        "online_success": [bool(e.success) for e in eps],
        "online_code_shift": moved,
        "steps": pr.rows,
    }


def online(args: argparse.Namespace) -> dict:
    data = offline_data(args)
    agent = load_or_pretrain(args, data)
    cfg = dataclasses.replace(agent.cfg, beta4=args.beta4, trust_region_form=args.form)
    user = online_user(args)
    t0 = time.time()
    before = evaluate_interface(
        "nav", agent.as_interface(), user, args.eval_episodes, 0, args.stream
    )
    ft = FineTuner(agent, data, cfg, seed=0)
    curve = run_online(agent, ft, "nav", user, args.episodes, 0, progress=False, stream=args.stream)
    after = evaluate_interface(
        "nav", ft.agent.as_interface(), user, args.eval_episodes, 0, args.stream
    )
    succ = [c["success"] for c in curve]
    return {
        "mode": "online",
        "command": " ".join(["python", *sys.argv]),
        "checkpoint": args.ckpt,
        "user": args.user,
        "target": args.target,
        "session": args.session if args.user == "recorded" else None,
        "stream": args.stream,
        "beta4": cfg.beta4,
        "trust_region_form": cfg.trust_region_form,
        "before": before["success_rate"],
        "after": after["success_rate"],
        "after_mean_length": after["mean_length"],
        "online_quarters": [float(np.mean(succ[i : i + 50])) for i in range(0, len(succ), 50)],
        "online_success": succ,
        "wall_s": round(time.time() - t0, 1),
    }


def smooth20(xs: list) -> np.ndarray:
    a = np.asarray(xs, float)
    c = np.cumsum(np.insert(a, 0, 0.0))
    return np.array(
        [(c[i + 1] - c[max(0, i - 19)]) / (i + 1 - max(0, i - 19)) for i in range(len(a))]
    )


def plot(args: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [json.loads(Path(p).read_text()) for p in args.inputs]
    probes = [r for r in runs if r["mode"] == "probe"]
    onlines = [r for r in runs if r["mode"] == "online"]
    n = int(bool(probes)) + int(bool(onlines))
    fig, axes = plt.subplots(1, n, figsize=(6.2 * n, 3.8), squeeze=False)
    ax_i = 0
    if probes:
        ax = axes[0, ax_i]
        ax_i += 1
        for r, ls in zip(probes, ("-", "--", ":", "-."), strict=False):
            steps = r["steps"]
            x = np.arange(1, len(steps) + 1) / r["finetune_n"]
            for key, colour, name in (
                ("rpe_grad_phi", "tab:blue", "RPE"),
                ("tr_x_beta4_grad_phi", "tab:red", "beta4 TR"),
                ("vib_x_beta1_grad_phi", "tab:gray", "beta1 VIB"),
            ):
                y = [s.get(key, np.nan) for s in steps]
                ax.plot(x, y, ls=ls, color=colour, lw=1, label=f"{name} ({r['trust_region_form']})")
        ax.set_yscale("log")
        ax.set_xlabel("online update (20 encoder steps each)")
        ax.set_ylabel("|gradient| on e_phi's parameters")
        ax.set_title(
            f"encoder-step gradients, {probes[0]['user']} user {probes[0]['target']}", fontsize=9
        )
        ax.legend(fontsize=6, ncol=2)
    if onlines:
        ax = axes[0, ax_i]
        for r in onlines:
            y = smooth20(r["online_success"])
            lab = f"beta4 {r['beta4']:g}" + (f", {r['trust_region_form']}" if r["beta4"] else "")
            ax.plot(np.arange(1, len(y) + 1), y, label=f"{lab}: after {100 * r['after']:.0f} %")
        ax.axhline(onlines[0]["before"], color="k", ls=":", label="before fine-tuning")
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("online episode")
        ax.set_ylabel("success (20-episode mean)")
        ax.set_title(
            f"online fine-tuning, {onlines[0]['user']} user {onlines[0]['target']} "
            f"({onlines[0]['stream']})",
            fontsize=9,
        )
        ax.legend(fontsize=7)
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    print(f"-> {out}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("mode", choices=("probe", "online", "plot"))
    ap.add_argument("--ckpt", help="probe/online: the pretrained checkpoint (made if missing)")
    ap.add_argument("--inputs", nargs="*", default=[], help="plot: probe/online JSON files")
    ap.add_argument("--user", default="recorded", help="recorded | ppo | scripted")
    ap.add_argument("--target", type=int, default=5, help="participant / projection seed online")
    ap.add_argument("--session", default="default", help="recorded: session replayed online")
    ap.add_argument("--train", default="0,1,2,3,4,6,7", help="recorded: offline participants")
    ap.add_argument("--scale", default="quick")
    ap.add_argument("--preset", default="tuned")
    ap.add_argument("--beta4", type=float, default=1.0)
    ap.add_argument("--form", default="step_mean", choices=L.TRUST_REGION_FORMS)
    ap.add_argument("--updates", type=int, default=10, help="probe: online episodes")
    ap.add_argument("--episodes", type=int, default=200, help="online: episodes")
    ap.add_argument("--eval-episodes", type=int, default=500)
    ap.add_argument("--stream", default="validation")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    from interface.threads import limit_threads

    limit_threads(1)
    if args.mode == "plot":
        plot(args)
        return
    if not args.ckpt:
        ap.error("--ckpt is needed")
    res = probe(args) if args.mode == "probe" else online(args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"-> {out}")


if __name__ == "__main__":
    main()
