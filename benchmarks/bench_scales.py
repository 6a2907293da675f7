"""Four scales, one model: the shipped model, unchanged, on the same parts seen by stations of
0.05, 0.1, 0.2 and 0.4 mm per pixel.

``--n`` parts are drawn from the default distribution (mirror material only: the exact
tracer renders the 0.05 mm station's 600 x 450 px in seconds, where Mitsuba's paint would
take minutes), seed 3 (the model was trained on seed 1). Every part is rendered four
times with the same scene except the camera: its field stays 30 mm wide and its pixel
count follows the footprint, so the four stations see one surface (one ray per pixel at
every station: the 0.05 mm one's 600 x 450 px would take 25 s a capture supersampled).
Each capture is scored
as ``defectkit.classifiers.evaluate`` scores it (decode, normals, tile features on the
canonical grid, the ONNX model); the image score is the largest tile score.

Beside it, the textbook baseline on the same maps: the whitened matched filter on the
grid's mean curvature (``features._matched``: Laplacian-of-Gaussian templates of 0.6-1.6
mm, whitened by the part's own measured curvature spectrum), its image score the largest
z over the part.

Printed per station: image ROC AUC with a 95 % bootstrap interval over the parts, the
false-call rate on good parts and the recall on defective ones at the card's threshold
(each with n and a Clopper-Pearson 95 % interval), and the AUC's paired difference to the
0.1 mm station's (bootstrap interval). The 0.1-0.6 mm training range covers 0.1-0.4;
0.05 lies below it, where the grid downsamples by 6 (``checks.MAX_GRID_DOWNSAMPLE``).

Run: ``python benchmarks/bench_scales.py [--n 40]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from _common import rate_cell  # noqa: E402  (benchmarks/ is the script's folder)
from defectkit.classifiers.metrics import roc_auc as _auc

SCALES = (0.05, 0.1, 0.2, 0.4)
FIELD_MM = 30.0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args(argv)
    from defectkit.classifiers import default_model_dir, load
    from defectkit.classifiers.training import capture_maps, matched_image_score, part_score
    from defectkit.features import tile_features
    from defectkit.synth import render
    from defectkit.synth.dataset import MaterialChoice, default_distribution, sample_scene

    model = load(default_model_dir())
    card = model.card
    base = default_distribution()
    scores = {s: [] for s in SCALES}
    baseline = {s: [] for s in SCALES}
    truth = []
    t_render = {s: 0.0 for s in SCALES}
    t0 = time.perf_counter()
    for i in range(args.n):
        for s in SCALES:
            w = int(round(FIELD_MM / s))
            dist = base.model_copy(update={"pixel_mm": (s, s), "width": w, "height": int(round(0.75 * w)),
                                           "materials": (MaterialChoice(type="mirror"),), "supersample": 1})
            scene = sample_scene(dist, args.seed, i)
            t1 = time.perf_counter()
            cap = render(scene).capture
            t_render[s] += time.perf_counter() - t1
            fm, _, _ = capture_maps(cap, model.spec)
            # At the card's reference tile count: above its threshold when the part's largest
            # tile is above the one for its count (+inf, beyond the fitted range, capped at 2:
            # it ranks first).
            scores[s].append(part_score(model, tile_features(fm, spec=model.spec)).adjusted)
            baseline[s].append(matched_image_score(fm, model.spec))
        truth.append(int(bool(scene.defects)))
    y = np.array(truth)
    S = {s: np.array(v) for s, v in scores.items()}
    B = {s: np.array(v) for s, v in baseline.items()}
    rng = np.random.default_rng(0)
    boot = [rng.integers(0, args.n, args.n) for _ in range(2000)]
    print(f"# bench_scales: the shipped model `{card.name}` (fitted at {card.pixel_mm[0]:.3g}-{card.pixel_mm[1]:.3g} "
          f"mm per pixel, judges {card.accepts_pixel_mm[0]:.3g}-{card.accepts_pixel_mm[1]:.3g}) on {args.n} mirror "
          f"parts ({int(y.sum())} defective, seed {args.seed}) at four station scales; "
          f"{time.perf_counter() - t0:.0f} s in all\n")
    print("| station (mm/px) | image (px) | image ROC AUC [95 % CI] | AUC - AUC(0.1 mm) [95 % CI] "
          "| false calls on good parts (n) [95 % CI] | recall on defective parts (n) [95 % CI] "
          "| whitened matched filter: image ROC AUC [95 % CI] | render (s) |")
    print("|---|---|---|---|---|---|---|---|")
    ref = S[0.1]
    for s in SCALES:
        a = _auc(y, S[s])
        bs = np.array([_auc(y[b], S[s][b]) for b in boot])
        ds = np.array([_auc(y[b], S[s][b]) - _auc(y[b], ref[b]) for b in boot])
        bs, ds = bs[np.isfinite(bs)], ds[np.isfinite(ds)]
        good, bad = y == 0, y == 1
        fc, rc = int(np.sum(S[s][good] > card.threshold)), int(np.sum(S[s][bad] > card.threshold))
        w = int(round(FIELD_MM / s))
        bb = np.array([_auc(y[b], B[s][b]) for b in boot])
        bb = bb[np.isfinite(bb)]
        base_cell = f"{_auc(y, B[s]):.3f} [{np.percentile(bb, 2.5):.3f}, {np.percentile(bb, 97.5):.3f}]"
        print(f"| {s:g} | {w} x {int(round(0.75 * w))} | {a:.3f} [{np.percentile(bs, 2.5):.3f}, "
              f"{np.percentile(bs, 97.5):.3f}] | {a - _auc(y, ref):+.3f} [{np.percentile(ds, 2.5):+.3f}, "
              f"{np.percentile(ds, 97.5):+.3f}] | {rate_cell(fc, int(good.sum()))} "
              f"| {rate_cell(rc, int(bad.sum()))} | {base_cell} | {t_render[s]:.0f} |")
    print(f"\nThreshold {card.threshold:.3f} (the card's). The four AUCs span "
          f"{max(_auc(y, S[s]) for s in SCALES) - min(_auc(y, S[s]) for s in SCALES):.3f} (issue 15's bar: within "
          "0.02 of each other). Mirror parts only; other materials are in `bench_model.py`.\n")


if __name__ == "__main__":
    main()
