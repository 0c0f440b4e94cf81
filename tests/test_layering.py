"""The package's layers hold: no module imports from a layer above its own, and nothing outside
``particlepred.cli`` imports the CLI.

Every import is read with ``ast`` from the source, at module level and inside functions alike
(a function-level import is still a dependency, only a deferred one), with relative imports
resolved, ``from particlepred import Name`` resolved through the package's lazy table to the
module that defines the name, and ``importlib.import_module("particlepred....")`` with a
literal name counted too. The order is ``particlepred.LAYERS`` (the package docstring says why).
"""

import ast
from pathlib import Path

import pytest

import particlepred

ROOT = Path(particlepred.__file__).resolve().parent


def _modules():
    """``{dotted module name: path}`` of every module of the package."""
    out = {}
    for p in sorted(ROOT.rglob("*.py")):
        parts = ("particlepred",) + p.relative_to(ROOT).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


MODULES = _modules()


def _unit(name):
    """The layer unit of a dotted name inside the package: its first component below
    ``particlepred`` (``particlepred.smc.filter`` -> ``smc``); the package itself is ``particlepred``."""
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else "particlepred"


def _target(name):
    """What ``from particlepred import name`` (or ``import particlepred.name``) reaches: a
    submodule, a lazily exported name's module, or the package's own namespace."""
    if name in particlepred._LAZY:
        return particlepred._LAZY[name]
    if f"particlepred.{name}" in MODULES:
        return f"particlepred.{name}"
    if name in ("DataError", "MapError", "ParticlepredError"):
        return "particlepred.errors"
    return "particlepred"


def imports(module, source=None, is_package=None):
    """``[(line, imported dotted name)]`` of the package's own modules that ``module`` imports
    (its file, or ``source``)."""
    path = MODULES.get(module)
    is_package = path.name == "__init__.py" if is_package is None else is_package
    package = module if is_package else module.rsplit(".", 1)[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text() if source is None else source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                src = ".".join(base + ([node.module] if node.module else []))
            else:
                src = node.module or ""
            if src == "particlepred":
                out += [(node.lineno, _target(a.name)) for a in node.names]
            else:  # a submodule imported by name is that module; a name, its module
                out += [(node.lineno, f"{src}.{a.name}" if f"{src}.{a.name}" in MODULES else src) for a in node.names]
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"):
            out.append((node.lineno, node.args[0].value))
    return [(line, name) for line, name in out if name == "particlepred" or name.startswith("particlepred.")]


def _layer_of():
    return {unit: k for k, layer in enumerate(particlepred.LAYERS) for unit in layer}


def test_every_module_has_a_layer():
    layer = _layer_of()
    missing = sorted({_unit(m) for m in MODULES} - set(layer) - {"particlepred"})
    assert not missing, f"add these to particlepred.LAYERS: {missing}"
    assert len(layer) == sum(len(x) for x in particlepred.LAYERS), "a unit is in two layers"


def test_the_walker_sees_function_level_relative_and_lazy_imports():
    found = {name for _, name in imports("particlepred.smc.filter")}
    assert {"particlepred.learning.predictor", "particlepred.smc.stream"} <= found  # the first inside from_pretrained()
    src = ("import numpy\n"
           "from . import regime, stream\n"
           "from ..geometry.routeset import RouteSet\n"
           "def f():\n"
           "    from particlepred import PredictionFilter, DataError, viz\n"
           "    import importlib\n"
           "    importlib.import_module('particlepred.cli.common')\n")
    got = [name for _, name in imports("particlepred.smc.x", src, is_package=False)]
    assert got == ["particlepred.smc.regime", "particlepred.smc.stream", "particlepred.geometry.routeset",
                   "particlepred.smc.filter",                   "particlepred.errors", "particlepred.viz", "particlepred.cli.common"]


def test_no_import_runs_from_a_lower_layer_to_a_higher_one():
    layer = _layer_of()
    bad = []
    for module, path in MODULES.items():
        if module == "particlepred":  # the facade: its lazy table exports the layers above on first use
            continue
        own = layer.get(_unit(module))
        for line, name in imports(module):
            other = layer.get(_unit(name))
            if own is not None and other is not None and other > own:
                bad.append(f"{path.relative_to(ROOT.parent)}:{line}: {module} ({_unit(module)}, layer {own}) "
                           f"imports {name} ({_unit(name)}, layer {other})")
    assert not bad, "imports up the layers:\n" + "\n".join(bad)


def test_nothing_outside_the_cli_imports_it():
    bad = [f"{MODULES[m].relative_to(ROOT.parent)}:{line}: {m} imports {name}"
           for m in MODULES if _unit(m) != "cli" for line, name in imports(m) if _unit(name) == "cli"]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("unit", ["cli", "viz", "experiments", "evaluation", "adapters"])
def test_the_top_layers_are_imported_only_from_above(unit):
    """A spot check of the order itself: the applications and the trackers' adapters sit above the
    filter (DESIGN §2)."""
    layer = _layer_of()
    assert layer[unit] > layer["smc"] > layer["scenes"] > layer["geometry"] > layer["errors"]
