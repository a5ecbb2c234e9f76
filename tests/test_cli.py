from typer.testing import CliRunner

from server.cli import app


def test_root_help_lists_subcommands():
    result = CliRunner().invoke(app, ["--help"])
    assert result.exit_code == 0
    assert "version" in result.output


def test_version_reports_package():
    result = CliRunner().invoke(app, ["version"])
    assert result.exit_code == 0
    assert "orbit-hmi 0.1.0" in result.output
