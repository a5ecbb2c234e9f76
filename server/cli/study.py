"""Subcommands of `orbit` (see server/cli/__init__.py): study analysis, simulation, monitor.

orbit simulate-study --db runs/sim.db --participants 4 --episodes-a 40 --episodes-b 60
orbit analyze --db runs/sim.db --out docs/report
orbit monitor --db runs/sim.db --port 8080 [--ckpt runs/sim/pretrained.pt]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import typer


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code=2)


def analyze(
    db: str = typer.Option(..., "--db", help="Episode store URL or SQLite path."),
    out: Path = typer.Option(
        ..., "--out", help="Directory for report.md, results.json and the PNG figures."
    ),
    study: str | None = typer.Option(
        None,
        "--study",
        help="Study name or id (default: the newest study with directional and ORBIT sessions).",
    ),
    window: int = typer.Option(
        10, help="Trailing window (episodes) of the success curves (Fig. 4a)."
    ),
    orbit_last: int = typer.Option(
        50, help="ORBIT episodes (the last ones) for Fig. 4b/4c and Fig. 5."
    ),
    heatmap_goal: int = typer.Option(0, help="Goal shown in the Fig. 5 heatmaps (0 = top right)."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON."),
) -> None:
    """Write the user-study report (Fig. 4a-c, Fig. 5, Table III) from an episode store."""
    from studies.analysis import AnalysisConfig
    from studies.analysis import analyze as run
    from studies.store import StoreError

    if window < 1 or orbit_last < 1:
        _fail("--window and --orbit-last must be >= 1")
    if not (db and ("://" in db or Path(db).is_file())):
        _fail(f"no database at {db!r} (give an existing SQLite file or a URL)")
    cfg = AnalysisConfig(window=window, orbit_last=orbit_last, heatmap_goal=heatmap_goal)
    try:
        command = (
            f"orbit analyze --db {db} --out {out}"
            + (f" --study {study}" if study else "")
            + "".join(
                f" --{k.replace('_', '-')} {v}"
                for k, v in (
                    ("window", window),
                    ("orbit_last", orbit_last),
                    ("heatmap_goal", heatmap_goal),
                )
                if v != {"window": 10, "orbit_last": 50, "heatmap_goal": 0}[k]
            )
        )
        res = run(db, out, study=study, cfg=cfg, command=command)
    except (StoreError, ValueError) as e:
        _fail(str(e))
    if as_json:
        typer.echo(json.dumps(res, indent=1))
    else:
        typer.echo(
            f"wrote {out / 'report.md'} ({len(res['participants'])} participants, "
            f"{len(res['survey'])} survey items)"
        )


def _parse_overrides(items: list[str]) -> dict:
    """KEY=VALUE strings -> OrbitConfig overrides, each value coerced to the field's type."""
    import dataclasses

    from interface.orbit.config import OrbitConfig

    fields = {f.name: f for f in dataclasses.fields(OrbitConfig)}
    defaults = OrbitConfig()
    out: dict = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or key not in fields:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE with KEY an OrbitConfig field")
        current = getattr(defaults, key)
        if current is None:  # an optional field (e.g. `int | None`): its annotation says the type
            kind = str(fields[key].type)
            if raw.lower() == "none":
                out[key] = None
            elif "int" in kind:
                out[key] = int(raw)
            elif "float" in kind:
                out[key] = float(raw)
            else:
                raise ValueError(f"--set {key}: optional field of type {kind} cannot be set here")
        elif isinstance(current, bool):
            if raw.lower() not in ("true", "false", "1", "0"):
                raise ValueError(f"--set {key}: expected true/false, got {raw!r}")
            out[key] = raw.lower() in ("true", "1")
        elif isinstance(current, int):
            out[key] = int(raw)
        elif isinstance(current, float):
            out[key] = float(raw)
        elif isinstance(current, str):
            out[key] = raw
        else:
            raise ValueError(
                f"--set {key}: field of type {type(current).__name__} cannot be set here"
            )
    return out


def simulate_study(
    db: str = typer.Option(
        ..., "--db", help="Episode store URL or SQLite path (created if absent)."
    ),
    participants: int = typer.Option(4, help="Study participants (recorded-gaze users)."),
    episodes_a: int = typer.Option(
        100, "--episodes-a", help="Phase A (directional) episodes (paper: 100)."
    ),
    episodes_b: int = typer.Option(
        200, "--episodes-b", help="Phase B (ORBIT fine-tuning) episodes (paper: 200)."
    ),
    offline_sessions: int = typer.Option(12, help="Offline sessions of the expert (paper: 12)."),
    offline_episodes: int = typer.Option(100, help="Episodes per offline session (paper: 100)."),
    offline_user: int = typer.Option(
        0, help="X2T participant who plays the expert (offline data)."
    ),
    include_offline_user: bool = typer.Option(True, help="Also run the expert through the study."),
    scale: str = typer.Option(
        "quick", help="ORBIT pretraining scale: paper, cpu, medium, quick or tiny."
    ),
    preset: str = typer.Option(
        "tuned", help="ORBIT preset: paper | tuned (the live server's, beta4 = 0)."
    ),
    stream: str = typer.Option(
        "test", help="test (reported numbers) | validation (for choices): interface/streams.py."
    ),
    encoder_steps: int | None = typer.Option(None, help="Override the preset's encoder steps."),
    value_steps: int | None = typer.Option(None, help="Override the preset's value steps."),
    policy_steps: int | None = typer.Option(None, help="Override the preset's policy steps."),
    orbit_set: list[str] = typer.Option(
        [],
        "--set",
        help="Any other OrbitConfig field, KEY=VALUE (repeatable), e.g. --set batch_size=128.",
    ),
    no_finetune: bool = typer.Option(
        False, "--no-finetune", help="Freeze the pretrained policy in phase B."
    ),
    study_name: str = typer.Option("simulated_user_study", help="Study name in the store."),
    seed: int = typer.Option(0, help="Seed of everything random."),
    ckpt_dir: Path | None = typer.Option(
        None, help="Save the pretrained checkpoint here (pretrained.pt)."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Run a simulated user study (recorded-gaze users, simulated survey answers) into a store."""

    from interface.threads import limit_threads
    from studies.simulate import SimulationConfig
    from studies.simulate import simulate_study as run

    limit_threads(1)
    overrides = {
        k: v
        for k, v in (
            ("encoder_steps", encoder_steps),
            ("value_steps", value_steps),
            ("policy_steps", policy_steps),
        )
        if v is not None
    }
    try:
        overrides.update(_parse_overrides(orbit_set))
    except ValueError as e:
        _fail(str(e))
    try:
        cfg = SimulationConfig(
            participants=participants,
            episodes_a=episodes_a,
            episodes_b=episodes_b,
            offline_sessions=offline_sessions,
            offline_episodes=offline_episodes,
            offline_user=offline_user,
            include_offline_user=include_offline_user,
            orbit_scale=scale,
            orbit_preset=preset,
            stream=stream,
            orbit_overrides=overrides,
            finetune=not no_finetune,
            study_name=study_name,
            seed=seed,
            checkpoint_dir=ckpt_dir,
        )
    except ValueError as e:
        _fail(str(e))
    log = (
        (lambda m: print(m, file=sys.stderr, flush=True))
        if as_json
        else (lambda m: print(m, flush=True))
    )
    try:
        # The shell command line, when run as `orbit ...` (not under a test runner).
        command = "orbit " + " ".join(sys.argv[1:]) if Path(sys.argv[0]).name == "orbit" else None
        summary = run(db, cfg, log=log, command=command)
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))
    if as_json:
        typer.echo(json.dumps(summary, indent=1, default=str))
    else:
        typer.echo(
            f"simulated study {summary['study']!r} (id {summary['study_id']}) in "
            f"{summary['total_s']} s"
        )


def monitor(
    db: str = typer.Option(..., "--db", help="Episode store URL or SQLite path."),
    port: int = typer.Option(
        8080, help="The monitor's own port (the FastAPI server uses another)."
    ),
    host: str = typer.Option("127.0.0.1", help="Interface to bind."),
    ckpt: Path | None = typer.Option(
        None, help="ORBIT checkpoint: embed episodes with its trajectory encoder."
    ),
    max_episodes: int = typer.Option(400, help="Most recent episodes kept in memory."),
    domain: str = typer.Option(
        "nav",
        help="Domain whose episodes to show (the 3-D arena is navigation's; "
        "other domains get latents, commands and plots).",
    ),
    seconds: float | None = typer.Option(
        None, help="Stop after this many seconds (default: run until Ctrl-C)."
    ),
    screenshot: Path | None = typer.Option(
        None,
        help="Save a PNG of the monitor from headless Chromium (/usr/bin/chromium), then exit.",
    ),
) -> None:
    """Serve the viser monitor: 3-D scene, trajectories, latents, command PCA, success and
    latency."""
    from server.monitor.app import Monitor, MonitorConfig

    if ckpt is not None and not ckpt.is_file():
        _fail(f"checkpoint {ckpt} not found")
    if not ("://" in db or Path(db).is_file()):
        _fail(f"no database at {db!r} (give an existing SQLite file or a URL)")
    try:
        mon = Monitor(
            MonitorConfig(
                db_url=db, host=host, port=port, ckpt=ckpt, max_episodes=max_episodes, domain=domain
            )
        )
    except ValueError as e:  # checkpoint of another domain
        _fail(str(e))
    mon.start()
    typer.echo(f"monitor on http://{host}:{mon.port}  ({len(mon.episodes)} episodes loaded)")
    if screenshot is not None:
        from server.monitor.screenshot import capture

        try:
            info = capture(f"http://127.0.0.1:{mon.port}/", screenshot)
        finally:
            mon.stop()
        typer.echo(
            f"wrote {info['path']} (canvas {info['canvas'][0]}x{info['canvas'][1]}, "
            f"webgl={info['webgl']})"
        )
        return
    try:
        deadline = None if seconds is None else time.monotonic() + seconds
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        mon.stop()


def replay(
    recording: Path = typer.Argument(
        ..., help="A session recording (*.orbitrec, docs/recording.md)."
    ),
    against: str | None = typer.Option(
        None,
        "--against",
        help="URL of a running server started with --control-clock client "
        "(default: an in-process server on a fresh temporary SQLite database).",
    ),
    token: str | None = typer.Option(None, "--token", help="That server's experimenter token."),
    speed: str = typer.Option(
        "max", "--speed", help="recorded: keep the recorded pacing; max: as fast as possible."
    ),
    ckpt: Path | None = typer.Option(
        None, "--ckpt", help="ORBIT checkpoint (recordings with ORBIT phases)."
    ),
    max_mismatches: int = typer.Option(50, help="List at most this many mismatches."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON."),
    out: Path | None = typer.Option(None, "--out", help="Also write the JSON report here."),
) -> None:
    """Play a recorded session back through the real server path; exit 1 if anything differs."""
    from server.recording.format import RecordingError
    from server.recording.replay import replay as run

    if speed not in ("recorded", "max"):
        _fail(f"--speed must be 'recorded' or 'max', got {speed!r}")
    try:
        res = run(
            recording,
            against=against,
            token=token,
            speed=speed,
            ckpt=ckpt,
            max_mismatches=max_mismatches,
        )
    except (RecordingError, ValueError, RuntimeError, OSError) as e:
        _fail(str(e))
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=1))
    if as_json:
        typer.echo(json.dumps(res, indent=1))
    else:
        m = res["messages"]
        typer.echo(
            f"{'MATCH' if res['match'] else 'MISMATCH'}: "
            f"{m['steps_replayed']}/{m['steps_expected']} steps, "
            f"{m['mismatch_count']} message mismatches"
            + (f", {res['store']['mismatch_count']} stored-row mismatches" if res["store"] else "")
        )
        for x in m["mismatches"] + (res["store"]["mismatches"] if res["store"] else []):
            typer.echo(f"  {x['where']}: {x['what']} expected={x['expected']} got={x['got']}")
    if not res["match"]:
        raise typer.Exit(code=1)


def register(app: typer.Typer) -> None:
    """Add this module's subcommands to the root app."""
    app.command("analyze")(analyze)
    app.command("simulate-study")(simulate_study)
    app.command("monitor")(monitor)
    app.command("replay")(replay)
