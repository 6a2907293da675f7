"""The installed namespace: subpackages live inside defectkit, nothing generic at top level."""

import importlib
import importlib.util
import sys
from pathlib import Path

import pytest


@pytest.mark.parametrize("name", ["features", "classifiers", "synth", "models"])
def test_subpackage_inside_namespace(name):
    mod = importlib.import_module(f"defectkit.{name}")
    root = Path(__file__).resolve().parents[1]
    folder = Path(mod.__file__).resolve().parent
    # It is the repository's top-level folder of that name, mapped into the namespace.
    assert folder.name == name
    assert (root / name / "__init__.py").exists()


@pytest.mark.parametrize("name", ["features", "classifiers", "synth", "models"])
def test_no_top_level_package(name, tmp_path):
    """From a neutral folder, only defectkit.<name> imports, not a bare <name>."""
    import subprocess

    code = f"import importlib.util as u; print(u.find_spec({name!r}) is None, u.find_spec('defectkit.{name}') is not None)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=tmp_path)
    assert out.stdout.split() == ["True", "True"]


def test_reexports_and_module_not_shadowed():
    import defectkit

    assert callable(defectkit.read_capture)
    assert callable(defectkit.decode)
    assert defectkit.decode.__module__ == "defectkit.decoding"


def test_models_has_init():
    import defectkit.models

    assert Path(defectkit.models.__file__).name == "__init__.py"


def test_import_is_light(tmp_path):
    """Importing defectkit loads no Mitsuba, matplotlib or training code."""
    import subprocess

    code = ("import sys, defectkit; bad=[m for m in ('mitsuba','drjit','matplotlib','skl2onnx','onnx')"
            " if m in sys.modules]; print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=tmp_path)
    assert out.stdout.strip() == ""


# ----------------------------------------------------------------------------- import graph

ROOT = Path(__file__).resolve().parents[1]
_PACKAGE_DIRS = {"defectkit": ROOT / "defectkit", "defectkit.features": ROOT / "features",
                 "defectkit.classifiers": ROOT / "classifiers", "defectkit.synth": ROOT / "synth",
                 "defectkit.models": ROOT / "models"}


def _modules():
    """Every module of the package, by dotted name, with its source file."""
    out = {}
    for pkg, folder in _PACKAGE_DIRS.items():
        for f in sorted(folder.glob("*.py")):
            out[pkg if f.stem == "__init__" else f"{pkg}.{f.stem}"] = f
    return out


def _stub_names(pkg):
    """``name -> submodule`` that a package's lazy ``__init__.pyi`` declares."""
    import ast

    stub = _PACKAGE_DIRS[pkg] / "__init__.pyi"
    names = {}
    if stub.exists():
        for node in ast.walk(ast.parse(stub.read_text())):
            if isinstance(node, ast.ImportFrom):
                for a in node.names:
                    names[a.name] = f"{pkg}.{node.module}" if node.module else f"{pkg}.{a.name}"
    return names


def import_graph():
    """Edges module -> module of the package's own imports, function-level ones included.

    ``from pkg import name`` counts as an import of the submodule that the package's stub
    says defines ``name`` (the lazy packages resolve it there); a package's own lazy
    declarations are not imports.
    """
    import ast

    mods = _modules()
    graph = {m: set() for m in mods}
    for mod, path in mods.items():
        is_pkg = path.stem == "__init__"
        base = mod.split(".") if is_pkg else mod.split(".")[:-1]
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [(a.name, None) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    parent = base[: len(base) - node.level + 1]
                    src = ".".join(parent + ([node.module] if node.module else []))
                else:
                    src = node.module
                targets = [(src, a.name) for a in node.names]
            for src, name in targets:
                if not src or not src.startswith("defectkit"):
                    continue
                if name is not None and f"{src}.{name}" in mods:
                    dst = f"{src}.{name}"
                elif name is not None and src in _PACKAGE_DIRS and name in _stub_names(src):
                    dst = _stub_names(src)[name]
                else:
                    dst = src
                if dst in mods and dst != mod:
                    graph[mod].add(dst)
    return graph


def _cycle(graph):
    state, stack = {}, []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return None


def test_import_graph_has_no_cycle():
    graph = import_graph()
    assert graph["defectkit.geometry"] >= {"defectkit._integrate"}       # the graph sees real edges
    assert "defectkit.reconstruct" not in graph["defectkit.geometry"]
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))


def test_import_graph_finds_a_cycle():
    """The checker itself: a two-module cycle is reported."""
    assert _cycle({"a": {"b"}, "b": {"a"}}) == ["a", "b", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_reconstruct_reachable_after_import_defectkit(tmp_path):
    import subprocess

    code = "import defectkit; print(defectkit.reconstruct.integrate.__name__, defectkit.synth.render.__name__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=tmp_path)
    assert out.stdout.split() == ["integrate", "render"]


@pytest.mark.parametrize("pkg", sorted(_PACKAGE_DIRS))
def test_no_attribute_shadows_a_module(pkg):
    """``pkg.name`` is the module wherever a module ``pkg.name`` exists."""
    import types

    package = importlib.import_module(pkg)
    for name in dir(package):
        if importlib.util.find_spec(f"{pkg}.{name}") is not None if not name.startswith("__") else False:
            assert isinstance(getattr(package, name), types.ModuleType), f"{pkg}.{name} shadows a module"


def test_one_strict_pydantic_base():
    """Every strict model derives from ``_validation.StrictModel``; nobody restates its config."""
    from defectkit._validation import StrictModel
    from defectkit.capture import CaptureMeta
    from defectkit.classifiers.model import ModelCard
    from defectkit.features import FeatureSpec
    from defectkit.zones import DefaultZone, ZonesFile

    restated = [str(p.relative_to(ROOT)) for p in _modules().values()
                if 'extra="forbid"' in p.read_text() and p.name != "_validation.py"
                and "ConfigDict(extra" in p.read_text()]
    assert restated == []
    for model in (CaptureMeta, ModelCard, FeatureSpec, ZonesFile, DefaultZone):
        assert issubclass(model, StrictModel)
        assert model.model_config["extra"] == "forbid" and model.model_config["frozen"] is True
    assert DefaultZone.model_validate({"class": "B"}).cls == "B" == DefaultZone(cls="B").cls


def test_inline_path_is_light(tmp_path):
    """``defectkit inspect`` (cli -> inspection -> io, decoding, geometry, features,
    classifiers.model, zones, checks, measure) loads no training, plotting, rendering or
    export code, through a whole inspection with the shipped model."""
    import subprocess

    import defectkit
    from defectkit.synth import Scene, render

    cap = render(Scene.model_validate({"camera": {"width": 96, "height": 72}, "seed": 1})).capture
    defectkit.write_capture(tmp_path / "cap", cap)
    code = ("import sys; from typer.testing import CliRunner; from defectkit.cli import app; "
            "r = CliRunner().invoke(app, ['inspect', 'cap']); assert r.exit_code in (0, 1), r.output; "
            "bad=[m for m in ('sklearn','matplotlib','mitsuba','drjit','skl2onnx','tqdm','dask')"
            " if m in sys.modules]; print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""
