"""Soak: inspect many captures in one process; latency p50/p99 and memory growth.

Ten different captures (128 x 96, mirror and dented variants) are rendered once, then
inspected in turn ``--n`` times (default 1000) with the shipped model. Memory is the
process's resident set size (``/proc/self/statm``) after the first 50 inspections and at
the end.

Run: ``python benchmarks/soak.py [--n 1000]``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import defectkit
from defectkit.synth import Scene, render


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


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
    expected = {"pass": (args.n + 1) // 2, "fail": args.n // 2}
    print(f"\nResident memory changes by {rss1 - rss0:+.1f} MB over the last {args.n - min(50, args.n // 2 + 1)} inspections; 5 good and 5 dented "
          "captures in turn: " + ("every good one passes and every dented one fails." if verdicts == expected
                                 else f"verdicts {verdicts} against the expected {expected}."))


if __name__ == "__main__":
    main()
