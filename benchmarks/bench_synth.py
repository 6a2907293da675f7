"""Synthesis cost: seconds per frame for each renderer and material, and Mitsuba samples
per pixel against the resulting phase noise (speed against error).

Run: ``python benchmarks/bench_synth.py [--sizes 256 512] [--variant llvm_ad_rgb]``.
Phase noise is measured on noise-free 16-bit renders against exact truth, so it is the
renderer's own error.
"""

from __future__ import annotations

import argparse

import numpy as np

import defectkit
from defectkit.synth import Scene, render
from defectkit.synth.mitsuba_render import choose_variant

QUIET16 = {"bit_depth": 16, "full_well_dn": 40000.0, "black_dn": 100.0, "e_per_dn": None, "read_noise_dn": 0.0}
MATERIALS = {"mirror": {"type": "mirror"}, "rough conductor (alpha 0.001)": {"type": "rough_conductor", "alpha": 0.001},
             "paint (smooth coat, diffuse 0.2)": {"type": "paint", "diffuse": 0.2}}


def scene(n, material, spp, **kw):
    gain = 1.0 / (0.04 + 0.16 * 0.2) if material["type"] == "paint" else 1.0
    sensor = dict(QUIET16, full_well_dn=QUIET16["full_well_dn"] * gain)
    return Scene.model_validate({"camera": {"width": n, "height": n}, "material": material, "spp": spp,
                                 "sensor": sensor, "sequence": {"periods_px": [2048, 256, 32], "steps": 4},
                                 **kw})


def phase_error_px(r):
    d = defectkit.decode(r.capture, noise_dn=1.0, z_order=1e6, min_snr=0, min_snr_unwrap=0)
    e = d.screen_xy - r.capture.truth.screen_xy
    return float(np.sqrt(np.nanmean(e ** 2)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--variant", default=None)
    args = ap.parse_args(argv)
    var = args.variant or choose_variant()
    frames = 26   # 4-step x 3 periods x 2 axes + black + white
    print(f"# bench_synth (Mitsuba variant {var}; {frames} frames per capture)\n")
    print("| size | material | renderer | spp | s / capture | s / frame | ratio to analytic | renders |")
    print("|---|---|---|---|---|---|---|---|")
    for n in args.sizes:
        t_an = None
        for name, mat in MATERIALS.items():
            for renderer in (["analytic", "mitsuba"] if mat["type"] == "mirror" else ["mitsuba"]):
                r = render(scene(n, mat, 16), renderer, variant=var)
                if renderer == "analytic":
                    t_an = r.seconds
                print(f"| {n}² | {name} | {renderer} | {16 if renderer == 'mitsuba' else '-'} | {r.seconds:.2f} | "
                      f"{r.seconds / frames:.3f} | {r.seconds / t_an:.1f} | {r.renders} |")
    print()
    n = min(args.sizes)
    print(f"## Samples per pixel against the renderer's screen-coordinate error ({n}², noise-free sensor)\n")
    print("| material | spp | s / capture | RMS error vs exact truth (screen px) |")
    print("|---|---|---|---|")
    r = render(scene(n, MATERIALS["mirror"], 1), "analytic")
    print(f"| mirror, analytic (4 rays per pixel footprint) | - | {r.seconds:.2f} | {phase_error_px(r):.4f} |")
    for name, mat in MATERIALS.items():
        for spp in (4, 16, 64):
            r = render(scene(n, mat, spp), "mitsuba", variant=var)
            print(f"| {name} | {spp} | {r.seconds:.2f} | {phase_error_px(r):.4f} |")


if __name__ == "__main__":
    main()
