"""The console entry points exist and answer --help."""

from conftest import run_cli


def test_companion_help_lists_commands() -> None:
    result = run_cli("companion", "--help")
    assert result.returncode == 0
    assert "usage: companion" in result.stdout


def test_sim_bridge_help() -> None:
    result = run_cli("sim-bridge", "--help")
    assert result.returncode == 0
    assert "usage: sim-bridge" in result.stdout
