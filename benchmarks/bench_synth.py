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
    sensor = dict(QUIET16)      # 16 bits leave paint's ~7 % return far above quantisation
    return Scene.model_validate({"camera": {"width": n, "height": n}, "material": material, "spp": spp,
                                 "sensor": sensor, "sequence": {"periods_px": [2048, 256, 32], "steps": 4},
                                 **kw})


def phase_error_px(r):
    # Noise-free 16-bit frames: tell the decoder the render's own noise level (about 1 % of
    # the signal at low spp), so its checks neither reject everything nor accept order errors.
    d = defectkit.decode(r.capture, noise_dn=0.01 * float(np.median(r.capture.frames)))
    e = d.screen_xy - r.capture.truth.screen_xy
    return float(np.sqrt(np.nanmean(e ** 2))), float(d.valid.mean())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--variant", default=None)
    ap.add_argument("--errors-only", action="store_true", help="only the spp-against-error table")
    args = ap.parse_args(argv)
    var = args.variant or choose_variant()
    frames = 26   # 4-step x 3 periods x 2 axes + black + white
    print(f"# bench_synth (Mitsuba variant {var}; {frames} frames per capture)\n")
    print("| size | material | renderer | spp | s / capture | s / frame | ratio to analytic | renders |")
    print("|---|---|---|---|---|---|---|---|")
    for n in ([] if args.errors_only else args.sizes):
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
    print("| material | spp | s / capture | RMS error vs exact truth (screen px) | valid |")
    print("|---|---|---|---|---|")
    r = render(scene(n, MATERIALS["mirror"], 1), "analytic")
    e, v = phase_error_px(r)
    print(f"| mirror, analytic (4 rays per pixel footprint) | - | {r.seconds:.2f} | {e:.4f} | {v:.3f} |")
    for name, mat in MATERIALS.items():
        for spp in (4, 16, 64):
            r = render(scene(n, mat, spp), "mitsuba", variant=var)
            e, v = phase_error_px(r)
            print(f"| {name} | {spp} | {r.seconds:.2f} | {e:.4f} | {v:.3f} |")


if __name__ == "__main__":
    main()
