"""The package import rules of docs/architecture.md, checked on the sources with ``ast``.

Every import is found: ``import x``, ``from x import y``, relative imports (resolved to their
absolute module), imports inside functions, and ``importlib.import_module`` / ``find_spec`` /
``__import__`` calls with a literal module name.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from tests.conftest import REPO_ROOT, cli_env

# Project packages each package may import (besides itself, the standard library and
# third-party libraries). `sitl` sits on top; `cliutil` and `flightmodel` at the bottom.
ALLOWED: dict[str, frozenset[str]] = {
    "cliutil": frozenset(),
    "flightmodel": frozenset(),
    "companion": frozenset({"cliutil", "flightmodel"}),
    "sim_bridge": frozenset({"cliutil", "flightmodel"}),
    "sitl": frozenset({"cliutil", "flightmodel", "companion", "sim_bridge"}),
}
# `python -m sim_bridge` is the `sim-bridge` program, whose command line is sitl.cli (it adds
# fly and report to the emulator's own commands). No module imports a __main__.
EXCEPTIONS: dict[str, frozenset[str]] = {"sim_bridge/__main__.py": frozenset({"sitl"})}
# Subpackages that are pure (numpy in, numpy out) may import no other part of their package.
PURE_SUBPACKAGES = ("companion.formation",)

_DYNAMIC_IMPORTS = {"import_module", "find_spec", "__import__"}


def module_name(path: Path, root: Path) -> str:
    """Dotted module name of the source file ``path`` under ``root``."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(source: str, module: str, is_package: bool = False) -> set[str]:
    """Absolute names of every module that ``source`` (the module ``module``) imports."""
    package = module if is_package else module.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.add(name)
        elif isinstance(node, ast.Call):
            f = node.func
            fname = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)
            if (fname in _DYNAMIC_IMPORTS and node.args and isinstance(node.args[0], ast.Constant)
                    and isinstance(node.args[0].value, str)):
                out.add(node.args[0].value)
    return out


def violations(root: Path) -> list[str]:
    """Every import under ``root`` that breaks ALLOWED / EXCEPTIONS / PURE_SUBPACKAGES."""
    bad = []
    for pkg, allowed in ALLOWED.items():
        for path in sorted((root / pkg).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            mod = module_name(path, root)
            ok = allowed | {pkg} | EXCEPTIONS.get(rel, frozenset())
            for name in sorted(imported_modules(path.read_text(), mod, path.stem == "__init__")):
                top = name.split(".")[0]
                if top in ALLOWED and top not in ok:
                    bad.append(f"{rel}: imports {name} ({pkg} may not import {top})")
                for pure in PURE_SUBPACKAGES:
                    inside = mod == pure or mod.startswith(pure + ".")
                    if (inside and top == pure.split(".")[0]
                            and not (name == pure or name.startswith(pure + "."))):
                        bad.append(f"{rel}: imports {name} ({pure} is pure)")
    return bad


def test_packages_import_only_what_the_architecture_allows() -> None:
    assert violations(REPO_ROOT) == []


def test_every_top_level_package_has_a_rule_and_is_packaged() -> None:
    packages = {p.parent.name for p in REPO_ROOT.glob("*/__init__.py")}
    assert packages - {"tests", "benchmarks"} == set(ALLOWED)
    include = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "packages"]["find"]["include"]
    assert {p.rstrip("*") for p in include} == set(ALLOWED)


@pytest.mark.parametrize(
    ("modules", "forbidden"),
    [
        (("sim_bridge.vehicle", "sim_bridge.commands.vehicle", "sim_bridge.commands.swarm"),
         ("companion", "sitl")),
        (("companion.agent", "companion.cli", "companion.commands.run"), ("sim_bridge", "sitl")),
    ],
)
def test_importing_a_package_loads_none_it_may_not_import(modules: tuple[str, ...],
                                                          forbidden: tuple[str, ...]) -> None:
    """The same rule at run time: a fresh interpreter imports the modules; sys.modules then
    holds nothing of the forbidden packages."""
    code = (f"import sys\nfor m in {modules!r}: __import__(m)\n"
            f"print(sorted(m for m in sys.modules if m.split('.')[0] in {forbidden!r}))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, env=cli_env(),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def write(root: Path, rel: str, text: str) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


@pytest.fixture
def clean_tree(tmp_path: Path) -> Path:
    """A tree with every package and only allowed imports."""
    for pkg in ALLOWED:
        write(tmp_path, f"{pkg}/__init__.py", "")
    write(tmp_path, "sitl/cli.py", "from companion.cli import x\nimport sim_bridge.vehicle\n")
    write(tmp_path, "sim_bridge/__main__.py", "from sitl.cli import main\n")
    write(tmp_path, "companion/formation/law.py", "from .volume import v\nimport numpy\n")
    return tmp_path


def test_checker_accepts_a_clean_tree(clean_tree: Path) -> None:
    assert violations(clean_tree) == []


@pytest.mark.parametrize(
    ("rel", "text", "found"),
    [
        ("sim_bridge/endpoint.py", "from companion.errors import UserError\n", "companion.errors"),
        ("sim_bridge/vehicle.py", "def f():\n    import sitl.report\n", "sitl.report"),
        ("sim_bridge/commands/swarm.py",
         "import importlib.util\nimportlib.util.find_spec('companion.cli')\n", "companion.cli"),
        ("companion/agent.py", "import sim_bridge.autopilot as ap\n", "sim_bridge.autopilot"),
        ("companion/cli.py", "import importlib\nimportlib.import_module('sitl.cli')\n",
         "sitl.cli"),
        ("flightmodel/response.py", "from companion.formation import law\n",
         "companion.formation"),
        ("companion/formation/law.py", "from ..config import Mission\n", "companion.config"),
        ("cliutil/__init__.py", "from companion.errors import UserError\n", "companion.errors"),
    ],
)
def test_checker_finds_a_forbidden_import(clean_tree: Path, rel: str, text: str,
                                          found: str) -> None:
    write(clean_tree, rel, text)
    bad = violations(clean_tree)
    assert len(bad) == 1 and bad[0].startswith(f"{rel}: imports {found} ")
