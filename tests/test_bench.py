"""``defectkit bench --quick`` runs every benchmark in CI's budget and writes its report."""

import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from defectkit.bench import BENCHMARKS
from defectkit.cli import app

SCRIPTS = Path(__file__).resolve().parents[1] / "benchmarks"


def test_every_listed_benchmark_exists():
    assert all((SCRIPTS / name).is_file() for name in BENCHMARKS)


def test_every_benchmark_script_is_listed():
    """A script in benchmarks/ that the report never runs would be a table nobody refreshes."""
    on_disk = {p.name for p in SCRIPTS.glob("*.py") if not p.name.startswith("_")}
    assert on_disk == set(BENCHMARKS)


def test_every_benchmark_script_runs_as_a_script():
    """A script whose ``__main__`` guard went missing exits 0 and prints nothing: its
    section would be empty, not failed (bench_model at 8eeebad)."""
    with_main = {name: (SCRIPTS / name).read_text() for name in BENCHMARKS}
    with_main = {k: v for k, v in with_main.items() if re.search(r"^def main\(", v, re.M)}
    assert len(with_main) >= 15
    missing = [k for k, v in with_main.items() if not re.search(r'^if __name__ == "__main__":\n    main\(\)', v, re.M)]
    assert missing == []


@pytest.mark.slow
def test_bench_quick(tmp_path):
    out = tmp_path / "report" / "benchmarks.md"
    res = CliRunner().invoke(app, ["bench", "--quick", "--out", str(out), "--scripts", str(SCRIPTS)])
    assert res.exit_code == 0, res.output
    text = out.read_text()
    assert "**failed**" not in text
    for name, b in BENCHMARKS.items():
        assert f"## {b.title}" in text and f"benchmarks/{name}" in text
    assert "| `defectkit.decode` (fused) |" in text
    # Every plotting benchmark linked at least one figure, and every link resolves to a PNG.
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert {"figures/decode-error.png", "figures/integrators-error.png", "figures/classifiers-pareto.png",
            "figures/synthesis-error.png", "figures/inline-stages.png", "figures/model-roc.png"} <= set(links)
    for link in links:
        png = out.parent / link
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_bench_refuses_wrong_suffix(tmp_path):
    res = CliRunner().invoke(app, ["bench", "--out", str(tmp_path / "r.txt"), "--scripts", str(SCRIPTS)])
    assert res.exit_code == 2 and "--out" in res.stderr


def test_bench_refuses_unknown_script(tmp_path):
    res = CliRunner().invoke(app, ["bench", "--out", str(tmp_path / "r.md"), "--only", "bench_nope.py",
                                   "--scripts", str(SCRIPTS)])
    assert res.exit_code == 2 and "bench_nope.py" in res.stderr


def test_failing_script_is_reported_not_hidden(tmp_path):
    """A benchmark that crashes shows up as failed in its section and the command exits 1."""
    scripts = tmp_path / "benchmarks"
    scripts.mkdir()
    for name in BENCHMARKS:
        (scripts / name).write_text("raise SystemExit('boom')\n" if name == "soak.py" else "print('| ok |')\n")
    out = tmp_path / "r.md"
    res = CliRunner().invoke(app, ["bench", "--quick", "--out", str(out), "--scripts", str(scripts)])
    assert res.exit_code == 1
    text = out.read_text()
    assert text.count("**failed**") == 1 and "boom" in text
    assert text.count("| ok |") == len(BENCHMARKS) - 1
