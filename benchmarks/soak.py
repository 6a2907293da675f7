"""Soak: inspect many captures in one process; latency p50/p99 and memory growth.

Ten different captures (128 x 96, mirror and dented variants) are rendered once, then
inspected in turn ``--n`` times (default 1000) with the shipped model. Memory is the
process's resident set size (``/proc/self/statm``) after the first 50 inspections and at
the end. A station that starts one process per part pays the cold start instead: a
fresh ``python -c "import defectkit; defectkit.inspect(folder)"`` is timed beside a bare
``python -c "import numpy"`` (same run).

Run: ``python benchmarks/soak.py [--n 1000]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

import defectkit
from defectkit.synth import Scene, render


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def cold(cap, warm_ms):
    """Seconds for a fresh interpreter to import defectkit and inspect one capture."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = defectkit.write_capture(os.path.join(tmp, "c"), cap)

        def best(code):
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                subprocess.run([sys.executable, "-c", code, str(folder)], check=True, cwd=tmp, capture_output=True)
                times.append(time.perf_counter() - t0)
            return min(times)

        t_np = best("import numpy")
        t_cold = best("import sys, defectkit; defectkit.inspect(sys.argv[1])")
    print(f"\nCold start (one process per part): {t_cold:.2f} s, {t_cold / t_np:.1f}x a bare `import numpy` "
          f"({t_np:.2f} s) and {t_cold * 1e3 / warm_ms:.0f}x a warm inspection; the inline path imports neither "
          "scikit-learn nor scipy.stats (tested), onnxruntime runs the model.")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    args = ap.parse_args(argv)
    caps = []
    for i in range(10):
        defects = [] if i % 2 == 0 else [{"type": "dent", "center_mm": [3.0 - i, 2.0], "radius_mm": 1.2,
                                          "depth_um": 3.0 + i / 3}]
        sc = Scene.model_validate({"camera": {"width": 128, "height": 96, "field_mm": 36.0},
                                   "part": {"shape": "sphere", "radius_mm": 2000.0, "size_mm": [50.0, 38.0]},
                                   "textures": [{"type": "orange_peel", "amplitude_um": 0.1, "scale_mm": 1.2,
                                                 "seed": i}], "defects": defects, "seed": i})
        caps.append(render(sc).capture)
    from defectkit.classifiers import default_model_dir, load

    model = load(default_model_dir())
    lat, verdicts = [], {}
    rss0 = None
    for k in range(args.n):
        t0 = time.perf_counter()
        v = defectkit.inspect(caps[k % 10], model=model)
        lat.append(time.perf_counter() - t0)
        verdicts[v.verdict] = verdicts.get(v.verdict, 0) + 1
        if k == min(49, args.n // 2):
            rss0 = rss_mb()
    rss1 = rss_mb()
    lat = np.array(lat) * 1e3
    print(f"# soak: {args.n} inspections of 128 x 96 captures in one process\n")
    print("| p50 (ms) | p99 (ms) | max (ms) | RSS after warm-up (MB) | RSS at end (MB) | growth (MB) | verdicts |")
    print("|---|---|---|---|---|---|---|")
    print(f"| {np.percentile(lat, 50):.1f} | {np.percentile(lat, 99):.1f} | {lat.max():.1f} | {rss0:.0f} | "
          f"{rss1:.0f} | {rss1 - rss0:+.1f} | {verdicts} |")
    cold(caps[0], float(np.percentile(lat, 50)))
    expected = {"pass": (args.n + 1) // 2, "fail": args.n // 2}
    print(f"\nResident memory changes by {rss1 - rss0:+.1f} MB over the last {args.n - min(50, args.n // 2 + 1)} inspections; 5 good and 5 dented "
          "captures in turn: " + ("every good one passes and every dented one fails." if verdicts == expected
                                 else f"verdicts {verdicts} against the expected {expected}."))


if __name__ == "__main__":
    main()
