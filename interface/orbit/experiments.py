"""The paper's simulation experiments: offline data, evaluation, fine-tuning curves, Table I/II.

Everything here composes the foundation's rollout/users/directional code with ORBIT: users
from interface/users/factory.py, the offline data from interface/collection.py, variants
from interface/orbit/variants.py. The CLI (server/cli/learn.py) only parses arguments and
prints.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from interface.centering import CENTERED_KEY, is_centered
from interface.collection import collect_offline  # re-exported: scripts import it from here
from interface.dataset import TrajectoryDataset
from interface.orbit.agent import OrbitAgent
from interface.orbit.config import OrbitConfig, make_config
from interface.orbit.finetune import FineTuner
from interface.orbit.guard import GuardConfig
from interface.orbit.pretrain import pretrain
from interface.orbit.variants import VARIANTS, get_variant, offline_subset, paper_table
from interface.streams import stream_seed
from interface.users.factory import USERS, default_user, make_user  # noqa: F401 (re-exported)

OFFLINE_INTERFACES = {"nav": 10, "lander": 20, "pushing": 12}
"""Directional interfaces used for the offline data (paper App. C), 100 episodes each."""
OFFLINE_EPISODES_PER_INTERFACE = 100
"""Episodes per directional interface in the paper's offline data (App. C)."""


def evaluate_interface(
    domain: str, interface: Any, user: Any, episodes: int, seed: int, stream: str = "test"
) -> dict:
    """Success and length on `episodes` evaluation episodes of `stream` (interface/streams.py)."""
    from interface.rollout import evaluate

    t0 = time.perf_counter()
    rng = np.random.default_rng(stream_seed("evaluation", seed, stream))
    out = evaluate(domain, interface, user, episodes, rng)
    out["wall_s"] = round(time.perf_counter() - t0, 3)
    out["stream"] = stream
    return out


def evaluate_directional(
    domain: str, user: Any, episodes: int, seed: int, stream: str = "test"
) -> dict:
    """A freshly calibrated directional interface (10 samples per direction, as in simulation)."""
    from interface.directional import DirectionalInterface

    rng = np.random.default_rng(stream_seed("directional_calibration", seed, stream))
    return evaluate_interface(
        domain, DirectionalInterface.calibrate(domain, user, rng), user, episodes, seed, stream
    )


def run_online(
    agent: OrbitAgent,
    tuner: FineTuner,
    domain: str,
    user: Any,
    episodes: int,
    seed: int,
    steps_fn: Callable[[int], tuple[int, int]] | None = None,
    progress: bool = True,
    stream: str = "test",
) -> list[dict]:
    """The live loop in simulation: one episode with the current policy, update, swap weights.

    The tuner's weights are loaded into `agent` after every update (as the server does), so
    evaluate the pretrained agent before calling this."""
    from tqdm import tqdm

    from interface.rollout import rollout

    live = agent.as_interface()  # acts with `agent`, whose policy weights are swapped in place
    rng = np.random.default_rng(stream_seed("online", seed, stream))
    curve = []
    prev_len = None
    for k in tqdm(range(episodes), desc="online", disable=not progress, mininterval=2):
        ep = rollout(domain, live, user, 1, rng)[0]
        n, m = steps_fn(prev_len or ep.length) if steps_fn else (None, None)
        logs = tuner.update(ep, n, m)
        live.load_policy_state_dict(tuner.policy_state_dict())
        prev_len = ep.length
        row = {
            "episode": k,
            "success": bool(ep.success),
            "length": ep.length,
            "update_s": round(logs["update_s"], 4),
        }
        if tuner.last_guard_event is not None:  # the guard swapped back after this episode
            row["guard_event"] = tuner.last_guard_event.to_dict()
        curve.append(row)
    return curve


def guard_summary(tuner: FineTuner) -> dict | None:
    """The guard's final status and every swap back, for a results file (None: unguarded)."""
    if tuner.guard is None:
        return None
    return {
        **tuner.guard.status(),
        "config": dataclasses.asdict(tuner.guard.cfg),
        "events": [e.to_dict() for e in tuner.guard.events],
    }


def online_from_scratch(
    cfg: OrbitConfig,
    domain: str,
    user: Any,
    episodes: int,
    seed: int,
    progress: bool = True,
    stream: str = "test",
) -> tuple[OrbitAgent, list[dict]]:
    """Q10: online RL with no offline data (NDA on, decoder trained, beta4 = 0); gradient steps
    per episode = length of the previous episode, capped at cfg.online_steps_cap (CPU budget)."""
    torch.manual_seed(seed)
    agent = OrbitAgent(cfg).eval()
    tuner = FineTuner(agent, None, cfg, seed=seed)
    cap = cfg.online_steps_cap

    def steps(prev_len: int) -> tuple[int, int]:
        k = min(prev_len, cap)
        return k, k

    curve = run_online(agent, tuner, domain, user, episodes, seed, steps, progress, stream)
    trained = tuner.agent
    trained.eval()
    return trained, curve


def smooth(xs: list[float], window: int = 20) -> list[float]:
    a = np.asarray(xs, float)
    c = np.cumsum(np.insert(a, 0, 0.0))
    out = [
        (c[i + 1] - c[max(0, i + 1 - window)]) / (i + 1 - max(0, i + 1 - window))
        for i in range(len(a))
    ]
    return [round(float(v), 4) for v in out]


# ---------------------------------------------------------------- Table I
# The rows (interface/orbit/variants.py): trained variants, the directional baseline, and the
# evaluation-only rows `orbit_greedy` / `orbit_sampled` (ORBIT's checkpoint of the same seed
# acting by argmax or by sampling, whatever the preset says: the paper does not say how its
# interface picks an action, so the tables show both).

EVAL_ONLY_FIELDS = ("greedy",)
"""OrbitConfig fields that change acting, not training: a checkpoint trained under a config that
differs only in these is reused by `ablation_cell` instead of being retrained."""


def reusable_checkpoint(path: Path | None, cfg: OrbitConfig) -> OrbitAgent | None:
    """The agent saved at `path` if it was trained under `cfg` (up to EVAL_ONLY_FIELDS), else None.

    Lets a changed evaluation setting be re-measured on finished cells without retraining."""
    if path is None or not path.exists():
        return None
    agent = OrbitAgent.load(path)

    def training_fields(c: OrbitConfig) -> dict:
        return {k: v for k, v in c.to_dict().items() if k not in EVAL_ONLY_FIELDS}

    if training_fields(agent.cfg) != training_fields(cfg):
        return None
    for k in EVAL_ONLY_FIELDS:
        setattr(agent.cfg, k, getattr(cfg, k))
    return agent


def evaluate_action_selection(
    variant: str,
    domain: str,
    user: Any,
    seed: int,
    episodes: int,
    ckpt_dir: Path | None,
    stream: str = "test",
) -> dict:
    """An evaluation-only row (`Variant.greedy` set): evaluate ORBIT's saved checkpoint of
    `seed` (no training)."""
    ckpt = ckpt_dir / f"orbit_seed{seed}.pt" if ckpt_dir else None
    if ckpt is None or not ckpt.exists():
        raise FileNotFoundError(
            f"{variant} evaluates ORBIT's checkpoint of seed {seed}, which is missing "
            f"({ckpt}): run variant 'orbit' for that seed first"
        )
    agent = OrbitAgent.load(ckpt)
    agent.cfg.greedy = get_variant(variant).greedy
    return evaluate_saved(
        agent, domain, user, seed, episodes, stream, evaluated_checkpoint=ckpt.name
    )


def evaluate_saved(
    agent: OrbitAgent,
    domain: str,
    user: Any,
    seed: int,
    episodes: int,
    stream: str = "test",
    **extra: Any,
) -> dict:
    """A cell for an agent trained earlier: its evaluation plus the training facts in its meta."""
    res = evaluate_interface(domain, agent.as_interface(), user, episodes, seed, stream)
    res.update(
        train_s=float(agent.meta.get("train_time_s", 0.0)),
        greedy=agent.cfg.greedy,
        dataset_success_rate=agent.meta.get("dataset_success_rate"),
        dataset_episodes=agent.meta.get("n_episodes"),
        **extra,
    )
    return res


def ablation_cell(
    variant: str,
    domain: str,
    scale: str,
    seed: int,
    episodes: int,
    log_dir: Path | None,
    progress: bool,
    datasets: dict,
    ckpt_dir: Path | None = None,
    preset: str = "paper",
    user_kind: str | None = None,
    stream: str = "test",
    offline_episodes: int = OFFLINE_EPISODES_PER_INTERFACE,
    device: str = "cpu",
) -> dict:
    """Train one (variant, seed) and evaluate it on `episodes` simulated episodes of `stream`.

    The simulated user (user_kind, default: the paper's PPO user where one exists) both
    produces the offline data and is the user at evaluation, with projection seed 0 as in the
    paper. A checkpoint already in ckpt_dir that was trained under the same config
    (reusable_checkpoint) is evaluated instead of retrained."""
    spec = get_variant(variant)
    user_kind = user_kind or default_user(domain)
    user = make_user(domain, user_kind, 0)
    tags = {"user": user_kind, "preset": preset, "stream": stream}
    if not spec.learned:
        return {**evaluate_directional(domain, user, episodes, seed, stream), **tags}
    if spec.greedy is not None:
        res = evaluate_action_selection(variant, domain, user, seed, episodes, ckpt_dir, stream)
        return {**res, **tags}
    cfg = make_config(domain, variant, scale, preset)
    cfg.extra["user"] = user_kind
    own_ckpt = ckpt_dir / f"{variant}_seed{seed}.pt" if ckpt_dir else None
    reused = reusable_checkpoint(own_ckpt, cfg) if spec.offline_stage else None
    if reused is not None:
        res = evaluate_saved(
            reused, domain, user, seed, episodes, stream, checkpoint_reused=own_ckpt.name
        )
        return {**res, **tags}
    if seed not in datasets:
        datasets[seed] = collect_offline(
            domain, [user], OFFLINE_INTERFACES[domain], offline_episodes, seed
        )
    data = datasets[seed]
    t0 = time.perf_counter()
    if not spec.offline_stage:
        agent, curve = online_from_scratch(
            cfg, domain, user, cfg.online_episodes, seed, progress, stream
        )
        extra = {"online_success_last100": float(np.mean([c["success"] for c in curve[-100:]]))}
    else:
        data = offline_subset(data, spec, seed)
        log = (log_dir / f"{variant}_seed{seed}.jsonl") if log_dir else None
        orbit_ckpt = ckpt_dir / f"orbit_seed{seed}.pt" if ckpt_dir else None
        shared = None
        if spec.shares_orbit_encoder and orbit_ckpt is not None and orbit_ckpt.exists():
            shared = OrbitAgent.load(orbit_ckpt)
        agent = pretrain(
            data, cfg, seed, log_path=log, progress=progress, encoder_from=shared, device=device
        )
        extra = {"encoder_shared_with_orbit": shared is not None}
    if own_ckpt is not None:
        agent.meta.update(variant=variant, scale=scale)
        agent.save(own_ckpt)
    train_s = time.perf_counter() - t0
    res = evaluate_interface(domain, agent.as_interface(), user, episodes, seed, stream)
    res.update(
        **tags,
        train_s=round(train_s, 1),
        dataset_success_rate=float(data.success.mean()),
        dataset_episodes=int(data.n_episodes),
        greedy=cfg.greedy,
        **extra,
    )
    return res


def aggregate(rows: dict[str, list[dict]]) -> dict[str, dict]:
    out = {}
    for v, cells in rows.items():
        s = np.array([c["success_rate"] for c in cells]) * 100
        ln = np.array([c["mean_length"] for c in cells])
        out[v] = {
            "success_mean": float(s.mean()),
            "success_std": float(s.std()),
            "length_mean": float(ln.mean()),
            "length_std": float(ln.std()),
            "n_seeds": len(cells),
            "per_seed": cells,
        }
    return out


def table_markdown(agg: dict[str, dict], paper: dict, title: str, header_note: str) -> str:
    lines = [
        f"# {title}",
        "",
        header_note,
        "",
        "| | Success rate (ours) | Episode length (ours) | seeds "
        "| Success rate (paper) | Episode length (paper) | success per seed (ours) "
        "| ours inside the paper's mean ± std |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for v, a in agg.items():
        p = paper.get(v)
        ps = (f"{p[0]:.1f} ± {p[1]:.1f}" if len(p) > 1 else f"{p[0]:.1f}") if p else "-"
        pl = f"{p[2]:.0f} ± {p[3]:.0f}" if p and len(p) > 2 else "-"
        one = a["n_seeds"] == 1  # a single seed has no spread to show
        sr = f"{a['success_mean']:.1f}" + ("" if one else f" ± {a['success_std']:.1f}")
        ln = f"{a['length_mean']:.0f}" + ("" if one else f" ± {a['length_std']:.0f}")
        row = VARIANTS[v].row if v in VARIANTS else v
        per_seed = ", ".join(f"{100 * c['success_rate']:.1f}" for c in a["per_seed"])
        # the issue's word "reproduces": our mean lies within the paper's reported spread
        inside = (
            "-"
            if not p or len(p) < 2
            else ("**yes**" if abs(a["success_mean"] - p[0]) <= p[1] else "no")
        )
        lines.append(
            f"| {row} | {sr} | {ln} | {a['n_seeds']} | {ps} | {pl} | {per_seed} | {inside} |"
        )
    return "\n".join(lines) + "\n"


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{id(text)}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def write_ablation_table(
    out: Path,
    domain: str,
    scale: str,
    variants: list[str],
    episodes: int,
    command: str,
    settings: dict | None = None,
) -> dict:
    """Aggregate every finished cell under out/cells into ablation.json and ablation.md.

    Several `orbit ablate` processes (e.g. one per seed) may share `out`: each cell is its own
    file, and the table is rebuilt from all of them after every cell."""
    rows: dict[str, list[dict]] = {}
    order = list(VARIANTS)  # the paper's row order, whatever order the cells ran in
    present = {f.name.rsplit("_seed", 1)[0] for f in (out / "cells").glob("*_seed*.json")}
    for v in sorted(
        present | set(variants), key=lambda v: order.index(v) if v in order else len(order)
    ):
        for f in sorted((out / "cells").glob(f"{v}_seed*.json")):
            rows.setdefault(v, []).append(json.loads(f.read_text()))
    commands = sorted({c.get("command", "") for cells in rows.values() for c in cells} - {""})
    command = "; ".join(commands) or command
    agg = aggregate(rows)
    paper = paper_table(domain)
    settings = settings or read_settings(out) or {}
    preset = settings.get("preset", "paper")
    steps = {
        k: getattr(make_config(domain, "orbit", scale, preset), k)
        for k in ("encoder_steps", "value_steps", "policy_steps", "lr")
    }
    result = {
        "settings": settings,
        "command": command,
        "commands": commands,
        "domain": domain,
        "scale": scale,
        "config_steps": steps,
        "eval_episodes": episodes,
        "results": agg,
        "paper": paper,
    }
    _write_atomic(out / "ablation.json", json.dumps(result, indent=2) + "\n")
    seeds = sorted({c["seed"] for cells in rows.values() for c in cells})
    note = (
        "Commands (one process per line, sharing this folder):  \n"
        + "".join(f"`{c}`  \n" for c in commands)
        + f"Preset: **{preset}** ({PRESET_NOTES.get(preset, '')}). "
        f"Simulated user: **{settings.get('user', '?')}** (the paper's sigma, lag and "
        f"projection; offline data and evaluation). Scale: {scale} ({steps}). "
        f"Stream: **{settings.get('stream', '?')}** ({episodes} evaluation episodes per seed; "
        f"interface/streams.py). Seeds {seeds} (mean ± std over the seeds finished); "
        "training on a shared 2-core CPU."
    )
    title = (
        "Table I: ablations, simulated navigation"
        if domain == "nav"
        else f"Table II: {domain}, simulated commands"
    )
    _write_atomic(out / "ablation.md", table_markdown(agg, paper, title, note))
    return result


def ablation_plan(out: Path, seeds: list[int], variants: list[str]) -> list[tuple[int, str]]:
    """The (seed, variant) cells of a sweep not yet on disk (out/cells/<variant>_seed<k>.json),
    in the order the serial sweep runs them: seed by seed, evaluation-only rows (which read
    ORBIT's checkpoint of the same seed) after the variants they depend on."""
    ordered = sorted(variants, key=lambda v: get_variant(v).greedy is not None)
    return [
        (seed, v)
        for seed in seeds
        for v in ordered
        if not (out / "cells" / f"{v}_seed{seed}.json").exists()
    ]


def sweep_settings(
    domain: str,
    scale: str,
    preset: str,
    user_kind: str | None,
    stream: str,
    episodes: int,
    offline_episodes: int = OFFLINE_EPISODES_PER_INTERFACE,
) -> dict:
    """What one ablation folder pins (out/settings.json). The offline episodes per interface
    appear only when they differ from the paper's 100, so folders made before the option
    existed still match."""
    settings = {
        "domain": domain,
        "scale": scale,
        "preset": preset,
        "user": user_kind or default_user(domain),
        "stream": stream,
        "episodes": episodes,
    }
    if offline_episodes != OFFLINE_EPISODES_PER_INTERFACE:
        settings["offline_episodes_per_interface"] = offline_episodes
    return settings


def sweep_offline_data(settings: dict, seed: int) -> TrajectoryDataset:
    """The offline data the cells of `seed` in a sweep folder trained on (before Q9's subset),
    collected again from its settings.json: collection is deterministic in the seed, so the
    diagnostics scripts need not store 1K episodes per seed."""
    domain = settings["domain"]
    per = settings.get("offline_episodes_per_interface", OFFLINE_EPISODES_PER_INTERFACE)
    user = make_user(domain, settings["user"], 0)
    return collect_offline(domain, [user], OFFLINE_INTERFACES[domain], per, seed)


def check_trained_on(agent: OrbitAgent, data: TrajectoryDataset) -> None:
    """Refuse `data` unless it has the episode and step counts `agent` recorded of its
    training data (pretrain's meta): re-collected data that drifted from what a checkpoint
    saw (a changed collector or user) would make a diagnostic silently wrong."""
    seen = (agent.meta.get("n_episodes"), agent.meta.get("n_steps"))
    if seen != (data.n_episodes, data.n_steps):
        raise ValueError(
            f"data has {data.n_episodes} episodes / {data.n_steps} steps; the checkpoint was "
            f"trained on {seen[0]} / {seen[1]}"
        )


CellReport = Callable[[int, int, int, str, dict], None]
"""Progress callback: (cells finished, cells in this run, seed, variant, the cell's result)."""


def run_ablation(
    domain: str,
    scale: str,
    seeds: list[int],
    out: Path,
    variants: list[str],
    episodes: int = 500,
    command: str = "",
    progress: bool = True,
    preset: str = "paper",
    user_kind: str | None = None,
    stream: str = "test",
    offline_episodes: int = OFFLINE_EPISODES_PER_INTERFACE,
    ray_address: str | None = None,
    threads: int = 1,
    report: CellReport | None = None,
    device: str = "cpu",
) -> dict:
    """Table I (nav) or Table II's lander column: every variant x seed -> JSON + Markdown.

    Each finished cell is written to out/cells/<variant>_seed<k>.json at once, so an
    interrupted run keeps what it finished, and a rerun skips finished cells. One folder holds
    one setting (domain, scale, preset, user, stream, episodes: out/settings.json); a run with
    another setting is refused rather than mixed into the table.

    ray_address: run each cell as a Ray task (interface/orbit/cluster.py) instead of one after
    the other here: "auto" (a running cluster, or the Ray this process already started),
    "local" (start one on this machine) or a cluster address. The cells, checkpoints and logs
    are the same files either way; on a cluster `out` must be a folder every node sees.
    threads: torch threads per Ray task (the serial run uses the caller's setting).
    device: where the offline stages train (pretrain's `device`; Q10's online run stays on the
    CPU). With Ray, "cuda" asks one GPU per task."""
    settings = sweep_settings(domain, scale, preset, user_kind, stream, episodes, offline_episodes)
    check_settings(out, settings)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    plan = ablation_plan(out, seeds, variants)
    result: dict = {}

    def finished(k: int, seed: int, v: str, cell: dict) -> None:
        nonlocal result
        cell.update(seed=seed, command=command)
        _write_atomic(out / "settings.json", json.dumps(settings, indent=2) + "\n")
        _write_atomic(out / "cells" / f"{v}_seed{seed}.json", json.dumps(cell, indent=2) + "\n")
        result = write_ablation_table(out, domain, scale, variants, episodes, command, settings)
        if report is not None:
            report(k, len(plan), seed, v, cell)

    cell_kwargs = dict(
        domain=domain,
        scale=scale,
        episodes=episodes,
        log_dir=out / "logs",
        progress=progress,
        ckpt_dir=out / "ckpt",
        preset=preset,
        user_kind=settings["user"],
        stream=stream,
        offline_episodes=offline_episodes,
        device=device,
    )
    if ray_address is not None:
        from interface.orbit.cluster import run_cells_on_ray

        run_cells_on_ray(plan, cell_kwargs, ray_address, threads, finished)
    else:
        datasets: dict = {}
        for k, (seed, v) in enumerate(plan, 1):
            finished(k, seed, v, ablation_cell(v, seed=seed, datasets=datasets, **cell_kwargs))
    return result or write_ablation_table(out, domain, scale, variants, episodes, command, settings)


PRESET_NOTES = {
    "paper": "the appendix's values unchanged; beta2 a temperature",
    "tuned": "our deviations, chosen on the validation stream: interface/orbit/config.py",
}


def read_settings(out: Path) -> dict | None:
    path = out / "settings.json"
    return json.loads(path.read_text()) if path.is_file() else None


def check_settings(out: Path, settings: dict) -> None:
    """Refuse a folder that holds another setting's cells (settings.json is written with the
    first cell)."""
    old = read_settings(out)
    if old is not None and old != settings:
        keys = [*settings, *(k for k in old if k not in settings)]
        diff = {k: (old.get(k), settings.get(k)) for k in keys if old.get(k) != settings.get(k)}
        raise ValueError(f"{out} holds cells of another setting (was, now): {diff}")
    if old is None and (out / "cells").is_dir() and any((out / "cells").iterdir()):
        raise ValueError(f"{out} holds cells with no settings.json (made by older code)")


# ------------------------------------------------------ recorded-gaze users (Fig. 4a setting)
def run_recorded(
    target: int,
    train_participants: list[int],
    out: Path,
    scale: str = "quick",
    interfaces: int = 12,
    episodes_per: int = 100,
    online_episodes: int = 200,
    seed: int = 0,
    command: str = "",
    progress: bool = True,
    pretrained: Path | None = None,
    beta4: float | None = None,
    preset: str = "paper",
    stream: str = "test",
    guard: GuardConfig | None = None,
    config_overrides: dict | None = None,
    trust_region_form: str | None = None,
    target_user: Any | None = None,
    heldout_user: Any | None = None,
    target_name: str | None = None,
    eval_episodes: int = 500,
    center: bool = False,
) -> dict:
    """Pretrain on recorded gaze of `train_participants` (their "offline" X2T session), then
    fine-tune online for `online_episodes` with participant `target` (its "default" session),
    against that person's own calibrated directional interface (20 samples per direction).

    pretrained: skip pretraining and fine-tune this checkpoint (made by an earlier run with the
    same participants, scale and seed: the offline data is rebuilt for the 50/50 batches).
    beta4, trust_region_form: fine-tuning trust-region weight and form (default: the
    checkpoint's config).
    guard: fine-tune under the guard (interface/orbit/guard.py); its swaps are in the result.
    config_overrides: OrbitConfig fields set on top of scale and preset for pretraining (e.g.
    fewer steps than the scale's).
    target_user: the person fine-tuned with instead of X2T participant `target` (e.g. a stored
    study participant, studies/store/replay.py), named `target_name` in the result; then
    heldout_user is that person's other recording (None: no held-out evaluation).
    eval_episodes: evaluation episodes of each score (directional, pretrained, fine-tuned).
    center: every X2T session's features centred on its own calibration
    (interface/users/recorded.py, CENTERING), for pretraining, fine-tuning and evaluation alike;
    the checkpoint's config says so (extra["centered_commands"])."""
    from interface.directional import DirectionalInterface

    out.mkdir(parents=True, exist_ok=True)
    t0, cpu0 = time.time(), time.process_time()
    if pretrained is not None:  # checked before the offline data is collected: fail fast
        agent = OrbitAgent.load(pretrained)
        if agent.cfg.domain != "nav":
            raise ValueError(
                f"{pretrained} is a {agent.cfg.domain!r} checkpoint; recorded gaze drives nav"
            )
        was = is_centered(agent.cfg)
        if was != center:
            raise ValueError(
                f"{pretrained} was pretrained {'with' if was else 'without'} centred commands; "
                f"pass {'--center' if was else '--no-center'}"
            )
    train_users = [
        make_user("nav", "recorded", p, session="offline", center=center)
        for p in train_participants
    ]
    data = collect_offline("nav", train_users, interfaces, episodes_per, seed)
    if pretrained is None:
        agent = pretrain(
            data,
            make_config(
                "nav", "orbit", scale, preset, **recorded_overrides(config_overrides, center)
            ),
            seed,
            log_path=out / "pretrain.jsonl",
            progress=progress,
        )
        agent.save(out / "pretrained.pt")
    ft_cfg = agent.cfg if beta4 is None else dataclasses.replace(agent.cfg, beta4=beta4)
    if trust_region_form is not None:
        ft_cfg = dataclasses.replace(ft_cfg, trust_region_form=trust_region_form)

    def score(interface: Any, u: Any) -> dict:
        return evaluate_interface("nav", interface, u, eval_episodes, seed, stream)

    def directional_of(u: Any) -> dict:  # that person's own interface, 20 samples per direction
        rng = np.random.default_rng(stream_seed("recorded_calibration", seed, stream))
        return score(DirectionalInterface.calibrate("nav", u, rng, 20), u)

    if target_user is None:
        user = make_user("nav", "recorded", target, session="default", center=center)
        heldout_user = make_user("nav", "recorded", target, session="offline", center=center)
    else:
        user = target_user
    directional = directional_of(user)
    offline_only = score(agent.as_interface(), user)
    # The online user replays the target's "default" recording, so the evaluations on `user`
    # draw from the gaze samples fine-tuning sees. Their "offline" recording is never used (the
    # target is not among the training people): scores there tell adapting to the person from
    # memorising their samples.
    heldout = None
    if heldout_user is not None:
        heldout = {
            "session": "offline" if target_user is None else heldout_user.describe(),
            "directional": directional_of(heldout_user),
            "orbit_pretrained": score(agent.as_interface(), heldout_user),
        }
    tuner = FineTuner(agent, data, ft_cfg, seed=seed, guard=guard)
    curve = run_online(
        agent, tuner, "nav", user, online_episodes, seed, progress=progress, stream=stream
    )
    tuned = score(tuner.agent.as_interface(), user)
    if heldout is not None:
        heldout["orbit_finetuned"] = score(tuner.agent.as_interface(), heldout_user)
    succ = [c["success"] for c in curve]
    res = {
        "command": command,
        "scale": scale,
        "preset": agent.cfg.extra.get("preset", preset),
        "stream": stream,
        "target_participant": target if target_user is None else target_name,
        "target_user": user.describe(),
        "pretrained_from": str(pretrained) if pretrained is not None else None,
        "beta4": ft_cfg.beta4,
        "trust_region_form": ft_cfg.trust_region_form,
        "centered_commands": center,
        "train_participants": train_participants,
        "offline_episodes": data.n_episodes,
        "offline_success_rate": float(data.success.mean()),
        "directional_target": directional,
        "orbit_pretrained_target": offline_only,
        "orbit_finetuned_target_eval": tuned,
        "target_heldout_session": heldout,
        "online_success_first50": float(np.mean(succ[:50])),
        "online_success_last50": float(np.mean(succ[-50:])),
        "online_curve": curve,
        "online_success_smoothed_20": smooth(succ),
        "mean_update_s": float(np.mean([c["update_s"] for c in curve])),
        "guard": guard_summary(tuner),
        "wall_s": round(time.time() - t0, 1),
        "cpu_s": round(time.process_time() - cpu0, 1),
    }
    (out / "recorded.json").write_text(json.dumps(res, indent=2) + "\n")
    plot_curve(res, out / "learning_curve.png")
    return res


def recorded_overrides(config_overrides: dict | None, center: bool) -> dict:
    """Pretraining's config overrides for recorded people: centred commands are marked in the
    config's extra (so a checkpoint says what it expects and is reused only for the same)."""
    over = dict(config_overrides or {})
    if center:
        over["extra"] = {**over.get("extra", {}), CENTERED_KEY: True}
    return over


def plot_curve(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ys = res["online_success_smoothed_20"]
    ax.plot(range(1, len(ys) + 1), ys, label="ORBIT, online fine-tuning (20-episode mean)")
    ax.axhline(
        res["directional_target"]["success_rate"],
        color="k",
        ls="--",
        label="directional interface (same person)",
    )
    ax.axhline(
        res["orbit_pretrained_target"]["success_rate"],
        color="tab:green",
        ls=":",
        label="ORBIT before fine-tuning (500-episode eval)",
    )
    swaps = [c["episode"] + 1 for c in res["online_curve"] if "guard_event" in c]
    for i, x in enumerate(swaps):
        ax.axvline(
            x, color="tab:red", lw=1, alpha=0.7, label="guard: swap back" if i == 0 else None
        )
    ax.set_xlabel("online episode")
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1.02)
    ax.set_title(
        f"Recorded gaze, participant {res['target_participant']} (pretrained on "
        f"{res['train_participants']}), beta4 = {res.get('beta4')}",
        fontsize=9,
    )
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ------------------------------------------------- leave-one-out over the recorded participants
CALIBRATION_CARRY_GAP = 0.30
"""A person's calibration "did not carry over" between their two recording sessions when their
directional interface's success differs by at least this much between them, with the worse one
below POOR_DIRECTIONAL (the leave-one-out table marks them)."""
POOR_DIRECTIONAL = 0.5


def calibration_did_not_carry(dir_a: float, dir_b: float) -> bool:
    return min(dir_a, dir_b) < POOR_DIRECTIONAL and abs(dir_a - dir_b) >= CALIBRATION_CARRY_GAP


def leave_one_out_row(res: dict) -> dict:
    """One person's line of the table, from their run_recorded result."""
    held = res["target_heldout_session"]

    def sr(d: dict) -> float:
        return float(d["success_rate"])

    def ln(d: dict) -> float:
        return float(d["mean_length"])

    row = {"participant": res["target_participant"], "train": res["train_participants"]}
    for name, dr, pre, ft in (
        (
            "tuned_session",
            res["directional_target"],
            res["orbit_pretrained_target"],
            res["orbit_finetuned_target_eval"],
        ),
        ("other_session", held["directional"], held["orbit_pretrained"], held["orbit_finetuned"]),
    ):
        row[name] = {
            "directional": sr(dr),
            "pretrained": sr(pre),
            "finetuned": sr(ft),
            "directional_steps": ln(dr),
            "pretrained_steps": ln(pre),
            "finetuned_steps": ln(ft),
            "finetuned_minus_pretrained": sr(ft) - sr(pre),
        }
    row["calibration_did_not_carry"] = calibration_did_not_carry(
        row["tuned_session"]["directional"], row["other_session"]["directional"]
    )
    row["online_first50"] = res["online_success_first50"]
    row["online_last50"] = res["online_success_last50"]
    g = res.get("guard") or {}
    row["guard_swaps"] = int(g.get("swaps", 0))
    row["guard_frozen"] = bool(g.get("frozen", False))
    row["guard_swap_episodes"] = [e["episode"] for e in g.get("events", [])]
    return row


def leave_one_out_summary(rows: list[dict], max_drop: float = 0.05) -> dict:
    """Means over people and the issue's two checks."""
    out: dict = {}
    for sess in ("tuned_session", "other_session"):
        out[sess] = {
            k: float(np.mean([r[sess][k] for r in rows]))
            for k in ("directional", "pretrained", "finetuned")
        }
    worst = min(
        min(r["tuned_session"]["finetuned_minus_pretrained"] for r in rows),
        min(r["other_session"]["finetuned_minus_pretrained"] for r in rows),
    )
    out["worst_finetuned_minus_pretrained"] = float(worst)
    out["no_one_ends_more_than_5_points_below_start"] = bool(worst >= -max_drop - 1e-12)
    both = [r[s] for r in rows for s in ("tuned_session", "other_session")]
    out["mean_finetuned_at_least_mean_directional"] = bool(
        np.mean([b["finetuned"] for b in both]) >= np.mean([b["directional"] for b in both])
    )
    out["mean_finetuned_both_sessions"] = float(np.mean([b["finetuned"] for b in both]))
    out["mean_directional_both_sessions"] = float(np.mean([b["directional"] for b in both]))
    out["calibration_did_not_carry"] = [
        r["participant"] for r in rows if r["calibration_did_not_carry"]
    ]
    return out


def leave_one_out_markdown(result: dict) -> str:
    s = result["settings"]
    lines = [
        "# Leave-one-out over the recorded X2T participants",
        "",
        "Commands (one process per line, sharing this folder):  ",
        *[f"`{c}`  " for c in result["commands"]],
        f"Pretraining: scale {s['scale']} with {s['config_overrides'] or 'no overrides'}, preset "
        f'{s["preset"]}, seed {s["seed"]}, on the other people\'s "offline" recording session '
        f"({s['interfaces']} directional interfaces x {s['episodes_per_interface']} episodes). "
        f'Fine-tuning: {s["online_episodes"]} online episodes on the person\'s "default" '
        f"session, beta4 = {s['beta4']}, trust-region form {s['trust_region_form']}, guard "
        f"{s['guard'] or 'off'}. Every success rate is over {s['eval_episodes']} evaluation "
        f"episodes of the {s['stream']} stream; steps are mean episode lengths."
        + (
            " Every session's gaze features are centred on its own calibration (`--center`)."
            if s.get("centered_commands")
            else ""
        ),
        "",
        "| person | session | directional | pretrained | fine-tuned | fine-tuned - pretrained "
        "| steps dir / pre / ft | online 1-50 -> 151-200 | guard swaps (episode) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        mark = " ⚑" if r["calibration_did_not_carry"] else ""
        for sess, label in (("tuned_session", "fine-tuned on"), ("other_session", "other")):
            d = r[sess]
            first = sess == "tuned_session"
            swaps = ", ".join(str(e) for e in r["guard_swap_episodes"]) or "-"
            online = f"{r['online_first50']:.2f} -> {r['online_last50']:.2f}"
            if r["guard_frozen"]:
                swaps += " (frozen)"
            lines.append(
                f"| {'P' + str(r['participant']) + mark if first else ''} | {label} "
                f"| {100 * d['directional']:.1f} | {100 * d['pretrained']:.1f} "
                f"| **{100 * d['finetuned']:.1f}** | {100 * d['finetuned_minus_pretrained']:+.1f} "
                f"| {d['directional_steps']:.0f} / {d['pretrained_steps']:.0f} / "
                f"{d['finetuned_steps']:.0f} "
                f"| {online if first else ''} "
                f"| {swaps if first else ''} |"
            )
    sm = result["summary"]
    lines += [
        "",
        "| mean | session | directional | pretrained | fine-tuned |",
        "|---|---|---|---|---|",
    ]
    for sess, label in (("tuned_session", "fine-tuned on"), ("other_session", "other")):
        m = sm[sess]
        lines.append(
            f"| all {len(result['rows'])} | {label} | {100 * m['directional']:.1f} "
            f"| {100 * m['pretrained']:.1f} | {100 * m['finetuned']:.1f} |"
        )
    lines += [
        "",
        f"⚑ calibration did not carry over: the directional interface is below "
        f"{100 * POOR_DIRECTIONAL:.0f} % on one session and at least "
        f"{100 * CALIBRATION_CARRY_GAP:.0f} points better on the other "
        f"(participants {sm['calibration_did_not_carry'] or 'none'}).",
        "",
        f"- No one ends more than 5 points below where fine-tuning started, on either session: "
        f"**{'yes' if sm['no_one_ends_more_than_5_points_below_start'] else 'no'}** (worst "
        f"{100 * sm['worst_finetuned_minus_pretrained']:+.1f} points).",
        f"- Mean fine-tuned success >= mean directional (both sessions): "
        f"**{'yes' if sm['mean_finetuned_at_least_mean_directional'] else 'no'}** "
        f"({100 * sm['mean_finetuned_both_sessions']:.1f} % vs "
        f"{100 * sm['mean_directional_both_sessions']:.1f} %).",
        "",
        "Learning curves: `curves/P<k>.png`; every number: `leave_one_out.json` and "
        "`P<k>/recorded.json`.",
    ]
    return "\n".join(lines) + "\n"


def run_leave_one_out(
    out: Path,
    participants: list[int],
    scale: str = "quick",
    preset: str = "tuned",
    online_episodes: int = 200,
    seed: int = 0,
    command: str = "",
    progress: bool = True,
    beta4: float | None = None,
    trust_region_form: str | None = None,
    guard: GuardConfig | None = None,
    stream: str = "test",
    config_overrides: dict | None = None,
    interfaces: int = 12,
    episodes_per: int = 100,
    eval_episodes: int = 500,
    only: list[int] | None = None,
    center: bool = False,
) -> dict:
    """For each person: pretrain on the other people (run_recorded), fine-tune on them, and one
    table of directional / pretrained / fine-tuned on both their sessions.

    Each person's run lives in out/P<k>/ (recorded.json, learning_curve.png, pretrained.pt):
    a finished person is skipped on a rerun, and a pretrained checkpoint trained under the same
    config is reused, so an interrupted run resumes. `only`: run just these of `participants`
    (each still trained on all the others), so that several processes or machines can share
    `out`, as `orbit ablate --only-seed` does. The table is rewritten after each person run
    here, and once at the end, from every person finished in `out`, whoever ran them."""
    import shutil

    out.mkdir(parents=True, exist_ok=True)
    (out / "curves").mkdir(exist_ok=True)
    overrides = dict(config_overrides or {})
    settings = {
        "participants": participants,
        "scale": scale,
        "preset": preset,
        "online_episodes": online_episodes,
        "seed": seed,
        "beta4": beta4,
        "trust_region_form": trust_region_form,
        "guard": dataclasses.asdict(guard) if guard is not None else None,
        "stream": stream,
        "config_overrides": config_overrides,
        "interfaces": interfaces,
        "episodes_per_interface": episodes_per,
        "eval_episodes": eval_episodes,
    }
    if center:  # only when set, so folders made before the option resume as they were
        settings["centered_commands"] = True
    if only is not None and not set(only) <= set(participants):
        raise ValueError(
            f"--only-participant {sorted(set(only) - set(participants))} is not "
            f"one of --participants {participants}"
        )
    check_settings(out, settings)
    _write_atomic(out / "settings.json", json.dumps(settings, indent=2) + "\n")
    for p in participants if only is None else [q for q in participants if q in only]:
        cell = out / f"P{p}"
        done = cell / "recorded.json"
        if not done.is_file():
            train = [q for q in participants if q != p]
            ck = cell / "pretrained.pt"
            want = make_config(
                "nav", "orbit", scale, preset, **recorded_overrides(overrides, center)
            )
            reuse = ck if reusable_checkpoint(ck, want) is not None else None
            run_recorded(
                p,
                train,
                cell,
                scale,
                interfaces,
                episodes_per,
                online_episodes,
                seed,
                command,
                progress,
                pretrained=reuse,
                beta4=beta4,
                preset=preset,
                stream=stream,
                guard=guard,
                config_overrides=overrides,
                trust_region_form=trust_region_form,
                eval_episodes=eval_episodes,
                center=center,
            )
            leave_one_out_table(out, participants, settings)  # a finished person shows at once
        shutil.copyfile(cell / "learning_curve.png", out / "curves" / f"P{p}.png")
    return leave_one_out_table(out, participants, settings)


def leave_one_out_table(out: Path, participants: list[int], settings: dict) -> dict:
    """Rewrite out/leave_one_out.{json,md} from every person of `participants` finished in
    `out` (in that order); the commands are each finished person's own."""
    runs = [
        json.loads((out / f"P{p}" / "recorded.json").read_text())
        for p in participants
        if (out / f"P{p}" / "recorded.json").is_file()
    ]
    rows = [leave_one_out_row(res) for res in runs]
    result = {
        "commands": sorted({res["command"] for res in runs}),
        "settings": settings,
        "rows": rows,
        "summary": leave_one_out_summary(rows),
    }
    _write_atomic(out / "leave_one_out.json", json.dumps(result, indent=2) + "\n")
    _write_atomic(out / "leave_one_out.md", leave_one_out_markdown(result))
    return result
