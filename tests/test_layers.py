"""The package's import graph points one way (a read of the sources, no imports executed).

Layers, lowest first: shared leaves (errors, pytrees, outcome codes, key syntax, choice names, linear algebra,
settings, file I/O), then the core: models -> paths -> controllers -> systems -> integrate / summaries /
diagnostics -> fastpath -> fields -> scenarios -> simulate; then the edges: studies -> report -> cli. A module
may import only its own layer's modules or lower ones, so cycles cannot come back. Also: the core does no file
I/O, only ``report`` draws, only ``cli`` parses arguments, only ``runtime`` reads the environment or changes
``jax.config``.
"""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "jaxmm"

RANKS = {
    "__init__": 0, "errors": 0, "_pytree": 0, "outcomes": 0, "keys": 0, "choices": 0, "linalg": 0, "runtime": 0,
    "io": 0, "resources": 0,
    "models": 1, "paths": 2, "controllers": 3, "systems": 4,
    "diagnostics": 5.0, "summaries": 5.1, "integrate": 5.2,
    "fastpath": 6, "fields": 7.0, "scenarios": 7.1, "simulate": 7.2,
    "studies": 8, "report": 9, "cli": 10,
}  # fmt: skip
CORE_MAX = 7.2  # models .. simulate


def _modules():
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG).with_suffix("")
        yield ".".join(("jaxmm", *rel.parts)).removesuffix(".__init__"), path


def _imports(name: str, path: Path):
    """(imported module, line) for every import in the file, function-level ones included."""
    tree = ast.parse(path.read_text())
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            yield mod, node.lineno
            for a in node.names:  # "from . import x" imports the submodule x
                yield f"{mod}.{a.name}", node.lineno


def _rank(module: str):
    parts = module.split(".")
    if parts[0] != "jaxmm":
        return None
    if len(parts) == 1:
        return 0
    return RANKS.get(parts[1])


MODULES = dict(_modules())


def test_every_module_has_a_layer():
    missing = sorted({n.split(".")[1] for n in MODULES if "." in n} - set(RANKS))
    assert not missing, f"modules without a layer in RANKS: {missing}"


@pytest.mark.parametrize("name", sorted(MODULES))
def test_imports_point_down_the_layers(name):
    own = _rank(name)
    bad = []
    for mod, line in _imports(name, MODULES[name]):
        r = _rank(mod)
        if r is not None and mod.split(".")[1:2] != name.split(".")[1:2] and r > own:
            bad.append(f"{MODULES[name].name}:{line} imports {mod} (layer {r} > {own})")
        if own is not None and own <= CORE_MAX and own > 0 and mod == "jaxmm.io":
            bad.append(f"{MODULES[name].name}:{line}: the numerical core imports file I/O ({mod})")
        if mod.split(".")[0] == "matplotlib" and not name.startswith("jaxmm.report"):
            bad.append(f"{MODULES[name].name}:{line}: only jaxmm.report draws (imports {mod})")
        if mod == "argparse" and not name.startswith("jaxmm.cli"):
            bad.append(f"{MODULES[name].name}:{line}: only jaxmm.cli parses arguments")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("name", sorted(MODULES))
def test_only_runtime_reads_the_environment_or_changes_jax_config(name):
    if name == "jaxmm.runtime":
        return
    bad = []
    for node in ast.walk(ast.parse(MODULES[name].read_text())):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "os":
            if node.attr in ("environ", "getenv", "putenv"):
                bad.append(f"line {node.lineno}: os.{node.attr}")
        if isinstance(node, ast.Attribute) and node.attr == "update" and isinstance(node.value, ast.Attribute):
            if node.value.attr == "config":
                bad.append(f"line {node.lineno}: a jax.config change")
    assert not bad, f"{name}: {bad}; settings come from jaxmm.runtime"


def test_the_layer_test_can_fail(tmp_path):
    """A made-up upward edge is found (the checker is not vacuous)."""
    f = tmp_path / "paths.py"
    f.write_text("from .simulate import Simulator\nfrom . import report\n")
    found = [(m, _rank(m)) for m, _ in _imports("jaxmm.paths", f)]
    assert ("jaxmm.simulate", 7.2) in found and ("jaxmm.report", 9) in found and _rank("jaxmm.paths") == 2
