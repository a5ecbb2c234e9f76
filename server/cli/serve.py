"""`orbit serve`: run the study server (participant + experimenter pages, WebSocket, REST API)."""

from __future__ import annotations

from pathlib import Path

import typer

from server.settings import DEFAULT_CONTROL_HZ


def register(app: typer.Typer) -> None:
    """Add this module's subcommands to the root app."""

    @app.command()
    def serve(
        db: str = typer.Option(
            "sqlite:///orbit.db",
            "--db",
            help="Episode store URL (SQLite file by default; PostgreSQL URLs work).",
        ),
        host: str = typer.Option("127.0.0.1", "--host", help="Interface to bind."),
        port: int = typer.Option(8000, "--port", help="TCP port."),
        token: str = typer.Option(
            None,
            "--token",
            envvar="ORBIT_TOKEN",
            help="Experimenter token (default: a random one, printed at start-up).",
        ),
        ckpt: Path = typer.Option(
            None, "--ckpt", help="Pretrained ORBIT checkpoint for orbit phases."
        ),
        offline_npz: Path = typer.Option(
            None,
            "--offline-npz",
            help="Offline dataset (.npz) for fine-tuning when the protocol's offline study "
            "is not in --db.",
        ),
        runs_dir: Path = typer.Option(
            Path("runs/server"), "--runs-dir", help="Per-participant checkpoints, job logs."
        ),
        control_hz: float = typer.Option(
            DEFAULT_CONTROL_HZ, "--control-hz", help="Control-loop rate (steps/s)."
        ),
        featurizer: str = typer.Option(
            "appearance", "--featurizer", help="gaze featurizer (appearance | itracker)."
        ),
        log_level: str = typer.Option("info", "--log-level"),
        control_clock: str = typer.Option(
            "wall",
            "--control-clock",
            help="wall (live) | client (deterministic replay: `orbit replay --against`).",
        ),
        record_frames: bool = typer.Option(
            False,
            "--record-frames",
            help="Record every session's raw JPEG frames (personal data; docs/recording.md).",
        ),
        monitor_port: int = typer.Option(
            None,
            "--monitor-port",
            help="Also start the viser monitor (live trajectories) on this port; off by default.",
        ),
        finetune_guard: bool = typer.Option(
            True,
            "--finetune-guard/--no-finetune-guard",
            help="Keep the last policy that did well and swap back to it when online success "
            "falls clearly below it (interface/orbit/guard.py).",
        ),
        monitor_host: str = typer.Option(
            "127.0.0.1",
            "--monitor-host",
            help="Interface the monitor binds (it has no login: loopback unless you mean it).",
        ),
        instance_id: str = typer.Option(
            None,
            "--instance-id",
            help="Owner name of this server's open episodes (default HOST:PORT); servers "
            "sharing one database must differ in it, a restarted one should keep it.",
        ),
        lease_ttl: float = typer.Option(
            30.0,
            "--lease-ttl",
            help="Seconds without a lease renewal after which an open episode counts as its "
            "server's crash and any server sharing the database aborts it.",
        ),
        frame_processes: int = typer.Option(
            0,
            "--frame-processes",
            min=0,
            help="Featurise frames in this many gaze worker processes (0: in the server's "
            "threads); results/server/README.md measures both.",
        ),
        protocols: list[Path] = typer.Option(
            [],
            "--protocols",
            help="A folder of protocol files (.toml/.json) offered besides the shipped ones "
            "(repeatable).",
        ),
    ) -> None:
        """Serve a study: open http://HOST:PORT/ (experimenter page, needs the token)."""
        import uvicorn

        from server.app import create_app, uvicorn_options
        from server.settings import Settings

        if ckpt is not None and not ckpt.is_file():
            raise typer.BadParameter(f"checkpoint not found: {ckpt}", param_hint="--ckpt")
        kw = {} if token is None else {"token": token}
        try:
            settings = Settings(
                db_url=db,
                host=host,
                port=port,
                ckpt=ckpt,
                offline_npz=offline_npz,
                runs_dir=runs_dir,
                control_hz=control_hz,
                featurizer=featurizer,
                control_clock=control_clock,
                record_frames=record_frames,
                monitor_port=monitor_port,
                monitor_host=monitor_host,
                instance_id=instance_id,
                lease_ttl_s=lease_ttl,
                extra_protocol_dirs=list(protocols),
                finetune_guard=finetune_guard,
                frame_processes=frame_processes,
                **kw,
            )
        except ValueError as e:
            raise typer.BadParameter(str(e)) from None
        from studies.store import redacted_url

        # Never the password of a database URL; the token only when it was made here (a
        # token the user passed in is theirs already, and output ends up in logs).
        typer.echo(f"ORBIT study server on http://{host}:{port}/  (store: {redacted_url(db)})")
        if token is None:
            typer.echo(f"experimenter token (generated): {settings.token}")
        else:
            typer.echo("experimenter token: as given (--token / ORBIT_TOKEN)")
        if monitor_port is not None:
            typer.echo(f"viser monitor on http://{monitor_host}:{monitor_port}/")
        uvicorn.run(
            create_app(settings),
            host=host,
            port=port,
            log_level=log_level,
            **uvicorn_options(settings),
        )
