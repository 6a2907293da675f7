"""Faint defects, reported apart: the shipped model and the whitened matched filter.

Issue 15 counts faint defects separately: dents and bumps 0.5-1.2 µm deep at sigma
0.8-2 mm, and scratches 0.05-0.1 mm wide and 1-2 µm deep, on 0.08-0.2 µm orange peel. Their
slopes stand several times above the texture's, so a whitened detector can find them;
``plan``'s detection limit is conservative and is not the bar.

Two sets of mirror parts at 0.08-0.2 mm per pixel (192 x 144 px, the exact tracer) are
rendered in the run: ``--calib`` good parts (seed 11), on which the matched filter's
threshold is set (the 0.98 quantile of their largest z, the rule the model's card uses for
its own threshold), and ``--n`` test parts (seed 12, 40 % good, one faint defect on each of
the others). Per defect type: recall at the model card's threshold and at the filter's,
with Clopper-Pearson intervals; per set: false calls on good parts and image ROC AUC with
bootstrap intervals.

Run: ``python benchmarks/bench_faint.py [--n 120] [--calib 50]``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import rate_cell  # noqa: E402  (benchmarks/ is the script's folder)
from defectkit.classifiers.metrics import bootstrap_auc


def faint_distribution(good_fraction: float):
    from defectkit.synth.dataset import DefectChoice, MaterialChoice, default_distribution

    return default_distribution().model_copy(update={
        "width": 192, "height": 144, "pixel_mm": (0.08, 0.2), "good_fraction": good_fraction, "max_defects": 1,
        "materials": (MaterialChoice(type="mirror"),),
        "orange_peel_um": (0.08, 0.2),
        "defects": (DefectChoice(type="dent", weight=2.0, radius_mm=(0.8, 2.0), depth_um=(0.5, 1.2)),
                    DefectChoice(type="bump", weight=1.0, radius_mm=(0.8, 2.0), depth_um=(0.5, 1.2)),
                    # Scratches: radius_mm is a quarter of the length (6-16 mm).
                    DefectChoice(type="scratch", weight=2.0, radius_mm=(1.5, 4.0), depth_um=(1.0, 2.0),
                                 width_mm=(0.05, 0.1))),
    })


def _scores(folder, model):
    """Per capture: model image score, filter image score, and per defect (type, model
    hit score, filter hit score) as the largest score over the defect's truth pixels."""
    from defectkit import read_capture
    from defectkit.classifiers.training import capture_maps, matched_image_score, part_score
    from defectkit.features import tile_features

    rows = sorted((json.loads(x) for x in (Path(folder) / "manifest.jsonl").read_text().splitlines() if x.strip()),
                  key=lambda r: r["id"])
    out = []
    for r in rows:
        cap = read_capture(Path(folder) / r["path"])
        fm, _, _ = capture_maps(cap, model.spec)
        tf = tile_features(fm, spec=model.spec)
        ps = part_score(model, tf)
        smap = ps.tiles[tf.index]
        z = fm.on_camera("matched", raw=True) if "matched" in fm.raw else None
        m = cap.truth.defect_mask
        defects = []
        for k, d in enumerate(cap.truth.defects, start=1):
            on = m == k
            if not on.any():
                continue
            zs = float(np.nanmax(z[on])) if z is not None and np.isfinite(z[on]).any() else 0.0
            # At the card's reference tile count, as the part's score is.
            defects.append((d["type"], float(model.card.count_adjusted(min(float(np.max(smap[on])), 2.0), ps.n_tiles)),
                            zs))
        out.append(dict(good=bool(r["good"]), model=ps.adjusted,
                        matched=matched_image_score(fm, model.spec), defects=defects))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=120)
    ap.add_argument("--calib", type=int, default=50)
    args = ap.parse_args(argv)
    from defectkit.classifiers import default_model_dir, load
    from defectkit.synth.dataset import generate

    model = load(default_model_dir())
    thr = model.card.threshold
    tmp = Path(tempfile.mkdtemp())
    try:
        t0 = time.perf_counter()
        generate(tmp / "calib", args.calib, seed=11, dist=faint_distribution(1.0), progress=False)
        generate(tmp / "test", args.n, seed=12, dist=faint_distribution(0.4), progress=False)
        t_gen = time.perf_counter() - t0
        calib = _scores(tmp / "calib", model)
        test = _scores(tmp / "test", model)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    mthr = float(np.quantile([c["matched"] for c in calib], 0.98, method="higher"))
    y = np.array([0 if c["good"] else 1 for c in test])
    print(f"# bench_faint: faint defects on {args.n} mirror parts ({int(y.sum())} defective, seed 12) at 0.08-0.2 mm "
          f"per pixel, the matched filter's threshold from {args.calib} good parts (seed 11); rendered in "
          f"{t_gen:.0f} s\n")
    print("| detector | threshold | image ROC AUC [95 % CI] | false calls on good parts (n) [95 % CI] "
          "| false calls, calibration set (n) [95 % CI] |")
    print("|---|---|---|---|---|")
    for name, key, t in (("shipped model (card threshold)", "model", thr), ("whitened matched filter", "matched", mthr)):
        s = np.array([c[key] for c in test])
        a, lo, hi = bootstrap_auc(y, s)
        fc = int(np.sum(s[y == 0] > t))
        cfc = int(sum(c[key] > t for c in calib))
        print(f"| {name} | {t:.3g} | {a:.3f} [{lo:.3f}, {hi:.3f}] | {rate_cell(fc, int((y == 0).sum()))} "
              f"| {rate_cell(cfc, len(calib))} |")
    print("\n| defect type | depth (µm) | n | recall, shipped model [95 % CI] | recall, matched filter [95 % CI] |")
    print("|---|---|---|---|---|")
    dist = faint_distribution(0.4)
    for dc in dist.defects:
        hits = [(ms > thr, zs > mthr) for c in test for (t, ms, zs) in c["defects"] if t == dc.type]
        n = len(hits)
        hm = sum(h[0] for h in hits)
        hz = sum(h[1] for h in hits)
        extra = f", {dc.width_mm[0]:g}-{dc.width_mm[1]:g} mm wide" if dc.type == "scratch" else \
            f", sigma {dc.radius_mm[0]:g}-{dc.radius_mm[1]:g} mm"
        print(f"| {dc.type}{extra} | {dc.depth_um[0]:g}-{dc.depth_um[1]:g} | {n} | {rate_cell(hm, n)} | {rate_cell(hz, n)} |")
    taught = model.card.metrics.get("trained_defects", {})
    said = "; ".join(f"{t} {v['depth_um'][0]:g}-{v['depth_um'][1]:g} µm deep, {v['size_mm'][0]:.2g}-{v['size_mm'][1]:.2g} mm"
                     for t, v in sorted(taught.items()) if t in ("dent", "bump", "scratch"))
    print("\nA defect counts as found when the score over its truth pixels (the tile score, or the filter's z "
          "brought to the camera) exceeds the threshold. Orange peel 0.08-0.2 µm at 0.8-2 mm, waviness 0-2 µm. "
          f"The shipped model's card records what it was taught (`metrics.trained_defects`: {said}).\n")


if __name__ == "__main__":
    main()
