"""Subcommands of `orbit` (see server/cli/__init__.py): offline data collection, evaluation.

`orbit collect` reproduces the paper's offline data: K default directional interfaces,
each calibrated with its own seed (interface/streams.py: offline_seed), each recording M
episodes with a simulated or recorded-gaze user, all written to the episode store (one
store session per interface, with its calibration samples). The paper: 10 x 100 = 1K
navigation episodes (about 98K steps), 20 x 100 for Lunar Lander. The recipe is
interface/collection.py, its filing in the store studies/collection.py.

`orbit evaluate` evaluates an interface kind over seeds (interface/evaluation.py).
These commands only parse arguments and print.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import typer


def collect(
    domain: str = typer.Option("nav", help="Domain: nav, pushing or lander."),
    interfaces: int = typer.Option(10, help="Directional interfaces, each with its own seed."),
    episodes_per_interface: int = typer.Option(100, help="Episodes per interface."),
    db: str = typer.Option(
        ..., help="Episode store: SQLite file path or SQLAlchemy URL (appended to)."
    ),
    seed: int = typer.Option(
        0, help="Offline-data seed 0..9; interface i uses seed * 1000 + i (interface/streams.py)."
    ),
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
    from studies.collection import CollectConfig, run_collection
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
    from interface.evaluation import run_evaluation
    from interface.orbit.agent import CheckpointError
    from studies.store.replay import display_spec, is_store_user, store_user

    opts: dict[str, Any] = {}
    if ckpt is not None:
        from interface.orbit import OrbitAgent
        from interface.threads import limit_threads

        limit_threads(1)
        try:
            domain = OrbitAgent.load(ckpt).cfg.domain
        except CheckpointError as e:
            typer.echo(f"orbit evaluate: {e}", err=True)
            raise typer.Exit(2) from e
        interface, opts["ckpt"] = "orbit", ckpt
        from interface.users.simulated import simulated_intent

        if participant is None and simulated_intent(user) is not None:
            participant = 0
    users = None
    if is_store_user(user):  # a study participant's stored gaze, the same person every seed
        spec = user

        def users(_seed: int) -> Any:
            return store_user(spec, domain)

        user = display_spec(spec)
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
            users=users,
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
