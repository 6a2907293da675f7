"""``defectkit bench``: run the benchmark scripts and write one report with its figures.

The scripts live in the repository's ``benchmarks/`` folder (they are not installed);
each prints Markdown measured in its own run, every speed beside a baseline from the same
run, and writes its PNG figures into the report's ``figures/`` folder. ``--quick`` runs
them at small sizes, so the whole report fits a CI budget. The committed
``docs/benchmarks.md`` is a full run: ``defectkit bench --out docs/benchmarks.md``.
"""

from __future__ import annotations

import datetime
import os
import platform
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy
from ._errors import InputError
from ._progress import progress as _progress

__all__ = ["run_benchmarks", "BENCHMARKS", "Benchmark", "BenchReport"]


@dataclass(frozen=True)
class Benchmark:
    """One script of the report: its section title, arguments and whether it plots."""

    title: str
    full: tuple = ()
    quick: tuple = ()
    plots: bool = False


BENCHMARKS = {
    "bench_decode.py": Benchmark("Decoding: error against time, against the noise floor and against OpenCV",
                                 (), ("--size", "256", "--repeat", "1"), True),
    "bench_real_decode.py": Benchmark("Decoding a real station's capture (OpenCSP SOFAST)", (), ("--repeat", "1")),
    "bench_decode_cases.py": Benchmark("Decoding the cases real stations and rough surfaces give (issue 18)",
                                       (), ("--size", "64", "--timing-sizes", "256", "--repeat", "1")),
    "bench_reconstruct.py": Benchmark("Integrators: error against time on synthetic and public normal-integration data",
                                      (), ("--size", "256", "--repeat", "1", "--methods", "lsq,dct"), True),
    "bench_features.py": Benchmark("Features: time per family, against scikit-image per tile", (), ("--size", "256")),
    "bench_classify.py": Benchmark("Classifiers: ROC AUC against latency over feature families and model size",
                                   (), ("--captures", "12", "--field", "256"), True),
    "bench_model.py": Benchmark("The shipped model on an independent synthetic set", (), ("--n", "10"), True),
    "bench_faint.py": Benchmark("Faint defects, reported apart: the shipped model beside the whitened matched filter",
                                (), ("--n", "8", "--calib", "6")),
    "bench_teach.py": Benchmark("Teach-in at one station: its own good parts, held out, and its defective ones",
                                (), ("--teach", "3", "--good", "3", "--defective", "2", "--stations", "mirror")),
    "bench_scales.py": Benchmark("Four station scales, one model, beside a whitened matched filter",
                                 (), ("--n", "4")),
    "bench_transfer.py": Benchmark("Judged across worlds: one factor held out of training per row",
                                   (), ("--train", "48", "--test", "16", "--rows", "geometry")),
    "bench_inspect.py": Benchmark("Inline inspection: latency per stage", (), ("--size", "256", "--repeat", "1"), True),
    "bench_throughput.py": Benchmark("Throughput over many captures: processes and a Dask cluster", (),
                                     ("--n", "12")),
    "soak.py": Benchmark("Inline soak: latency percentiles and memory over many inspections", (), ("--n", "50")),
    "bench_synth.py": Benchmark("Synthesis: renderer and samples per pixel against error and time",
                                (), ("--sizes", "64", "--errors-only", "--spp", "4", "16"), True),
    "validate_plan.py": Benchmark("Sensor planning validated against synthesis"),
    "bench_needs.py": Benchmark("Model only what a scene needs, measured", (), ("--size", "64")),
    "bench_calibrate.py": Benchmark("Screen pose: the marker method against the fringe mirror method",
                                    (), ("--trials", "10")),
}


@dataclass(frozen=True)
class BenchReport:
    """Where the report was written and which scripts failed (exit status or timeout)."""

    path: Path
    failed: tuple = ()


def find_scripts(folder=None) -> Path:
    cands = [Path(folder)] if folder else [Path.cwd() / "benchmarks", Path(__file__).resolve().parents[1] / "benchmarks"]
    for c in cands:
        if (c / "bench_decode.py").is_file():
            return c
    raise InputError(str(cands[0]), "", "no benchmark scripts here: run from the repository root or give --scripts")


def _demote(text: str) -> str:
    """A script's own headings sit under the report's section heading."""
    return re.sub(r"^#{1,2} ", "### ", text, flags=re.M)


def _versions() -> str:
    out = [f"numpy {numpy.__version__}"]
    for mod in ("scipy", "sklearn", "cv2", "onnxruntime", "mitsuba"):
        try:
            m = __import__(mod)
            out.append(f"{mod} {m.__version__}")
        except Exception:  # noqa: BLE001  (a missing optional package is reported, not fatal)
            out.append(f"{mod} (not installed)")
    return ", ".join(out)


def run_benchmarks(out_md, *, quick: bool = False, scripts=None, only=None, timeout_s: int = 3600,
                   progress=None) -> BenchReport:
    """Run the benchmarks; write ``out_md`` (Markdown) and its figures in ``figures/`` beside it.

    Each script runs in its own process with the report's folder as working directory, so
    one failing script is reported in its section and the others still run.
    """
    folder = find_scripts(scripts)
    out = Path(out_md)
    out.parent.mkdir(parents=True, exist_ok=True)
    names = [n for n in BENCHMARKS if not only or n in only]
    kind = "quick" if quick else "full"
    cmd_line = "defectkit bench" + (" --quick" if quick else "") + f" --out {out.as_posix()}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    sections, index, failed = [], [], []
    t_all = time.perf_counter()
    for name in _progress(names, desc="bench", unit="script", enable=progress):
        b = BENCHMARKS[name]
        args = list(b.quick if quick else b.full) + (["--plots", "figures"] if b.plots else [])
        cmd = [sys.executable, str(folder / name), *args]
        t0 = time.perf_counter()
        try:
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env, cwd=str(out.parent))
            rc, stdout, stderr = res.returncode, res.stdout, res.stderr
        except subprocess.TimeoutExpired as e:
            rc, stdout, stderr = "timeout", e.stdout or "", f"ran past {timeout_s} s"
            stdout = stdout.decode() if isinstance(stdout, bytes) else stdout
        took = time.perf_counter() - t0
        anchor = re.sub(r"[^a-z0-9 -]", "", b.title.lower()).replace(" ", "-")
        index.append(f"- [{b.title}](#{anchor}) ({took:.0f} s)")
        body = [f"\n## {b.title}\n", f"Command: `{' '.join(['python', f'benchmarks/{name}', *args])}` ({took:.0f} s)\n"]
        if rc != 0:
            failed.append(name)
            tail = "\n".join(str(stderr).strip().splitlines()[-8:])
            body.append(f"**failed** (exit {rc}):\n\n```\n{tail}\n```\n")
        else:
            body.append(_demote(stdout.strip()) + "\n")
        sections.append("\n".join(body))
    total = time.perf_counter() - t_all
    head = [f"# defectkit benchmarks ({kind} run)\n",
            f"Written by `{cmd_line}` on {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}: "
            f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, {_versions()}; "
            f"{total / 60:.1f} min in all.\n",
            "Every figure and plot below was measured in this run; each speed stands beside a baseline "
            "measured in the same script (a peer such as OpenCV or scikit-image, or the cost of merely reading "
            "or summing the input), since absolute times on shared machines are noisy. Each section names the "
            "command that made it, which prints that section alone.\n",
            "\n".join(index) + "\n"]
    out.write_text("\n".join(head + sections), encoding="utf-8")
    return BenchReport(out, tuple(failed))
