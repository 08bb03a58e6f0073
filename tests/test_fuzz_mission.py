"""Fuzzing mission files (hypothesis): generated TOML documents -- the paper mission with one
value replaced by a random value, type or nesting; random text; random bytes -- go through
``companion.config.load_mission`` and ``companion check`` in-process. The only outcomes
allowed: success, or a one-line UserError (exit 2 for the command). Never another exception.
Bounded: a fixed number of examples per test and no per-example deadline, < 30 s in all.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from companion.cli import main
from companion.config import load_mission
from companion.errors import UserError
from tests.conftest import REPO_ROOT

PAPER = REPO_ROOT / "configs" / "paper_tetrahedron.toml"
BASE: dict[str, Any] = tomllib.loads(PAPER.read_text(encoding="utf-8"))

FUZZ = settings(max_examples=40, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# ---------------------------------------------------------------- a minimal TOML writer


def toml_value(v: Any) -> str:
    """``v`` as a TOML inline value (test scaffolding; every document is checked to parse)."""
    if isinstance(v, Nested):
        return "[" * v.depth + "1.0" + "]" * v.depth
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string (\uXXXX escapes)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{json.dumps(str(k))} = {toml_value(x)}"
                                for k, x in v.items()) + " }"
    raise TypeError(type(v))


def toml_document(d: dict[str, Any]) -> str:
    return "".join(f"{json.dumps(str(k))} = {toml_value(v)}\n" for k, v in d.items())


def paths(obj: Any, loc: tuple = ()) -> list[tuple]:
    """Every location in ``obj`` (the root excluded): keys of tables and indices of arrays."""
    out = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.append((*loc, k))
            out += paths(v, (*loc, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out.append((*loc, i))
            out += paths(v, (*loc, i))
    return out


BASE_PATHS = paths(BASE)
FIELDS = sorted({str(p[-1]) for p in BASE_PATHS if isinstance(p[-1], str)})

numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([1e308, -1e308, 1e6, 1e7, -1e12, 0.0, -0.0, 5e-324, math.nan, math.inf]),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
)
scalars = st.one_of(numbers, st.booleans(), st.text(max_size=12), st.sampled_from(FIELDS))


class Nested:
    """``depth`` arrays around 1.0, written by :func:`toml_value` without recursing (a real
    nested list would overflow hypothesis's own printing of the example)."""

    def __init__(self, depth: int) -> None:
        self.depth = depth

    def __repr__(self) -> str:
        return f"Nested({self.depth})"


def nested(depth: int) -> Nested:
    return Nested(depth)


values = st.one_of(
    scalars,
    st.recursive(scalars, lambda kids: st.lists(kids, max_size=4)
                 | st.dictionaries(st.sampled_from(FIELDS) | st.text(max_size=4), kids,
                                   max_size=3), max_leaves=12),
    st.sampled_from([2, 3, 17, 100, 400, 500, 600]).map(nested),
    st.lists(numbers, min_size=3, max_size=3),
)


def mutated(doc: dict[str, Any], loc: tuple, value: Any, mode: str) -> dict[str, Any]:
    doc = copy.deepcopy(doc)
    *parent_loc, last = loc
    parent = doc
    for p in parent_loc:
        parent = parent[p]
    if mode == "replace":
        parent[last] = value
    elif mode == "delete":
        del parent[last]
    elif isinstance(parent, dict):  # "add": a sibling field
        parent[str(value)[:16] if isinstance(value, str) else f"x{len(parent)}"] = value
    else:
        parent.append(value)
    return doc


def run_check(path: Path) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["check", "-q", str(path)])
    return code, err.getvalue()


@contextlib.contextmanager
def cli_recursion_limit():
    """The interpreter's default recursion limit, as the `companion` process has it
    (hypothesis raises it to 2048 while a test runs, which would hide a RecursionError)."""
    saved = sys.getrecursionlimit()
    sys.setrecursionlimit(1000)
    try:
        yield
    finally:
        sys.setrecursionlimit(saved)


def assert_user_facing(path: Path) -> None:
    with cli_recursion_limit():
        _assert_user_facing(path)


def _assert_user_facing(path: Path) -> None:
    """load_mission: success or a one-line UserError; companion check: exit 0, or 2 with one
    line naming the file. Any other exception fails the test (hypothesis shows the input)."""
    t0 = time.monotonic()
    try:
        load_mission(path)
    except UserError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg, msg
        assert msg.startswith(str(path)), msg
    assert time.monotonic() - t0 < 5.0
    code, err = run_check(path)
    assert code in (0, 2), (code, err)
    if code == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and str(path) in lines[0] and "Traceback" not in err, err


def with_file(text: str | bytes, check) -> None:  # noqa: ANN001
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "mission.toml"
        if isinstance(text, bytes):
            path.write_bytes(text)
        else:
            path.write_text(text, encoding="utf-8")
        check(path)


def test_the_writer_round_trips_the_paper_mission():
    assert tomllib.loads(toml_document(BASE)) == BASE
    with_file(toml_document(BASE), lambda p: run_check(p)[0] == 0 or (_ for _ in ()).throw(
        AssertionError("the unmutated paper mission must pass")))


SHAPE_X = ("formation", "shape", "1", 0)


@FUZZ
@given(loc=st.sampled_from(BASE_PATHS), value=values,
       mode=st.sampled_from(["replace", "replace", "replace", "delete", "add"]))
# the cases: nesting 500 deep, +-1e308 / inf / nan coordinates, a huge volume
@example(loc=("mission", "duration_s"), value=nested(500), mode="replace")
@example(loc=("agents", 0, "start"), value=nested(500), mode="replace")
@example(loc=SHAPE_X, value=1e308, mode="replace")
@example(loc=SHAPE_X, value=-1e308, mode="replace")
@example(loc=SHAPE_X, value=math.inf, mode="replace")
@example(loc=("agents", 1, "spawn", 0), value=1e308, mode="replace")
@example(loc=("agents", 2, "start", 1), value=math.nan, mode="replace")
@example(loc=("controller", "k_a"), value=1e308, mode="replace")
@example(loc=("mission", "origin", "lat"), value=math.nan, mode="replace")
@example(loc=("controller", "anchor_point"), value=[1e308, 0.0, 1.0], mode="replace")
@example(loc=("formation", "volumes"), value=[{"agents": [1, 2, 3, 4], "volume_m3": 1e308}],
         mode="replace")
def test_a_mutated_mission_is_accepted_or_refused_in_one_line(loc, value, mode):
    with_file(toml_document(mutated(BASE, loc, value, mode)), assert_user_facing)


toml_alphabet = st.sampled_from(list('[]{}=,."\'#\n \t0123456789.eE+-_abcxyzinfan') +
                                ["[[agents]]", "id = ", "start = ", "[formation]", "shape = ",
                                 "nan", "inf", "1e308", "[mission]\nname = \"x\"\n"])


@FUZZ
@given(st.lists(toml_alphabet, max_size=80).map("".join))
def test_random_toml_like_text_is_refused_in_one_line(text):
    with_file(text, assert_user_facing)


@settings(FUZZ, max_examples=30)
@given(st.binary(max_size=400))
def test_random_bytes_are_refused_in_one_line(data):
    with_file(data, assert_user_facing)
