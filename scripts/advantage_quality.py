"""How well do a checkpoint's advantages tell good actions from bad ones? (offline data only).

    python scripts/advantage_quality.py DIR --seed K [--variants orbit,partial_traj_embedding]
        [--out FILE]

ORBIT's policy is advantage-weighted BC: min(exp(A / beta2), clip) on each logged (s, a). Its
quality is bounded by how well A(s, a; c) ranks the logged actions by how much they serve the
user's goal. In simulation the goal is known, so that can be measured directly on the offline
data the checkpoint was trained on (re-collected with the ablation's own seed and checked
against the checkpoint's record of it: no evaluation stream is read, test or validation).

For each logged step the *task oracle* is the action whose direction is closest to the
shortest path to the goal through the doors (interface/domains/navigation.py
`intended_velocity`, which the scripted user follows). It is an oracle of the task, not of
the PPO user: the PPO user's own sampled velocity often differs from it (it pushes diagonally
where a 4-action agent must go straight), so "optimal" below means "serves the goal on the
shortest path", not "what the user meant". The measures are

- `auc`: P(A of an oracle-optimal logged step > A of a non-optimal one) (0.5 = no signal);
- `weight_on_optimal`: the share of the AWR weight mass on oracle-optimal steps, beside
  `data_optimal` (their share of the steps: what plain BC puts on them);
- `weighted_alignment`: the AWR-weighted mean cosine between the logged action and the intended
  direction, beside `data_alignment` (unweighted: plain BC's);
- `ess`: the AWR weights' effective sample size as a fraction of the steps;
- `at_clip`: the fraction of steps whose weight is clipped;
- `q_argmax_optimal`: how often argmax_a Q(s, a; c) is the oracle action (does Q know the goal?);
- `goal_probe_full_embedding`: held-out accuracy of a logistic regression from e_phi's
  embedding of the whole trajectory to the goal. Caveat: that embedding has seen the last
  step, which in a successful episode lies at the goal, so the probe cannot tell "encodes the
  intent" from "encodes where the episode ended";
- `ppo_user_agrees_with_oracle` (PPO user only): how often the action nearest the PPO user's
  mean velocity is the task oracle's (the same for every row of a seed: it is the data's);
- with `--spot X,Y`: near that position (e.g. where where_orbit_fails.py says failures end),
  the share of each action among the oracle's, the logged and the AWR-weighted steps;
- the same AUC over the first and the second half of each episode (`auc_first_half`,
  `auc_second_half`): a prefix embedding knows less of the goal early on;
- the same AUC within the successful and within the failed episodes
  (`auc_successful_episodes`, `auc_failed_episodes`), the failed episodes' share of the steps
  and of the AWR weight mass (`data_failed_episodes`, `weight_on_failed_episodes`: plain BC
  puts the first on them, filtered BC none) and the mean advantage in each
  (`adv_mean_successful_failed`): a whole-trajectory embedding has seen how its episode ended.

DIR is an `orbit ablate` output folder (its ckpt/<variant>_seed<K>.pt and settings.json).

    python scripts/advantage_quality.py DIR --summarize OUTDIR

joins every OUTDIR/seed*.json with DIR's cells (their test-stream success, read, never chosen
on) into OUTDIR/summary.{json,md}: one table, and the rank correlation of each measure with
success over the checkpoints whose policy is AWR on e_eta.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from interface.dataset import TrajectoryDataset  # noqa: E402
from interface.domains.navigation import action_directions, intended_velocity  # noqa: E402
from interface.orbit.agent import OrbitAgent  # noqa: E402
from interface.orbit.data import TrajectoryTensors  # noqa: E402
from interface.orbit.experiments import check_trained_on, sweep_offline_data  # noqa: E402
from interface.orbit.losses import awr_weights  # noqa: E402
from interface.orbit.pretrain import (  # noqa: E402
    ValueConditioning,
    full_embedding,
    value_conditioning,
)
from interface.orbit.variants import offline_subset, variant_spec  # noqa: E402
from interface.users.ppo import load_policy, nav_observation  # noqa: E402


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n, tied values sharing the mean of their ranks."""
    order = x.argsort(kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(1, len(x) + 1)
    _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
    return (np.bincount(inv, weights=ranks) / counts)[inv]


def auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Mann-Whitney AUC of `scores` separating positive from negative (ties count half)."""
    pos, neg = positive.sum(), (~positive).sum()
    if pos == 0 or neg == 0:
        return float("nan")
    ranks = average_ranks(scores)
    return float((ranks[positive].sum() - pos * (pos + 1) / 2) / (pos * neg))


def ppo_user_directions(states: np.ndarray, goals: np.ndarray, n_actions: int) -> np.ndarray:
    """(M,) the action nearest the committed PPO navigation user's mean velocity (before its
    sampling noise and the command model): what the PPO user means, where the task oracle
    says what the task needs."""
    mean = np.clip(load_policy("nav").head(nav_observation(states, goals)), -1.0, 1.0)
    return (mean @ action_directions(n_actions).T).argmax(1)


def task_oracle(states: np.ndarray, goals: np.ndarray, n_actions: int) -> np.ndarray:
    """(M, n_actions) cosine of each action's direction with the shortest path to the goal."""
    return intended_velocity(states, goals) @ action_directions(n_actions).T


@torch.no_grad()
def step_values(
    agent: OrbitAgent, tens: TrajectoryTensors, cond: ValueConditioning | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """On every real step (flat_b/flat_t order): the advantage A(s, a; c) = min(Q1, Q2)_target
    - V that pretrain.advantage_weights turns into the AWR weights, and min(Q1, Q2)_target(s, .)
    over all actions, (M,) and (M, n_actions). cond: the values' conditioning, when the caller
    already has it (value_conditioning runs e_phi over the whole data)."""
    if cond is None:
        cond = value_conditioning(agent, tens, agent.cfg)
    b, t = tens.flat_b, tens.flat_t
    c, _ = cond(b, t)
    s, a = tens.states[b, t], tens.actions[b, t]
    q = torch.minimum(*agent.q_target(s, c))
    return q.gather(1, a[:, None]).squeeze(1) - agent.v(s, c), q


def goal_probe(z: torch.Tensor, goals: np.ndarray) -> float:
    """Held-out accuracy of a multinomial logistic regression from e_phi's whole-trajectory
    embedding to the goal (fit on the even episodes, scored on the odd ones)."""
    y = torch.as_tensor(goals, dtype=torch.int64)
    fit = torch.arange(len(y)) % 2 == 0
    mu, sd = z[fit].mean(0), z[fit].std(0).clamp_min(1e-6)
    x = (z - mu) / sd
    lin = torch.nn.Linear(z.shape[1], int(y.max()) + 1)
    opt = torch.optim.LBFGS(lin.parameters(), max_iter=200, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = (
            torch.nn.functional.cross_entropy(lin(x[fit]), y[fit])
            + 1e-3 * lin.weight.square().sum()
        )
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    with torch.no_grad():
        return float((lin(x[~fit]).argmax(1) == y[~fit]).float().mean())


@torch.no_grad()
def measure(
    agent: OrbitAgent,
    data: TrajectoryDataset,
    spot: tuple[float, float] | None = None,
    ppo_user: bool = False,
) -> dict:
    cfg = agent.cfg
    tens = TrajectoryTensors.from_dataset(data, cfg)
    b, t = tens.flat_b, tens.flat_t
    s, a = tens.states[b, t], tens.actions[b, t]
    cond = value_conditioning(agent, tens, cfg)
    adv_t, q = step_values(agent, tens, cond)
    adv = adv_t.numpy()
    w = awr_weights(adv_t, cfg.beta2, cfg.awr_clip, cfg.beta2_convention).numpy()
    step_goals = data.goals[b.numpy()]
    align = task_oracle(s.numpy(), step_goals, cfg.n_actions)  # (M, n_actions) cosines
    best = align.argmax(1)
    optimal = a.numpy() == best
    user = ppo_user_directions(s.numpy(), step_goals, cfg.n_actions) if ppo_user else None
    taken = align[np.arange(len(a)), a.numpy()]
    lengths = tens.lengths[b].numpy()
    first = t.numpy() < lengths / 2
    won = data.success[b.numpy()]  # the step's episode reached its goal
    # e_phi's embedding after each trajectory's last step: the conditioning's own table when the
    # values see the whole trajectory, else the last row of its per-step (prefix) table
    z_full = cond.table if cond.kind == "full" else full_embedding(cond.table, tens.lengths)
    torch.manual_seed(0)  # the goal probe's initialisation
    local = {}
    if spot is not None:  # the logged steps within SPOT_RADIUS of one position
        near = np.linalg.norm(s.numpy() - np.asarray(spot), axis=1) <= SPOT_RADIUS
        if not near.any():
            raise SystemExit(f"no logged step within {SPOT_RADIUS} of {spot}")
        n = cfg.n_actions

        def share(x: np.ndarray, weights: np.ndarray | None = None) -> list[float]:
            h = np.bincount(
                x[near], weights=None if weights is None else weights[near], minlength=n
            )
            return np.round(h / max(h.sum(), 1e-12), 3).tolist()

        local = {
            "spot": {
                "centre": list(spot),
                "radius": SPOT_RADIUS,
                "steps": int(near.sum()),
                "oracle_action_share": share(best),
                "logged_action_share": share(a.numpy()),
                "awr_weighted_action_share": share(a.numpy(), w),
                "weight_on_optimal": round(float(w[near & optimal].sum() / w[near].sum()), 4),
                **(
                    {"ppo_user_agrees_with_oracle": round(float((user == best)[near].mean()), 4)}
                    if ppo_user
                    else {}
                ),
            }
        }
    return {
        "variant": cfg.variant,
        "values_on": variant_spec(cfg).values_on,
        "steps": int(len(adv)),
        "auc": round(auc(adv, optimal), 4),
        "auc_first_half": round(auc(adv[first], optimal[first]), 4),
        "auc_second_half": round(auc(adv[~first], optimal[~first]), 4),
        "auc_successful_episodes": round(auc(adv[won], optimal[won]), 4),
        "auc_failed_episodes": round(auc(adv[~won], optimal[~won]), 4),
        "data_failed_episodes": round(float((~won).mean()), 4),
        "weight_on_failed_episodes": round(float(w[~won].sum() / w.sum()), 4),
        "adv_mean_successful_failed": [
            round(float(adv[won].mean()), 4),
            round(float(adv[~won].mean()), 4),
        ],
        "data_optimal": round(float(optimal.mean()), 4),
        "weight_on_optimal": round(float(w[optimal].sum() / w.sum()), 4),
        "data_alignment": round(float(taken.mean()), 4),
        "weighted_alignment": round(float((w * taken).sum() / w.sum()), 4),
        "ess": round(float(w.sum() ** 2 / (w**2).sum() / len(w)), 4),
        "at_clip": round(float((w >= cfg.awr_clip * (1 - 1e-6)).mean()), 4),
        "adv_mean_std": [round(float(adv.mean()), 4), round(float(adv.std()), 4)],
        "q_argmax_optimal": round(float((q.argmax(1).numpy() == best).mean()), 4),
        "goal_probe_full_embedding": round(goal_probe(z_full, data.goals), 4),
        **(
            {"ppo_user_agrees_with_oracle": round(float((user == best).mean()), 4)}
            if ppo_user
            else {}
        ),
        **local,
    }


SPOT_RADIUS = 0.12
"""--spot: the logged steps this close to the position (two action lengths) are summarised."""
AWR_ON_E_ETA = ("orbit", "no_nda", "no_vib", "partial_traj_embedding")
"""Rows whose stage 3 is the same recipe (AWR on e_eta), so their weights are what differs."""
COLUMNS = (
    "auc",
    "auc_first_half",
    "auc_successful_episodes",
    "auc_failed_episodes",
    "weight_on_failed_episodes",
    "weight_on_optimal",
    "weighted_alignment",
    "ess",
    "at_clip",
    "q_argmax_optimal",
    "goal_probe_full_embedding",
)


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation (ties get average ranks: checkpoints sharing e_phi share
    its goal probe)."""
    rx, ry = average_ranks(x), average_ranks(y)
    if rx.std() == 0 or ry.std() == 0:
        return float("nan")  # a constant measure has no rank order
    return float(np.corrcoef(rx, ry)[0, 1])


def summarize(folder: Path, outdir: Path) -> dict:
    rows = []
    for f in sorted(outdir.glob("seed*.json")):
        seed = json.loads(f.read_text())["seed"]
        for r in json.loads(f.read_text())["rows"]:
            cell = json.loads((folder / "cells" / f"{r['variant']}_seed{seed}.json").read_text())
            rows.append({**r, "seed": seed, "test_success": cell["success_rate"]})
    rows.sort(key=lambda r: (r["variant"], r["seed"]))
    same = [r for r in rows if r["variant"] in AWR_ON_E_ETA]
    success = np.array([r["test_success"] for r in same])
    corr = {c: round(spearman(np.array([r[c] for r in same]), success), 2) for c in COLUMNS}
    out = {"rows": rows, "spearman_with_test_success": corr, "over": list(AWR_ON_E_ETA)}
    out["n_checkpoints"] = len(same)
    spots = {tuple(r["spot"]["centre"]) for r in rows if "spot" in r}
    spot_col = f" weight_on_optimal near {spots.pop()} |" if len(spots) == 1 else ""
    head = "| row | seed | " + " | ".join(COLUMNS) + " |"
    lines = [head + spot_col + " test success % |", "|" + "---|" * (len(COLUMNS) + 3)]
    lines[1] += "---|" if spot_col else ""
    for r in rows:
        cols = " | ".join(f"{r[c]:.3f}" for c in COLUMNS)
        at_spot = f" {r['spot']['weight_on_optimal']:.3f} |" if spot_col else ""
        lines.append(
            f"| {r['variant']} | {r['seed']} | {cols} |{at_spot} {100 * r['test_success']:.1f} |"
        )
    lines += [
        "",
        f"Spearman rank correlation with test success over the {len(same)} checkpoints of "
        f"{', '.join(AWR_ON_E_ETA)}: " + ", ".join(f"{c} {v:+.2f}" for c, v in corr.items()),
    ]
    (outdir / "summary.json").write_text(json.dumps(out, indent=2) + "\n")
    (outdir / "summary.md").write_text("\n".join(lines) + "\n")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("dir")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--variants", default="orbit,partial_traj_embedding")
    ap.add_argument("--out")
    ap.add_argument("--summarize", metavar="OUTDIR")
    ap.add_argument("--spot", help="X,Y: also the action shares near this position")
    a = ap.parse_args(argv)
    folder = Path(a.dir)
    if a.summarize:
        print(json.dumps(summarize(folder, Path(a.summarize))["spearman_with_test_success"]))
        return 0
    if a.seed is None:
        ap.error("--seed is required (or --summarize)")
    settings = json.loads((folder / "settings.json").read_text())
    if settings["domain"] != "nav":
        raise SystemExit("the oracle (intended_velocity) is navigation's")
    data = sweep_offline_data(settings, a.seed)
    spot = tuple(float(v) for v in a.spot.split(",")) if a.spot else None
    ppo = settings["user"] == "ppo"
    rows = []
    for name in a.variants.split(","):
        agent = OrbitAgent.load(folder / "ckpt" / f"{name}_seed{a.seed}.pt")
        if not variant_spec(agent.cfg).trajectory_encoder:
            raise SystemExit(f"{name}: no trajectory embedding to condition the values on")
        sub = offline_subset(data, variant_spec(agent.cfg), a.seed)
        check_trained_on(agent, sub)
        rows.append(measure(agent.eval(), sub, spot, ppo_user=ppo))
        print(json.dumps(rows[-1]), flush=True)
    out = {
        "command": "python scripts/advantage_quality.py " + " ".join(argv or sys.argv[1:]),
        "data": f"the seed-{a.seed} offline data ({data.n_episodes} episodes, {settings['user']}"
        " user), re-collected; no evaluation stream read",
        "seed": a.seed,
        "rows": rows,
    }
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
