"""Model only what a scene needs, measured.

1. Renderers: for a set of scenes, the renderer ``synth.render(renderer="auto")`` picks, its
   screen-coordinate difference from the full Mitsuba model (64 spp), and the time saved.
2. Decoder: how many fringe periods are used (``max_periods``) against error and time.
3. Features: the time of the default ``FeatureSpec()`` (the one the shipped model records)
   against one family alone (the inline path computes only the families its model names).

Run: ``python benchmarks/bench_needs.py [--size 128]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import defectkit
from defectkit.synth import Scene, choose_renderer, render

QUIET16 = {"bit_depth": 16, "full_well_dn": 40000.0, "black_dn": 100.0, "e_per_dn": None, "read_noise_dn": 0.0}


def _scene(n, **kw):
    base = {"camera": {"width": n, "height": int(n * 0.75)}, "sensor": QUIET16, "spp": 64, "supersample": 4,
            "sequence": {"periods_px": [2048, 256, 32], "steps": 4}}
    base.update(kw)
    return Scene.model_validate(base)


def _decoded(r):
    return defectkit.decode(r.capture, noise_dn=0.01 * float(np.median(r.capture.frames)))


def renderers(n):
    scenes = {
        "flat mirror": _scene(n),
        "curved mirror with a 4 µm dent": _scene(n, part={"shape": "sphere", "radius_mm": 1500.0},
                                                 defects=[{"type": "dent", "center_mm": [3, 2], "radius_mm": 1.2,
                                                           "depth_um": 4.0}]),
        "mirror with orange peel": _scene(n, textures=[{"type": "orange_peel", "amplitude_um": 0.2,
                                                        "scale_mm": 1.0}]),
        "rough conductor (alpha 0.001)": _scene(n, material={"type": "rough_conductor", "alpha": 0.001}),
        "paint (diffuse 0.2)": _scene(n, material={"type": "paint", "diffuse": 0.2}),
        "mirror, thin lens (2 mm aperture)": _scene(n, camera={"width": n, "height": int(n * 0.75),
                                                               "model": "thin_lens", "aperture_radius_mm": 2.0}),
    }
    print("## Renderer: the automatic choice against the full Mitsuba model\n")
    print("| scene | auto picks | why | auto (s) | Mitsuba 64 spp (s) | time saved | screen px difference (RMS) |")
    print("|---|---|---|---|---|---|---|")
    saved, diffs = [], []
    for name, sc in scenes.items():
        pick, why = choose_renderer(sc)
        ra = render(sc)
        if pick == "mitsuba":
            print(f"| {name} | mitsuba | {why} | {ra.seconds:.2f} | (same) | - | - |")
            continue
        rm = render(sc, "mitsuba")
        da, dm = _decoded(ra), _decoded(rm)
        both = da.valid & dm.valid
        diff = float(np.sqrt(np.mean((da.screen_xy[both] - dm.screen_xy[both]) ** 2)))
        print(f"| {name} | {pick} | {why} | {ra.seconds:.2f} | {rm.seconds:.2f} | {rm.seconds / ra.seconds:.0f}x | "
              f"{diff:.4f} |")
        saved.append(rm.seconds / ra.seconds)
        diffs.append(diff)
    print(f"\nThe automatic choice sends every perfect mirror through a pinhole to the exact tracer, "
          f"{min(saved):.0f}-{max(saved):.0f}x cheaper than Mitsuba at 64 spp and within Mitsuba's own Monte Carlo "
          f"noise ({min(diffs):.3f}-{max(diffs):.3f} px); roughness, paint and defocus go to Mitsuba.\n")


def periods(n):
    sc = _scene(n, sensor={"bit_depth": 8, "full_well_dn": 200.0, "read_noise_dn": 1.0},
                sequence={"periods_px": [2048, 512, 128, 32], "steps": 4})
    cap = render(sc).capture
    print("## Decoder: fringe periods used against error and time\n")
    print("| periods used | time (ms) | RMS error vs truth (screen px) | valid |")
    print("|---|---|---|---|")
    res = {}
    for k in (2, 3, 4):
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            d = defectkit.decode(cap, max_periods=k)
            best = min(best, time.perf_counter() - t0)
        err = "all flagged, none wrong" if not d.valid.any() else \
            f"{np.sqrt(np.mean((d.screen_xy[d.valid] - cap.truth.screen_xy[d.valid]) ** 2)):.4f}"
        print(f"| {k} ({', '.join(f'{p:g}' for p in d.info['axes']['x']['periods'])}) | {best * 1e3:.1f} | "
              f"{err} | {d.valid.mean():.3f} |")
        res[k] = (best, d.valid.mean())
    print(f"\nWith two periods {100 * res[2][1]:.0f} % of the pixels decode (a period ratio of 64 is not unwrapped "
          f"at this noise: flagged, not guessed); three make {100 * res[3][1]:.0f} % valid; a fourth costs "
          f"{res[4][0] / res[3][0]:.1f}x the time of three.\n")


SHIPPED = "FeatureSpec() (the shipped model's)"


def features(n):
    from defectkit.classifiers import default_model_dir, load
    from defectkit.features import FAMILIES, FeatureSpec, feature_maps, tile_features
    from defectkit.geometry import normals_from_decoded

    cap = render(_scene(n, sensor={"bit_depth": 8, "full_well_dn": 200.0, "read_noise_dn": 1.0})).capture
    dec = defectkit.decode(cap)
    nf = normals_from_decoded(cap, dec)
    model_spec = load(default_model_dir()).spec
    print("## Features: the default spec (the shipped model's) against one family\n")
    print("| spec | families | features | time (ms) |")
    print("|---|---|---|---|")
    times = {}
    assert model_spec == FeatureSpec(), "the shipped model records the default spec"
    for name, spec in ((SHIPPED, model_spec),
                       ("curvature only", model_spec.model_copy(update={"families": ("curvature",)}))):
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            tf = tile_features(feature_maps(dec, nf, spec=spec), spec=spec)
            best = min(best, time.perf_counter() - t0)
        print(f"| {name} | {', '.join(spec.families)} | {tf.X.shape[1]} | {best * 1e3:.1f} |")
        times[name] = best
    print(f"\nThe inline path computes only the families the model's spec names: the shipped model names "
          f"{len(model_spec.families)} of {len(FAMILIES)}; a model trained on curvature alone would cost "
          f"{times[SHIPPED] / times['curvature only']:.1f}x less per field.\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    args = ap.parse_args(argv)
    print(f"# bench_needs ({args.size} px wide captures)\n")
    renderers(args.size)
    periods(args.size)
    features(args.size)


if __name__ == "__main__":
    main()
