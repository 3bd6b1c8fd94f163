"""docs/model.md against the code: its tables and reference numbers cannot drift.

Every Markdown table in docs/model.md that follows a ``<!-- table: KEY -->`` marker is
parsed and compared, row by row, with the object the code defines:

- ``platform.params``, ``nhh.arm_params``, ``nhnh.arm_params``: the fields and defaults of
  ``jaxmm.NHH.Params()`` / ``jaxmm.NHNH.Params()`` (platform rows plus arm rows must be
  exactly the dataclass's fields);
- ``nhh.gains``, ``nhnh.gains``: ``system.Gains()`` (= ``system.paper_gains()``);
- ``nhh.state``, ``nhnh.state``: ``system.state_names`` in order, each name's block
  (q / zeta / controller) and ``system.paper_state()``;
- ``nhh.inputs``, ``nhnh.inputs``: ``system.tau_names`` in order;
- ``nhh.task``, ``nhnh.task``: the fields of ``system.paper_task()``;
- ``reference.*``: the reference numbers, recomputed with jaxmm at the states the
  tables give, to the digits printed.

A missing, extra, duplicated or different row fails, and so does a marker the test does
not know or a known table that has disappeared.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import math
import re
from decimal import Decimal
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmm
from jaxmm.controllers import frenet_arm_control
from jaxmm.models.mobile_manipulator import PlatformParams

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "model.md"
SYSTEMS = {"nhh": jaxmm.NHH, "nhnh": jaxmm.NHNH}

EXPECTED_TABLES = {
    "platform.params", "nhh.arm_params", "nhnh.arm_params", "nhh.gains", "nhnh.gains", "nhh.state", "nhnh.state",
    "nhh.inputs", "nhnh.inputs", "nhh.task", "nhnh.task",
    "reference.nhnh_arm", "reference.nhnh_reduced", "reference.nhh_reduced",
}  # fmt: skip


# --------------------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------------------
_MARKER = re.compile(r"^<!--\s*table:\s*(\S+)\s*-->\s*$")


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def parse_tables(text: str) -> dict[str, list[dict[str, str]]]:
    """{key: rows}; each row maps the header's (lower-case) column names to cell text without backticks."""
    lines = text.splitlines()
    tables: dict[str, list[dict[str, str]]] = {}
    i = 0
    while i < len(lines):
        m = _MARKER.match(lines[i].strip())
        i += 1
        if not m:
            continue
        key = m.group(1)
        assert key not in tables, f"docs/model.md: table {key!r} appears twice"
        while i < len(lines) and not lines[i].strip():
            i += 1
        block = []
        while i < len(lines) and lines[i].lstrip().startswith("|"):
            block.append(lines[i])
            i += 1
        assert len(block) >= 2, f"docs/model.md: marker {key!r} is not followed by a Markdown table"
        header = [h.lower() for h in _cells(block[0])]
        assert set(block[1].replace("|", "").strip()) <= set("-: "), f"table {key!r}: no separator row"
        rows = []
        for line in block[2:]:
            cells = _cells(line)
            assert len(cells) == len(header), f"table {key!r}: row {line!r} has {len(cells)} cells, not {len(header)}"
            rows.append({h: c.replace("`", "").strip() for h, c in zip(header, cells, strict=True)})
        tables[key] = rows
    return tables


_BINOPS = {ast.Add: lambda a, b: a + b, ast.Sub: lambda a, b: a - b, ast.Mult: lambda a, b: a * b,
           ast.Div: lambda a, b: a / b, ast.Pow: lambda a, b: a**b}  # fmt: skip
_NAMES = {"pi": math.pi, "inf": math.inf, "true": True, "false": False}
_FUNCS = {"sqrt": math.sqrt, "diag": lambda *v: np.diag(v)}


def parse_value(text: str):
    """A table cell as a number, bool or nested tuple/list: '3 pi/4', '(0, sqrt(2)/2)', 'diag(2, 2)', '[[1, 0], ...]'.

    A small arithmetic evaluator (numbers, pi, sqrt, diag, + - * / ^), not eval: the doc is data.
    '3 pi' means 3 * pi.
    """
    src = re.sub(r"(\d)\s*(pi|sqrt)\b", r"\1*\2", text.strip()).replace("^", "**")

    def ev(node):
        if isinstance(node, ast.Expression):
            return ev(node.body)
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)):
            return float(node.value)
        if isinstance(node, ast.Name) and node.id in _NAMES:
            return _NAMES[node.id]
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            v = ev(node.operand)
            return -v if isinstance(node.op, ast.USub) else v
        if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
            return _BINOPS[type(node.op)](ev(node.left), ev(node.right))
        if isinstance(node, (ast.Tuple, ast.List)):
            return [ev(e) for e in node.elts]
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in _FUNCS:
            return _FUNCS[node.func.id](*[ev(a) for a in node.args])
        raise ValueError(f"cannot read {text!r} as a value ({ast.dump(node)[:60]})")

    return ev(ast.parse(src, mode="eval"))


def printed_tolerances(text: str) -> np.ndarray:
    """Per printed number, the half unit of its last printed digit, at most 5e-7 (fewer decimals: exact)."""
    tols = []
    for num in re.findall(r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?", text):
        exponent = Decimal(num).as_tuple().exponent
        tols.append(min(0.5 * 10.0**exponent, 5e-7))
    return np.array(tols)


@functools.cache
def doc_tables():
    assert DOC.exists(), f"{DOC} is missing"
    return parse_tables(DOC.read_text())


def table(key):
    tables = doc_tables()
    assert key in tables, f"docs/model.md has no table marked <!-- table: {key} -->"
    rows = tables[key]
    assert rows, f"table {key!r} is empty"
    return rows


def _by_key(key, column):
    rows = table(key)
    names = [r[column] for r in rows]
    dup = sorted({n for n in names if names.count(n) > 1})
    assert not dup, f"table {key!r}: duplicated rows {dup}"
    return {r[column]: r for r in rows}


def _assert_same_names(key, documented, actual):
    missing, extra = sorted(set(actual) - set(documented)), sorted(set(documented) - set(actual))
    assert not missing and not extra, f"table {key!r}: missing rows {missing}, rows the code lacks {extra}"


def _assert_value(key, name, cell, actual):
    want = np.asarray(parse_value(cell), dtype=float)
    got = np.asarray(actual, dtype=float)
    assert want.shape == got.shape, (
        f"table {key!r}, {name}: documented {cell!r} has shape {want.shape}, code {got.shape}"
    )
    # The documented defaults are the code's literal values (0.1, 9.81, ...) or simple expressions of them
    # (3 pi/4): equal up to the rounding of evaluating the expression.
    np.testing.assert_allclose(got, want, rtol=1e-15, atol=1e-15, err_msg=f"table {key!r}, row {name}: {cell!r}")


# --------------------------------------------------------------------------------------------------
# The tables exist
# --------------------------------------------------------------------------------------------------
def test_doc_has_exactly_the_checked_tables():
    keys = set(doc_tables())
    assert keys == EXPECTED_TABLES, (
        f"unknown tables {sorted(keys - EXPECTED_TABLES)}, missing {sorted(EXPECTED_TABLES - keys)}"
    )


# --------------------------------------------------------------------------------------------------
# Parameters, gains, layouts, tasks
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_parameter_tables_match_params_dataclass(name):
    S = SYSTEMS[name]
    P = S.Params()
    platform, arm = _by_key("platform.params", "name"), _by_key(f"{name}.arm_params", "name")
    platform_fields = [f.name for f in dataclasses.fields(PlatformParams)]
    _assert_same_names("platform.params", platform, platform_fields)
    both = set(platform) & set(arm)
    assert not both, f"rows {sorted(both)} appear in both platform.params and {name}.arm_params"
    _assert_same_names(f"{name}.arm_params", arm, [f.name for f in dataclasses.fields(P) if f.name not in platform])
    for key, rows in (("platform.params", platform), (f"{name}.arm_params", arm)):
        for field, row in rows.items():
            if getattr(P, field) is None:  # an optional parameter the paper scenario leaves out (tau_max)
                assert row["value"] == "none", f"table {key!r}, {field}: documented {row['value']!r}, code None"
            else:
                _assert_value(key, field, row["value"], getattr(P, field))
            assert row["unit"], f"table {key!r}, row {field}: no unit"


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_gain_tables_match_gains_dataclass(name):
    S = SYSTEMS[name]
    key = f"{name}.gains"
    rows = _by_key(key, "name")
    _assert_same_names(key, rows, [f.name for f in dataclasses.fields(S.Gains())])
    for default in (S.Gains(), S.paper_gains()):
        for field, row in rows.items():
            _assert_value(key, field, row["value"], getattr(default, field))


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_state_tables_match_layout_and_paper_state(name):
    S = SYSTEMS[name]
    key = f"{name}.state"
    rows = table(key)
    assert [r["name"] for r in rows] == list(S.state_names), f"table {key!r}: order differs from state_names"
    assert [int(r["index"]) for r in rows] == list(range(len(S.state_names)))
    block = {**dict.fromkeys(S.q_names, "q"), **dict.fromkeys(S.zeta_names, "zeta"),
             **dict.fromkeys(S.ctrl_names, "controller")}  # fmt: skip
    assert [r["block"] for r in rows] == [block[n] for n in S.state_names], f"table {key!r}: blocks differ"
    x0 = np.asarray(S.paper_state())
    for r, value in zip(rows, x0, strict=True):
        _assert_value(key, r["name"], r["paper x0"], value)


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_input_tables_match_tau_names(name):
    S = SYSTEMS[name]
    rows = table(f"{name}.inputs")
    assert [r["name"] for r in rows] == list(S.tau_names)
    assert [int(r["index"]) for r in rows] == list(range(len(S.tau_names)))
    assert len(S.tau_names) == S.mechanism.n_tau


def _task_fields(obj, prefix=""):
    """{dotted name: value} of a task: every field, recursing into path objects (which also appear themselves)."""
    out = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        out[prefix + f.name] = value
        if dataclasses.is_dataclass(value):
            out.update(_task_fields(value, prefix + f.name + "."))
    return out


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_task_tables_match_paper_task(name):
    S = SYSTEMS[name]
    key = f"{name}.task"
    rows = _by_key(key, "field")
    fields = _task_fields(S.paper_task())
    _assert_same_names(key, rows, fields)
    for field, row in rows.items():
        value, cell = fields[field], row["value"]
        if dataclasses.is_dataclass(value):
            assert cell == type(value).__name__, (
                f"table {key!r}, {field}: documented {cell!r}, code {type(value).__name__}"
            )
        elif callable(value):  # gamma(s): constant, compared over a range of s
            s = np.linspace(-1.0, 1.0, 9)
            got = np.asarray([float(value(jnp.asarray(v))) for v in s])
            _assert_value(key, field, cell, got.mean())
            np.testing.assert_allclose(got, got.mean(), rtol=0, atol=0, err_msg=f"{field} is not constant")
        elif isinstance(value, bool):
            assert parse_value(cell) is value, f"table {key!r}, {field}: documented {cell!r}, code {value}"
        elif value is None:  # an optional part of the task that the paper scenario leaves out
            assert cell == "none", f"table {key!r}, {field}: documented {cell!r}, code None"
        else:
            _assert_value(key, field, cell, value)


# --------------------------------------------------------------------------------------------------
# Reference numbers (the computations of tests/test_models.py's section-8 checks)
# --------------------------------------------------------------------------------------------------
def _check_printed(key, quantity, cell, actual):
    want = np.asarray(parse_value(cell), dtype=float).ravel()
    got = np.asarray(actual, dtype=float).ravel()
    tol = printed_tolerances(cell)
    assert want.size == got.size == tol.size, (
        f"table {key!r}, {quantity}: {cell!r} has {want.size} numbers, code {got.size}"
    )
    bad = np.abs(got - want) > tol + 1e-12
    assert not bad.any(), (
        f"table {key!r}, {quantity}: documented {want[bad]} but jaxmm computes {got[bad]} (allowed {tol[bad]})"
    )


@functools.cache
def _arm_frenet():
    S = jaxmm.NHNH
    P, task, gains = S.Params(), S.paper_task(), S.paper_gains()
    return jax.jit(lambda q_r: frenet_arm_control(q_r, P, task.arm_path, gains.Lambda))


def test_reference_nhnh_arm_frenet():
    key = "reference.nhnh_arm"
    rows = _by_key(key, "quantity")
    _assert_same_names(key, rows, ["q_r", "xi_m", "K_l", "norm(K_l)"])
    q_r = jnp.asarray(parse_value(rows["q_r"]["value"]), dtype=float)
    # the documented pose is the paper's arm pose
    _assert_value(key, "q_r", rows["q_r"]["value"], jaxmm.NHNH.paper_state()[3:7])
    _, xi_m, K_l, _ = _arm_frenet()(q_r)
    _check_printed(key, "xi_m", rows["xi_m"]["value"], xi_m)
    _check_printed(key, "K_l", rows["K_l"]["value"], K_l)
    _check_printed(key, "norm(K_l)", rows["norm(K_l)"]["value"], np.linalg.norm(np.asarray(K_l), 2))


@functools.cache
def _reduced_fn(name, factorization):
    S = SYSTEMS[name]
    P = S.Params()

    def f(q, zeta):
        red = S.reduced(q, zeta, P, factorization)
        x = jnp.concatenate([q, zeta, jnp.zeros(len(S.ctrl_names), q.dtype)])
        return red.Qs, red.Ds, S.energy(x, P), red.Cs @ zeta

    return jax.jit(f)


@pytest.mark.parametrize("name", sorted(SYSTEMS))
@pytest.mark.parametrize("factorization", ["christoffel", "alternative"])
def test_reference_reduced_model(name, factorization):
    key = f"reference.{name}_reduced"
    rows = _by_key(key, "quantity")
    _assert_same_names(key, rows, ["q", "zeta", "Q*", "D*", "T + U", "C* zeta"])
    q = jnp.asarray(parse_value(rows["q"]["value"]), dtype=float)
    zeta = jnp.asarray(parse_value(rows["zeta"]["value"]), dtype=float)
    S = SYSTEMS[name]
    assert q.shape == (len(S.q_names),) and zeta.shape == (len(S.zeta_names),)
    Qs, Ds, E, Cs_zeta = _reduced_fn(name, factorization)(q, zeta)
    _check_printed(key, "Q*", rows["Q*"]["value"], Qs)
    _check_printed(key, "D*", rows["D*"]["value"], Ds)
    _check_printed(key, "T + U", rows["T + U"]["value"], E)
    _check_printed(key, "C* zeta", rows["C* zeta"]["value"], Cs_zeta)


# --------------------------------------------------------------------------------------------------
# The checker itself
# --------------------------------------------------------------------------------------------------
def test_parser_and_tolerances():
    assert parse_value("3 pi/4") == pytest.approx(0.75 * math.pi, abs=1e-15)
    assert parse_value("-pi/2 + 0.1") == pytest.approx(-0.5 * math.pi + 0.1, abs=1e-15)
    assert parse_value("(0, sqrt(2)/2)") == pytest.approx([0.0, math.sqrt(2) / 2], abs=1e-15)
    np.testing.assert_array_equal(parse_value("diag(2, 2)"), np.diag([2.0, 2.0]))
    assert parse_value("true") is True
    with pytest.raises(ValueError):
        parse_value("__import__('os')")
    np.testing.assert_allclose(printed_tolerances("(12.2, -0.607987, 3.2649191, 0)"), [5e-7, 5e-7, 5e-8, 5e-7])
    # a wrong last digit is caught: 0.607988 against 0.6079866733
    with pytest.raises(AssertionError):
        _check_printed("t", "q", "(0.607988)", [0.6079866733])
    _check_printed("t", "q", "(0.607987)", [0.6079866733])
    tables = parse_tables("<!-- table: a.b -->\n\n| name | value |\n|---|---|\n| `x` | 1 |\n| `y` | (1, 2) |\n")
    assert tables == {"a.b": [{"name": "x", "value": "1"}, {"name": "y", "value": "(1, 2)"}]}


def test_user_docs_do_not_point_at_files_users_lack():
    # A user's clone has no ../shared and no MODEL.md: README and docs must not send them there.
    readme = (ROOT / "README.md").read_text()
    assert "MODEL.md" not in readme
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        text = path.read_text()
        assert "../shared" not in text and "/work/shared" not in text, path
    assert "docs/model.md" in readme
    # ... nor do the sources' citations (they cite docs/model.md's sections)
    sources = [*sorted((ROOT / "jaxmm").rglob("*.py")), ROOT / "docs" / "model.md"]
    cites = [p for p in sources if "MODEL.md" in p.read_text()]
    assert not cites, cites
