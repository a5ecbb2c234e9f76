"""`orbit`: one command, one subcommand per job.

Each module in this package adds its own subcommands through `register(app)`,
so parts of the system stay in their own files.
"""

from __future__ import annotations

import typer

from server.cli import collect, gaze, learn, serve, study

app = typer.Typer(
    name="orbit",
    help="ORBIT: offline-RL-bootstrapped adaptive gaze interfaces "
    "(simulation, training, live studies).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """ORBIT: offline-RL-bootstrapped adaptive gaze interfaces."""


@app.command()
def version() -> None:
    """Print the package version and the versions of the main libraries."""
    import importlib.metadata as md

    for pkg in ("orbit-hmi", "torch", "numpy", "sqlalchemy", "fastapi", "opencv-python-headless"):
        try:
            typer.echo(f"{pkg} {md.version(pkg)}")
        except md.PackageNotFoundError:
            typer.echo(f"{pkg} (not installed)")


for _module in (collect, learn, gaze, serve, study):
    _module.register(app)


def main() -> None:
    app()
