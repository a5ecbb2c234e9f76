"""Subcommands of `orbit` (see server/cli/__init__.py): offline data collection.

`orbit collect` reproduces the paper's offline data: K default directional interfaces,
each calibrated with its own seed (seed + i), each recording M episodes with a
simulated or recorded-gaze user, all written to the episode store (one store session
per interface, with its calibration samples). The paper: 10 x 100 = 1K navigation
episodes (about 98K steps), 20 x 100 for Lunar Lander.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import typer


@dataclass
class CollectConfig:
    """What `orbit collect` records."""

    domain: str = "nav"
    """Domain registry name (nav, pushing, lander)."""
    db: str = "runs/offline.db"
    """Episode store: a SQLite file path or any SQLAlchemy URL. Existing stores are appended to."""
    interfaces: int = 10
    """Number of directional interfaces, each calibrated with its own seed (paper: 10 nav, 20
    lander)."""
    episodes_per_interface: int = 100
    """Episodes recorded with each interface (paper: 100)."""
    seed: int = 0
    """Interface i uses seed + i for its calibration draws and its episodes."""
    user: str = "scripted"
    """"ppo" (the paper's PPO simulated user), "scripted" (shortest-path intent; "simulated" is
    read as this, its old name), both through the paper's command model, or "recorded" (real X2T
    gaze features)."""
    participants: list[int] = field(default_factory=lambda: [0])
    """Who the users are, cycled over the interfaces: recorded = participant ids recorded under the
    gaze data folder (X2T: 0..7);
    simulated = projection seeds (one fixed random 128x2 projection = one simulated person)."""
    samples_per_direction: int | None = None
    """Calibration samples per screen direction; None = the paper's 10 for simulated users,
    20 for recorded people (X2T recorded 20 per target)."""
    gaze_session: str = "offline"
    """Recorded users only: which X2T recording session to replay (offline | default).
    Offline collection uses the "offline" recording so that "default" stays unseen for
    evaluation."""
    batch: int = 500
    """Episodes rolled out in parallel per interface (numpy-batched domain and user)."""
    phase: str = "offline"
    """Session phase label written to the store."""


def _make_user(cfg: CollectConfig, participant: int) -> tuple[Any, str]:
    """The user for one interface, and the participant label the store files it under."""
    from interface.users import RecordedGazeUser
    from interface.users.simulated import make_simulated_user, simulated_intent

    intent = simulated_intent(cfg.user)
    if intent is not None:
        user = make_simulated_user(cfg.domain, intent, projection_seed=participant)
        c = user.config
        tag = "ppo-" if intent == "ppo" else ""  # scripted keeps the labels older stores have
        label = f"sim-{tag}{cfg.domain}-sigma{c.sigma:g}-lag{c.lag_prob:g}-proj{c.projection_seed}"
        return user, label
    if cfg.user == "recorded":
        return (
            RecordedGazeUser(cfg.domain, participant, session=cfg.gaze_session),
            f"x2t-P{participant}",
        )
    raise ValueError(f"--user must be 'ppo', 'scripted' or 'recorded', got {cfg.user!r}")


def _calibrate(cfg: CollectConfig, user: Any, rng: Any) -> tuple[Any, Any, Any, Any]:
    """Calibrate a directional interface, keeping the labelled samples for the store.

    Same draws, in the same order, as `interface.directional.calibrate_estimator`, which
    does not hand its samples back.
    """
    import numpy as np

    from interface.directional import DirectionalInterface, GazeEstimator
    from interface.users import CALIBRATION_DIRECTIONS

    feats, labels = [], []
    for d in range(len(CALIBRATION_DIRECTIONS)):
        feats.append(user.calibration_commands(d, cfg.samples_per_direction, rng))
        labels.append(np.full(cfg.samples_per_direction, d, np.int64))
    x, k = np.concatenate(feats), np.concatenate(labels)
    targets = CALIBRATION_DIRECTIONS[k]
    return DirectionalInterface(cfg.domain, GazeEstimator().fit(x, targets)), x, targets, k


def run_collection(cfg: CollectConfig, progress: bool = True) -> dict[str, Any]:
    """Record the offline dataset into the store; returns the summary (also what --json prints)."""
    import numpy as np
    from tqdm import tqdm

    from interface.domains import DOMAINS
    from interface.rollout import rollout, summarize
    from studies.store import EpisodeStore

    if cfg.domain not in DOMAINS:
        raise ValueError(f"unknown domain {cfg.domain!r}; known: {sorted(DOMAINS)}")
    if cfg.interfaces < 1 or cfg.episodes_per_interface < 1:
        raise ValueError("--interfaces and --episodes-per-interface must be >= 1")
    if cfg.samples_per_direction is None:
        cfg = replace(cfg, samples_per_direction=20 if cfg.user == "recorded" else 10)
    if cfg.samples_per_direction < 1:
        raise ValueError("--samples-per-direction must be >= 1")
    if not cfg.participants:
        raise ValueError("give at least one --participant")
    # Build every user before touching the store, so bad input (unknown user kind, missing
    # gaze recordings) fails before anything is written. Users are reset per rollout.
    users = {p: _make_user(cfg, p) for p in dict.fromkeys(cfg.participants)}
    t_start = time.perf_counter()
    rollout_s = write_s = 0.0
    per_interface = []
    all_episodes_summary: list[Any] = []
    with EpisodeStore(cfg.db) as store:
        before = store.counts()
        bar = tqdm(
            total=cfg.interfaces * cfg.episodes_per_interface,
            unit="ep",
            desc=f"collect {cfg.domain}",
            disable=not progress,
            file=sys.stderr,
        )
        for i in range(cfg.interfaces):
            seed_i = cfg.seed + i
            participant = cfg.participants[i % len(cfg.participants)]
            rng = np.random.default_rng(seed_i)
            user, label = users[participant]
            interface, feats, targets, labels = _calibrate(cfg, user, rng)
            t0 = time.perf_counter()
            episodes = rollout(
                cfg.domain,
                interface,
                user,
                cfg.episodes_per_interface,
                rng,
                batch=cfg.batch,
                meta={"seed": seed_i, "interface_index": i},
            )
            t1 = time.perf_counter()
            pid = store.get_or_add_participant(
                "recorded" if cfg.user == "recorded" else "simulated", label, meta=user.describe()
            )
            sid = store.start_session(
                pid,
                cfg.phase,
                interface.kind,
                meta={
                    "seed": seed_i,
                    "interface_index": i,
                    "user": user.describe(),
                    "interface": {"kind": interface.kind, "version": interface.version},
                    "collect": asdict(cfg),
                },
            )
            cid = store.add_calibration(
                sid,
                interface.kind,
                interface.to_dict(),
                feats,
                targets_xy=targets,
                target_labels=labels,
            )
            for ep in episodes:
                store.add_episode(ep, sid)  # one transaction per episode
                bar.update(1)
            store.end_session(sid)
            t2 = time.perf_counter()
            rollout_s += t1 - t0
            write_s += t2 - t1
            s = summarize(episodes)
            all_episodes_summary += [(e.success, e.length) for e in episodes]
            per_interface.append(
                {
                    "index": i,
                    "seed": seed_i,
                    "participant": label,
                    "participant_id": pid,
                    "session_id": sid,
                    "calibration_id": cid,
                    "success_rate": s["success_rate"],
                    "mean_length": s["mean_length"],
                }
            )
            bar.set_postfix(success=f"{s['success_rate']:.2f}", length=f"{s['mean_length']:.0f}")
        bar.close()
        after = store.counts()
        url, db_path = store.display_url, store.file_path
    wall = time.perf_counter() - t_start
    success = np.array([s for s, _ in all_episodes_summary], bool)
    lengths = np.array([n for _, n in all_episodes_summary], np.int64)
    import importlib.metadata as md
    import platform

    summary: dict[str, Any] = {
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "versions": {
            "orbit-hmi": md.version("orbit-hmi"),
            "numpy": np.__version__,
            "sqlalchemy": md.version("sqlalchemy"),
            "python": platform.python_version(),
        },
        "config": asdict(cfg),
        "store": url,
        "n_episodes": int(len(lengths)),
        "n_steps": int(lengths.sum()),
        "success_rate": float(success.mean()),
        "mean_length": float(lengths.mean()),
        "wall_time_s": round(wall, 3),
        "rollout_time_s": round(rollout_s, 3),
        "store_write_time_s": round(write_s, 3),
        "episodes_written_per_s": round(len(lengths) / write_s, 1) if write_s else None,
        "rows_added": {k: after[k] - before.get(k, 0) for k in after},
        "rows_total": after,
        "per_interface": per_interface,
    }
    if db_path is not None:  # after close(): the WAL is checkpointed into the file
        summary["file_size_bytes"] = db_path.stat().st_size
        summary["file_size_mb"] = round(db_path.stat().st_size / 2**20, 2)
    return summary


def collect(
    domain: str = typer.Option("nav", help="Domain: nav, pushing or lander."),
    interfaces: int = typer.Option(
        10, help="Directional interfaces, each calibrated with seed + i."
    ),
    episodes_per_interface: int = typer.Option(100, help="Episodes per interface."),
    db: str = typer.Option(
        ..., help="Episode store: SQLite file path or SQLAlchemy URL (appended to)."
    ),
    seed: int = typer.Option(0, help="Base seed; interface i uses seed + i."),
    user: str = typer.Option(
        "scripted", help="ppo (the paper's simulated user) | scripted | recorded (X2T)."
    ),
    participant: list[int] = typer.Option(
        [0],
        help="Repeatable. Recorded: participant id (X2T: 0..7); simulated: projection seed. "
        "Cycled over the interfaces.",
    ),
    samples_per_direction: int | None = typer.Option(
        None, help="Calibration samples per direction (default: 10 simulated, 20 recorded)."
    ),
    gaze_session: str = typer.Option("offline", help="Recorded users: X2T session to replay."),
    batch: int = typer.Option(500, help="Episodes rolled out in parallel."),
    out: Path | None = typer.Option(None, help="Also write the summary JSON to this file."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Record offline data: K calibrated directional interfaces x M episodes into the store."""
    from studies.store import StoreError

    cfg = CollectConfig(
        domain=domain,
        db=db,
        interfaces=interfaces,
        episodes_per_interface=episodes_per_interface,
        seed=seed,
        user=user,
        participants=list(participant),
        samples_per_direction=samples_per_direction,
        gaze_session=gaze_session,
        batch=batch,
    )
    try:
        summary = run_collection(cfg, progress=not as_json or sys.stderr.isatty())
    except (ValueError, StoreError, FileNotFoundError) as e:
        typer.echo(f"orbit collect: {e}", err=True)
        raise typer.Exit(2) from e
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(summary, indent=2) + "\n")
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
    else:
        typer.echo(
            f"{summary['n_episodes']} {domain} episodes ({summary['n_steps']} steps) from "
            f"{interfaces} interfaces -> {summary['store']}\n"
            f"success {summary['success_rate']:.3f}, mean length {summary['mean_length']:.1f}; "
            f"{summary['wall_time_s']:.1f} s wall ({summary['rollout_time_s']:.1f} s rollouts, "
            f"{summary['store_write_time_s']:.1f} s store writes)"
            + (f"; {summary['file_size_mb']} MiB" if "file_size_mb" in summary else "")
        )


# --------------------------------------------------------------------------------------
# `orbit evaluate` (foundation): evaluate an interface with a simulated or recorded user.
# Kept apart from `collect` above. Interfaces come from `build_interface`, so other
# interface kinds (e.g. ORBIT checkpoints via --ckpt) plug in without touching the loop.
# --------------------------------------------------------------------------------------


def build_eval_user(
    domain: str,
    user: str,
    seed: int,
    participant: int | None = None,
    gaze_session: str = "default",
    gaze_root: Path | None = None,
) -> Any:
    """The user to evaluate with. Simulated: the paper's command model, projection seed =
    participant if given, else the evaluation seed (one seed = one simulated person).
    Recorded: X2T participant `participant` (default 0) replayed from `gaze_session`.
    store:<db-url>#<study>/<code>: that study participant's stored gaze
    (studies/store/replay.py)."""
    from interface.users import RecordedGazeUser
    from interface.users.simulated import make_simulated_user, simulated_intent
    from studies.store.replay import is_store_user, store_user

    if is_store_user(user):
        return store_user(user, domain)
    intent = simulated_intent(user)
    if intent is not None:
        proj = seed if participant is None else participant
        return make_simulated_user(domain, intent, projection_seed=proj)
    if user == "recorded":
        return RecordedGazeUser(
            domain, 0 if participant is None else participant, root=gaze_root, session=gaze_session
        )
    raise ValueError(f"--user must be 'ppo', 'scripted' or 'recorded', got {user!r}")


def build_interface(
    kind: str, domain: str, user: Any, rng: Any, samples_per_direction: int, **options: Any
) -> Any:
    """An interface of `kind` for `domain` (calibrated on `user` where the kind needs it)."""
    if kind == "directional":
        from interface.directional import DirectionalInterface

        return DirectionalInterface.calibrate(domain, user, rng, samples_per_direction)
    if kind == "orbit":  # ORBIT helper: a trained checkpoint (--ckpt), any variant
        from interface.orbit import OrbitAgent

        agent = OrbitAgent.load(options["ckpt"])
        if agent.cfg.domain != domain:
            raise ValueError(f"checkpoint is for domain {agent.cfg.domain!r}, not {domain!r}")
        return agent.as_interface()
    raise ValueError(f"unknown --interface {kind!r} (known: directional, orbit)")


def run_evaluation(
    domain: str,
    interface_kind: str,
    episodes: int,
    seeds: list[int],
    user: str = "simulated",
    participant: int | None = None,
    samples_per_direction: int | None = None,
    gaze_session: str = "default",
    gaze_root: Path | None = None,
    batch: int = 500,
    domain_kw: dict[str, Any] | None = None,
    stream: str = "test",
    **interface_options: Any,
) -> dict[str, Any]:
    """Evaluate one interface kind over several seeds; per seed a fresh user (simulated:
    new projection), a fresh calibration and fresh episodes. Returns mean and std over seeds.
    stream: which seeds draw the calibration and the episodes (interface/streams.py)."""
    import numpy as np

    from interface.domains import DOMAINS
    from interface.rollout import evaluate
    from interface.streams import directional_evaluation_seeds

    if domain not in DOMAINS:
        raise ValueError(f"unknown domain {domain!r}; known: {sorted(DOMAINS)}")
    if episodes < 1 or not seeds:
        raise ValueError("--episodes must be >= 1 and at least one --seed is needed")
    from studies.store.replay import display_spec, is_store_user

    if samples_per_direction is None:  # paper: 10 in simulation, 20 with people
        samples_per_direction = 20 if user == "recorded" or is_store_user(user) else 10
    t0 = time.perf_counter()
    per_seed = []
    for seed in seeds:
        calib_ss, rollout_ss = directional_evaluation_seeds(seed, stream)
        u = build_eval_user(domain, user, seed, participant, gaze_session, gaze_root)
        iface = build_interface(
            interface_kind,
            domain,
            u,
            np.random.default_rng(calib_ss),
            samples_per_direction,
            **interface_options,
        )
        res = evaluate(
            domain,
            iface,
            u,
            episodes,
            np.random.default_rng(rollout_ss),
            batch=batch,
            domain_kw=domain_kw,
        )
        per_seed.append({"seed": seed, "user": u.describe(), **res})
    sr = np.array([r["success_rate"] for r in per_seed])
    ml = np.array([r["mean_length"] for r in per_seed])
    return {
        "interface": interface_kind,
        "domain": domain,
        "user": display_spec(user),
        "participant": participant,
        "episodes_per_seed": episodes,
        "seeds": list(seeds),
        "samples_per_direction": samples_per_direction,
        "stream": stream,
        "domain_kw": domain_kw or {},
        "success_rate": float(sr.mean()),
        "success_rate_std": float(sr.std()),
        "mean_length": float(ml.mean()),
        "mean_length_std": float(ml.std()),
        "per_seed": per_seed,
        "wall_time_s": round(time.perf_counter() - t0, 3),
    }


def evaluate_cmd(
    interface: str = typer.Option("directional", help="Interface kind: directional."),
    domain: str = typer.Option("nav", help="Domain: nav, pushing or lander."),
    episodes: int = typer.Option(500, help="Episodes per seed."),
    seed: list[int] = typer.Option([0], help="Repeatable: --seed 0 --seed 1 --seed 2."),
    user: str = typer.Option(
        "scripted",
        help="ppo (the paper's simulated user) | scripted | recorded (X2T gaze features) | "
        "store:<db-url>#<study>/<code> (a participant's stored gaze: studies/store/replay.py).",
    ),
    participant: int | None = typer.Option(
        None,
        help="Recorded: participant id (X2T: 0..7, default 0); simulated: projection seed "
        "(default: the evaluation seed).",
    ),
    samples_per_direction: int | None = typer.Option(
        None, help="Calibration samples per direction (default 10 simulated, 20 recorded)."
    ),
    gaze_session: str = typer.Option("default", help="Recorded users: X2T session to replay."),
    batch: int = typer.Option(500, help="Episodes rolled out in parallel."),
    out: Path | None = typer.Option(None, help="Also write the result JSON to this file."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
    ckpt: Path | None = typer.Option(
        None,
        help="ORBIT checkpoint to evaluate (implies --interface orbit and its domain; a "
        "simulated user then defaults to projection seed 0, the collect default).",
    ),
    stream: str = typer.Option(
        "test", help="test (reported numbers) | validation (for choices): interface/streams.py."
    ),
) -> None:
    """Evaluate an interface: success rate and mean episode length (timeouts count 200)."""
    from interface.orbit.agent import CheckpointError

    opts: dict[str, Any] = {}
    if ckpt is not None:
        import torch

        from interface.orbit import OrbitAgent

        torch.set_num_threads(1)
        try:
            domain = OrbitAgent.load(ckpt).cfg.domain
        except CheckpointError as e:
            typer.echo(f"orbit evaluate: {e}", err=True)
            raise typer.Exit(2) from e
        interface, opts["ckpt"] = "orbit", ckpt
        from interface.users.simulated import simulated_intent

        if participant is None and simulated_intent(user) is not None:
            participant = 0
    try:
        res = run_evaluation(
            domain,
            interface,
            episodes,
            list(seed),
            user,
            participant,
            samples_per_direction,
            gaze_session,
            batch=batch,
            stream=stream,
            **opts,
        )
    except (ValueError, FileNotFoundError, CheckpointError) as e:
        typer.echo(f"orbit evaluate: {e}", err=True)
        raise typer.Exit(2) from e
    res["command"] = " ".join(["orbit", *sys.argv[1:]]) if sys.argv else "orbit evaluate"
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=2) + "\n")
    if as_json:
        typer.echo(json.dumps(res, indent=2))
    else:
        typer.echo(
            f"{interface} on {domain} ({res['user']}), {episodes} episodes x {len(seed)} seeds: "
            f"success {res['success_rate']:.3f} +- {res['success_rate_std']:.3f}, "
            f"mean length {res['mean_length']:.1f} +- {res['mean_length_std']:.1f}"
        )


def register(app: typer.Typer) -> None:
    """Add this module's subcommands to the root app."""
    app.command("collect")(collect)
    app.command("evaluate")(evaluate_cmd)
