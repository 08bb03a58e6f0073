"""Shared test fixtures: run the CLIs as real processes and never leave one behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent


def cli_command(program: str, *args: str) -> list[str]:
    """Command line for ``companion`` or ``sim-bridge`` run from this checkout."""
    module = {"companion": "companion", "sim-bridge": "sim_bridge"}[program]
    return [sys.executable, "-m", module, *args]


def cli_env() -> dict[str, str]:
    """Environment for child processes: this checkout first on the path, unbuffered output."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def run_cli(program: str, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    """Run a CLI to completion and capture its output (bounded by ``timeout`` seconds)."""
    return subprocess.run(
        cli_command(program, *args),
        cwd=REPO_ROOT,
        env=cli_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def stop_process(proc: subprocess.Popen, grace_s: float = 5.0) -> None:
    """Stop ``proc`` by its PID: SIGTERM, then SIGKILL after ``grace_s`` seconds."""
    if proc.poll() is not None:
        return
    try:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=grace_s)
    except ProcessLookupError:
        pass


@pytest.fixture
def spawn() -> Iterator:
    """Start CLI processes; every one still running at teardown is stopped by its PID."""
    started: list[subprocess.Popen] = []

    def _spawn(program: str, *args: str, **kwargs) -> subprocess.Popen:
        kwargs.setdefault("stdout", subprocess.PIPE)
        kwargs.setdefault("stderr", subprocess.PIPE)
        kwargs.setdefault("text", True)
        proc = subprocess.Popen(
            cli_command(program, *args), cwd=REPO_ROOT, env=cli_env(), **kwargs
        )
        started.append(proc)
        return proc

    yield _spawn
    for proc in started:
        stop_process(proc)
