"""Installs: declared floors, the slim inline requirements, optional dependencies.

The installs themselves are exercised by .ci/run (a minimum-versions stage and an inline
stage); these tests keep the files those stages read honest and check the code paths the
slim install takes.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
# Never in the slim inline install: only offline commands use them.
NOT_INLINE = {"matplotlib", "scikit-learn", "skl2onnx", "onnx", "pyamg", "tqdm", "mitsuba", "dask"}


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _project():
    tomllib = pytest.importorskip("tomllib")
    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]


def _floors_module():
    spec = importlib.util.spec_from_file_location("ci_floors", ROOT / ".ci" / "floors.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _inline_pins() -> dict:
    pins = {}
    for line in (ROOT / "requirements" / "inline.txt").read_text(encoding="utf-8").splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, _, version = line.partition("==")
            assert version, f"requirements/inline.txt: {line!r} is not an exact pin"
            pins[_norm(name)] = version
    return pins


def test_every_dependency_has_a_floor_and_floors_py_pins_it():
    floors = _floors_module()
    proj = _project()
    reqs = proj["dependencies"] + [r for extra in proj["optional-dependencies"].values() for r in extra]
    for r in reqs:
        name, pin = floors.floor_pin(r)
        low = re.search(r">=\s*([^,;\s]+)", r).group(1)
        assert pin.split(";")[0].strip().endswith(f"=={low}"), (r, pin)
    with pytest.raises(SystemExit):
        floors.floor_pin("numpy")            # no floor: the minimum-versions stage refuses it
    assert floors.floor_pin("dask[distributed]>=2024.1") == ("dask", "dask[distributed]==2024.1")


def test_hypothesis_is_a_test_tool_only():
    proj = _project()
    assert not any(_norm(r).startswith("hypothesis") for r in proj["dependencies"])
    assert any(_norm(r).startswith("hypothesis") for r in proj["optional-dependencies"]["test"])


def test_complete_base_has_what_the_readme_commands_need():
    """`pip install .` runs demo (matplotlib), inspect and teach (scikit-learn, skl2onnx, onnx)."""
    base = {_norm(re.match(r"[A-Za-z0-9._-]+", r).group(0)) for r in _project()["dependencies"]}
    assert {"matplotlib", "scikit-learn", "skl2onnx", "onnx", "onnxruntime", "typer", "pyamg"} <= base
    assert "hypothesis" not in base and "pytest" not in base


def test_all_extra_installs_every_extra():
    extras = _project()["optional-dependencies"]
    names = lambda reqs: {_norm(re.match(r"[A-Za-z0-9._-]+", r).group(0)) for r in reqs}  # noqa: E731
    every = set().union(*(names(v) for k, v in extras.items() if k != "all"))
    assert every <= names(extras["all"])


def test_inline_requirements_are_slim_and_at_or_above_the_floors():
    from packaging.version import Version

    floors = _floors_module()
    pins = _inline_pins()
    assert not (NOT_INLINE & set(pins)), NOT_INLINE & set(pins)
    assert {"numpy", "scipy", "opencv-contrib-python-headless", "onnxruntime", "pydantic", "typer"} <= set(pins)
    for r in _project()["dependencies"]:
        name, pin = floors.floor_pin(r)
        if _norm(name) in pins:
            assert Version(pins[_norm(name)]) >= Version(pin.split("==")[1]), (name, pins[_norm(name)], pin)


def test_direct_solve_fallback_without_pyamg_matches(monkeypatch):
    """The slim install has no pyamg: the sparse LSQ integrator (dent depth) solves directly."""
    pytest.importorskip("pyamg")
    from defectkit import _integrate

    n = 48
    y, x = np.mgrid[0:n, 0:n] / n
    z = 0.3 * np.sin(3 * x) * np.cos(2 * y) + 0.1 * x * y
    gy, gx = np.gradient(z, 1 / n)
    mask = np.ones((n, n), bool)
    mask[10:20, 15:30] = False                        # a hole: two-dimensional connectivity
    with_amg = _integrate.integrate(gx, gy, mask, method="lsq", spacing=(1 / n, 1 / n))
    monkeypatch.setattr(_integrate, "pyamg", None)
    direct = _integrate.integrate(gx, gy, mask, method="lsq", spacing=(1 / n, 1 / n))
    d = np.asarray(getattr(direct, "z", direct))
    a = np.asarray(getattr(with_amg, "z", with_amg))
    ok = mask & np.isfinite(d) & np.isfinite(a)
    assert ok.sum() > 0.8 * mask.sum()
    diff = (d - a)[ok]
    assert np.abs(diff - diff.mean()).max() < 1e-6


def test_report_without_matplotlib_is_one_line_naming_pip(monkeypatch, tmp_path):
    typer_testing = pytest.importorskip("typer.testing")
    from defectkit import cli

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "matplotlib" else real(name, *a))
    res = typer_testing.CliRunner().invoke(cli.app, ["inspect", str(tmp_path / "capture"),
                                                     "--report", str(tmp_path / "r.html")])
    assert res.exit_code == 2
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1, res.output
    assert lines[0].startswith("defectkit: --report needs matplotlib")
    assert re.search(r'pip install "matplotlib>=[0-9.]+"', lines[0]), lines[0]
    assert "Traceback" not in res.output and not (tmp_path / "r.html").exists()


def test_bench_without_its_extra_is_one_line_naming_pip(monkeypatch, tmp_path):
    typer_testing = pytest.importorskip("typer.testing")
    from defectkit import cli

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "mitsuba" else real(name, *a))
    res = typer_testing.CliRunner().invoke(cli.app, ["bench", "--quick", "--out", str(tmp_path / "b.md")])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code == 2 and len(lines) == 1, res.output
    assert "bench needs mitsuba" in lines[0] and 'pip install ".[bench]"' in lines[0]
    assert not (tmp_path / "b.md").exists()


_PLOT = """
import sys
import numpy as np
import matplotlib
before = matplotlib.get_backend()
from defectkit import plan, report
rows = [{"distance_mm": d, "sigma_slope_urad": 10.0 / d, "range_mrad": 100.0 / d, "field_mm": 5.0 * d}
        for d in (100.0, 200.0, 400.0)]
plan.plot_sweep(rows, sys.argv[1])
png = report._panel("t", np.arange(64.0).reshape(8, 8),
                    defects=[{"bbox_px": [1, 1, 4, 4], "id": 1, "class": "dent", "severity": "reject"}])
assert png and open(sys.argv[1], "rb").read(4) == b"\\x89PNG"
print(before, matplotlib.get_backend(), "matplotlib.pyplot" in sys.modules)
"""


@pytest.mark.parametrize("backend", ["svg", "pdf"])
def test_plots_leave_the_callers_backend_alone(tmp_path, backend):
    pytest.importorskip("matplotlib")
    env = {**os.environ, "MPLBACKEND": backend}
    out = subprocess.run([sys.executable, "-c", _PLOT, str(tmp_path / "sweep.png")], env=env, cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    before, after, pyplot = out.stdout.split()
    assert before.lower() == after.lower() == backend
    assert pyplot == "False"                           # no pyplot, so no global figure manager either


def test_no_module_switches_the_backend():
    src = [p for d in ("defectkit", "features", "classifiers", "synth") for p in (ROOT / d).rglob("*.py")]
    offenders = [str(p.relative_to(ROOT)) for p in src
                 if re.search(r"matplotlib\.use\(|import matplotlib\.pyplot|from matplotlib import pyplot",
                              p.read_text(encoding="utf-8"))]
    assert not offenders
