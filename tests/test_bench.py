"""``defectkit bench --quick`` runs every benchmark in CI's budget and writes its report."""

from pathlib import Path

import pytest
from typer.testing import CliRunner

from defectkit.bench import BENCHMARKS
from defectkit.cli import app

SCRIPTS = Path(__file__).resolve().parents[1] / "benchmarks"


def test_every_listed_benchmark_exists():
    assert all((SCRIPTS / name).is_file() for name in BENCHMARKS)


@pytest.mark.slow
def test_bench_quick(tmp_path):
    out = tmp_path / "report" / "benchmarks.md"
    res = CliRunner().invoke(app, ["bench", "--quick", "--out", str(out), "--scripts", str(SCRIPTS)])
    assert res.exit_code == 0, res.output
    text = out.read_text()
    assert "**failed**" not in text
    for name in BENCHMARKS:
        assert f"`{name}" in text
    assert "| `defectkit.decode` (fused) |" in text
    assert (out.parent / "inline-stages.png").stat().st_size > 1000


def test_bench_refuses_wrong_suffix(tmp_path):
    res = CliRunner().invoke(app, ["bench", "--out", str(tmp_path / "r.txt"), "--scripts", str(SCRIPTS)])
    assert res.exit_code == 2 and "--out" in res.stderr
