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


def test_sim_bridge_fly_refuses_an_unknown_response_in_one_line() -> None:
    result = run_cli("sim-bridge", "fly", "configs/paper_tetrahedron.toml", "--response", "fast")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert lines == ["sim-bridge: error: --response: 'fast' unknown; use one of ideal, "
                     "realistic, px4_sih, arducopter"]
