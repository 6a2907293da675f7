"""``defectkit bench``: run the benchmark scripts and collect one report.

The scripts live in the repository's ``benchmarks/`` folder (they are not installed);
each prints Markdown tables measured in its own run, every speed beside a baseline from
the same run. ``--quick`` runs them at small sizes, so the whole report fits a CI budget.
"""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["run_benchmarks", "BENCHMARKS"]

#: script -> (full arguments, quick arguments)
BENCHMARKS = {
    "bench_decode.py": ([], ["--size", "256", "--repeat", "1"]),
    "bench_reconstruct.py": ([], ["--size", "256", "--repeat", "1", "--methods", "lsq"]),
    "bench_features.py": ([], ["--size", "256"]),
    "bench_classify.py": ([], ["--captures", "12"]),
    "bench_inspect.py": (["--plot", "{out}/inline-stages.png"],
                         ["--size", "256", "--repeat", "1", "--plot", "{out}/inline-stages.png"]),
    "soak.py": ([], ["--n", "50"]),
    "bench_synth.py": ([], ["--sizes", "64", "--errors-only"]),
    "validate_plan.py": ([], []),
    "bench_needs.py": ([], ["--size", "64"]),
}


def find_scripts(folder=None) -> Path:
    from ._errors import InputError

    cands = [Path(folder)] if folder else [Path.cwd() / "benchmarks", Path(__file__).resolve().parents[1] / "benchmarks"]
    for c in cands:
        if (c / "bench_decode.py").is_file():
            return c
    raise InputError(str(cands[0]), "", "no benchmark scripts here: run from the repository root or give --scripts")


def run_benchmarks(out_md, *, quick: bool = False, scripts=None, only=None, timeout_s: int = 1800) -> Path:
    """Run the benchmarks; write ``out_md`` (Markdown) and PNGs beside it."""
    folder = find_scripts(scripts)
    out = Path(out_md)
    out.parent.mkdir(parents=True, exist_ok=True)
    parts = [f"# defectkit benchmarks ({'quick' if quick else 'full'} run)\n",
             f"{datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}, {platform.machine()}, "
             f"Python {platform.python_version()}, {os.cpu_count()} CPUs. Every figure below was measured in this "
             "run, each speed beside its baseline from the same script.\n"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for name, (full, fast) in BENCHMARKS.items():
        if only and name not in only:
            continue
        args = [a.replace("{out}", str(out.parent)) for a in (fast if quick else full)]
        cmd = [sys.executable, str(folder / name), *args]
        t0 = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env, cwd=str(out.parent))
        took = time.perf_counter() - t0
        parts.append(f"\n## `{name} {' '.join(args)}` ({took:.0f} s)\n")
        if res.returncode != 0:
            tail = "\n".join(res.stderr.strip().splitlines()[-5:])
            parts.append(f"**failed** (exit {res.returncode}):\n\n```\n{tail}\n```\n")
        else:
            parts.append(res.stdout.strip() + "\n")
    if (out.parent / "inline-stages.png").exists():
        parts.append("\n![inline stages](inline-stages.png)\n")
    out.write_text("\n".join(parts), encoding="utf-8")
    return out
