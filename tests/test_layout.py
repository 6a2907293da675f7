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
