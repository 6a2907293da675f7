"""Synthesis cost: seconds per frame for each renderer and material, and Mitsuba samples
per pixel against the resulting phase noise (speed against error).

Run: ``python benchmarks/bench_synth.py [--sizes 256 512] [--variant llvm_ad_rgb] [--plots DIR]``.
Phase noise is measured on noise-free 16-bit renders against exact truth, so it is the
renderer's own error.
"""

from __future__ import annotations

import argparse

import numpy as np

from _common import add_plot_option, figure, loglog, save  # noqa: E402  (benchmarks/ is the script's folder)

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


def decoded_xy(r):
    # Noise-free 16-bit frames: tell the decoder the render's own noise level (about 1 % of
    # the signal at low spp), so its checks neither reject everything nor accept order errors.
    d = defectkit.decode(r.capture, noise_dn=0.01 * float(np.median(r.capture.frames)))
    return d.screen_xy, d.valid


def phase_error_px(r, decoded=None):
    """RMS screen-coordinate error against the render's truth and the valid share; of
    ``decoded`` (``decoded_xy(r)``) where given, else decoded here."""
    xy, valid = decoded if decoded is not None else decoded_xy(r)
    e = xy - r.capture.truth.screen_xy
    return float(np.sqrt(np.nanmean(e ** 2))), float(valid.mean())


def noise_bias_px(a, b, truth):
    """Split the error of two renders that differ only in Mitsuba's seed: noise is
    RMS(a - b) / sqrt 2; bias is what the mean of the two keeps against the exact truth
    beyond its own share of the noise (noise² / 2). Also the mean signed error (x, y)."""
    noise = float(np.sqrt(np.nanmean((a - b) ** 2) / 2))
    m = (a + b) / 2 - truth
    bias = float(np.sqrt(max(0.0, np.nanmean(m ** 2) - noise ** 2 / 2)))
    return noise, bias, np.nanmean(m.reshape(-1, 2), axis=0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--variant", default=None)
    ap.add_argument("--errors-only", action="store_true", help="only the spp-against-error table")
    ap.add_argument("--spp", type=int, nargs="+", default=[4, 16, 64])
    add_plot_option(ap)
    args = ap.parse_args(argv)
    var = args.variant or choose_variant()
    frames = 26   # 4-step x 3 periods x 2 axes + black + white
    print(f"# bench_synth (Mitsuba variant {var}; {frames} frames per capture)\n")
    if not args.errors_only:
        print("| size | material | renderer | spp | s / capture | s / frame | ratio to analytic | renders |")
        print("|---|---|---|---|---|---|---|---|")
    # Warm-up: Dr.Jit compiles each material's kernels on first use; that is not rendering.
    for mat in MATERIALS.values():
        render(scene(min(args.sizes), mat, 4), "mitsuba", variant=var)
    speed = []
    for n in ([] if args.errors_only else args.sizes):
        t_an = None
        for name, mat in MATERIALS.items():
            for renderer in (["analytic", "mitsuba"] if mat["type"] == "mirror" else ["mitsuba"]):
                r = render(scene(n, mat, 16), renderer, variant=var)
                if renderer == "analytic":
                    t_an = r.seconds
                print(f"| {n}² | {name} | {renderer} | {16 if renderer == 'mitsuba' else '-'} | {r.seconds:.2f} | "
                      f"{r.seconds / frames:.3f} | {r.seconds / t_an:.1f} | {r.renders} |")
                speed.append((n, name, renderer, r.seconds / t_an))
    if speed:
        print()
        print("\"renders\" counts Mitsuba images: light transport is linear, so each phase period needs "
              "three renders (constant, cosine, sine) for any number of shifts; paint renders its coat and its "
              "diffuse base separately. The exact tracer traces 4 rays per pixel footprint.\n")
    n = min(args.sizes)
    print(f"## Samples per pixel against the renderer's screen-coordinate error ({n}², noise-free sensor)\n")
    print("| material | spp | s / capture | RMS error vs exact truth (screen px) | valid | noise (A vs B) | "
          "bias (vs exact tracer) | mean signed x, y |")
    print("|---|---|---|---|---|---|---|---|")
    r = render(scene(n, MATERIALS["mirror"], 1), "analytic")
    e, v = phase_error_px(r)
    analytic = (r.seconds, e)
    print(f"| mirror, analytic (4 rays per pixel footprint) | - | {r.seconds:.2f} | {e:.4f} | {v:.3f} | 0 | "
          f"{e:.4f} | - |")
    curves = {}
    split = {}
    for name, mat in MATERIALS.items():
        for spp in args.spp:
            # Seed A (the scene's default) is the timed render; seed B only splits its error.
            r = render(scene(n, mat, spp), "mitsuba", variant=var)
            dec_a = decoded_xy(r)
            e, v = phase_error_px(r, dec_a)
            b, _ = decoded_xy(render(scene(n, mat, spp, seed=1), "mitsuba", variant=var))
            noise, bias, mxy = noise_bias_px(dec_a[0], b, r.capture.truth.screen_xy)
            curves.setdefault(name, []).append((spp, r.seconds, e, v))
            split.setdefault(name, []).append((spp, noise, bias))
            print(f"| {name} | {spp} | {r.seconds:.2f} | {e:.4f} | {v:.3f} | {noise:.4f} | {bias:.4f} | "
                  f"{mxy[0]:+.4f}, {mxy[1]:+.4f} |")
    print()
    print("Noise is RMS(A - B) / sqrt 2 of two renders that differ only in Mitsuba's seed; bias is "
          "sqrt(max(0, mean((A + B) / 2 - truth)² - noise² / 2)), the error more samples do not remove.\n")
    mir = curves["mirror"]
    print("Reading the tables:")
    if speed:
        ratios = [x[3] for x in speed if x[2] == "mitsuba" and x[1] == "mirror"]
        print(f"- For a mirror the exact tracer is the full model at {min(ratios):.0f}-{max(ratios):.0f}x less "
              "cost than Mitsuba at 16 spp.")
    print(f"- Mitsuba's mirror error falls from {mir[0][2]:.3f} px at {mir[0][0]} spp to {mir[-1][2]:.3f} px at "
          f"{mir[-1][0]} spp ({mir[-1][1] / mir[0][1]:.1f}x the time); the exact tracer's is {analytic[1]:.4f} px "
          f"in {analytic[0]:.2f} s, which is why mirrors through a pinhole never go to Mitsuba.")
    ms = split["mirror"]
    print(f"- Split: the mirror's noise is {ms[0][1]:.4f} px at {ms[0][0]} spp and {ms[-1][1]:.4f} at {ms[-1][0]}; "
          f"its bias {ms[0][2]:.4f} and {ms[-1][2]:.4f} (the screen texture looked up nearest-neighbour and the "
          "world origin at the camera gave 0.056 px of bias at any spp until both were fixed).")
    rc = curves["rough conductor (alpha 0.001)"]
    print(f"- A rough conductor decodes on {100 * rc[0][3]:.0f} % of the pixels at {rc[0][0]} spp and "
          f"{100 * rc[-1][3]:.0f} % at {rc[-1][0]} spp: its Monte Carlo noise, not the sensor, limits it.\n")
    fig, ax = figure(figsize=(5.5, 4))
    for i, (name, pts) in enumerate(curves.items()):
        ax.plot([p[1] for p in pts], [p[2] for p in pts], "o-", color=f"C{i}", label=f"Mitsuba: {name}")
        for spp, t, e, _ in pts:
            ax.annotate(f"{spp} spp", (t, e), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.scatter([analytic[0]], [max(analytic[1], 1e-6)], marker="*", s=120, color="k", label="exact tracer: mirror")
    loglog(ax)
    ax.set_xlabel("seconds per capture")
    ax.set_ylabel("RMS screen-coordinate error (px)")
    ax.set_title(f"synthesis: error against time ({n}², noise-free sensor)", fontsize=9)
    ax.legend(fontsize=7)
    save(fig, args.plots, "synthesis-error.png", "synthesis: renderer and samples per pixel, error against time")


if __name__ == "__main__":
    main()
