"""`companion run` / `companion ctl` bad input: one line on stderr, exit 2, no traceback."""

from __future__ import annotations

from tests.conftest import REPO_ROOT, run_cli

PAPER = str(REPO_ROOT / "configs" / "paper_tetrahedron.toml")


def test_run_unknown_agent():
    r = run_cli("companion", "run", PAPER, "--agent", "9", timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "no agent with id 9" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_run_bad_mavlink_url_and_missing_file(tmp_path):
    r = run_cli("companion", "run", PAPER, "--agent", "1", "--mavlink", "serial:/dev/x", timeout=60)
    assert r.returncode == 2 and "--mavlink" in r.stderr and "Traceback" not in r.stderr
    r = run_cli("companion", "run", str(tmp_path / "nope.toml"), "--agent", "1", timeout=60)
    assert r.returncode == 2 and "file not found" in r.stderr


def test_run_bad_schedule_response_or_autopilot():
    r = run_cli("companion", "run", PAPER, "--agent", "1", "--response", "wobbly", timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "--response: 'wobbly' unknown" in r.stderr and "px4_sih" in r.stderr
    r = run_cli("companion", "run", PAPER, "--agent", "1", "--autopilot", "inav", timeout=60)
    assert r.returncode == 2 and "--autopilot: 'inav' unknown" in r.stderr


def test_ctl_with_no_agent_running_reaches_nobody():
    r = run_cli(
        "companion", "ctl", PAPER, "abort", "--zenoh-base-port", "17690", "--timeout", "0.5",
        timeout=60,
    )  # fmt: skip
    assert r.returncode == 1 and "no agent" in r.stdout
