"""Inline latency per stage on a 1 MP, 48-frame capture, against the decode floor.

The capture (1024 x 1024, 8-step x 3 periods x 2 axes, 8-bit, a sphere with orange peel
and a dent) is rendered with the exact mirror tracer in the run; ``defectkit.inspect``
runs with the shipped model. The floor is one pass reading the stack into float32 and
summing it, measured in the same run.

Run: ``python benchmarks/bench_inspect.py [--size 1024] [--repeat 3] [--plots DIR]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from _common import add_plot_option, figure, save, timed  # noqa: E402  (benchmarks/ is the script's folder)

import defectkit
from defectkit.synth import Scene, render


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--repeat", type=int, default=3)
    add_plot_option(ap)
    args = ap.parse_args(argv)
    n = args.size
    sc = Scene.model_validate({
        "camera": {"width": n, "height": n, "field_mm": 60.0},
        "part": {"shape": "sphere", "radius_mm": 2500.0, "size_mm": [80.0, 80.0]},
        "screen": {"size_px": [2560, 1440], "pitch_mm": [0.2, 0.2]},
        "textures": [{"type": "orange_peel", "amplitude_um": 0.1, "scale_mm": 1.2, "seed": 1}],
        "defects": [{"type": "dent", "center_mm": [5.0, 4.0], "radius_mm": 1.5, "depth_um": 4.0}],
        "sequence": {"periods_px": [4096, 512, 64], "steps": 8, "uniform": False},
        "supersample": 1, "seed": 2})
    t0 = time.perf_counter()
    cap = render(sc).capture
    t_render = time.perf_counter() - t0
    assert cap.frames.shape == (48, n, n)
    floor, _ = timed(lambda: np.sum(cap.frames, axis=0, dtype=np.float32), args.repeat)
    floor_copy, _ = timed(lambda: cap.frames.astype(np.float32).sum(axis=0), args.repeat)
    defectkit.inspect(cap)    # warm-up: model load and first-call costs are not inline latency
    runs = [defectkit.inspect(cap) for _ in range(args.repeat)]
    best = min(runs, key=lambda v: v.timing_ms["total"])
    print(f"# bench_inspect: {n} x {n}, 48 frames, shipped model (capture rendered in {t_render:.1f} s)\n")
    print(f"verdict: {best.verdict} ({best.reason})\n")
    print("| stage | time (ms) | ratio to the floor |")
    print("|---|---|---|")
    print(f"| floor: `np.sum(stack, axis=0, dtype=float32)` | {floor * 1e3:.1f} | 1.0 |")
    print(f"| floor with a float32 copy of the stack | {floor_copy * 1e3:.1f} | {floor_copy / floor:.1f} |")
    for k, v in best.timing_ms.items():
        print(f"| {k} | {v:.1f} | {v / 1e3 / floor:.1f} |")
    stages = [k for k in best.timing_ms if k != "total"]
    top = sorted(stages, key=lambda k: -best.timing_ms[k])[:2]
    print(f"\nAt {n} x {n} the two costliest stages are {top[0]} ({best.timing_ms[top[0]] / 1e3:.2f} s) and "
          f"{top[1]} ({best.timing_ms[top[1]] / 1e3:.2f} s); the whole inspection is "
          f"{best.timing_ms['total'] / 1e3 / floor_copy:.0f}x reading the stack into float32 and summing it. The "
          "shipped model is trained at its distribution's scale (about 0.3 mm per pixel), so this benchmark "
          "measures cost, not verdict quality, at other scales.")
    fig, ax = figure(figsize=(5.5, 3.2))
    ax.barh(stages, [best.timing_ms[k] / (floor_copy * 1e3) for k in stages])
    ax.set_xlabel("time per stage / float32 convert-and-sum of the stack (same run)")
    ax.set_title(f"inline inspection, {n} x {n}, 48 frames", fontsize=9)
    save(fig, args.plots, "inline-stages.png", "inline latency per stage")


if __name__ == "__main__":
    main()
