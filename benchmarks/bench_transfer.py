"""Judged across worlds: one factor held out of training per row, the gap to in-distribution.

For each row a model is trained (``defectkit.classifiers.train``, the default recipe) on
a distribution that leaves one factor out, then scored on two new sets: one from its own
training distribution (new seed: the in-distribution figure) and one from the held-out
factor (the transfer figure). The figure of merit is the gap between the two image ROC
AUCs. Beside each, the whitened matched filter on the same captures
(``features.matched_filter_z``), which learns nothing and so has no training world to
leave.

Rows (mirror material and three defect types, dents, bumps and scratches, throughout,
rendered by the exact tracer; paint, rough metal and Mitsuba as the other renderer need
seconds to minutes per capture and are not run here):

- scale band: trained at 0.1-0.3 mm per pixel, tested at 0.4-0.6;
- geometry: trained on planes and spheres, tested on cylinders;
- texture spectrum: trained on orange peel of 0.8-1.5 mm correlation, tested on 2.5-4 mm
  with waviness of 5-10 mm wavelength (trained on 10-30 mm).

Intervals: 95 % bootstrap over the parts for AUCs and their gap (paired within a set,
independent between the two sets); Clopper-Pearson for rates. Training and test sizes
are printed with every row.

Run: ``python benchmarks/bench_transfer.py [--train 120] [--test 200]`` (issue 15 asks for
at least 200 parts per row: each row's transfer set has 200, beside 200 in-distribution).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import rate_cell  # noqa: E402  (benchmarks/ is the script's folder)
from defectkit.classifiers.metrics import roc_auc as _auc

ROWS = {
    "scale band": ({"pixel_mm": (0.1, 0.3)}, {"pixel_mm": (0.4, 0.6)}),
    "geometry": ({"shapes": ("plane", "sphere")}, {"shapes": ("cylinder",)}),
    "texture spectrum": ({"orange_peel_mm": (0.8, 1.5)},
                         {"orange_peel_mm": (2.5, 4.0), "orange_peel_um": (0.1, 0.3),
                          "waviness_mm": (5.0, 10.0)}),
}


def _scores(folder, model):
    """Image scores (model, matched filter) and truths of every capture of a dataset."""
    import json

    from defectkit import read_capture
    from defectkit.classifiers.training import capture_maps, matched_image_score, part_score
    from defectkit.features import tile_features

    rows = [json.loads(x) for x in (Path(folder) / "manifest.jsonl").read_text().splitlines() if x.strip()]
    ms, bs, y = [], [], []
    for r in sorted(rows, key=lambda r: r["id"]):
        cap = read_capture(Path(folder) / r["path"])
        fm, _, _ = capture_maps(cap, model.spec)
        # The part's score at the card's reference tile count (+inf, a tile beyond the
        # fitted range, capped at 2: it ranks first): above the card's threshold when its
        # largest tile is above the threshold for its count (training.part_score).
        ms.append(part_score(model, tile_features(fm, spec=model.spec)).adjusted)
        bs.append(matched_image_score(fm, model.spec))
        y.append(0 if r["good"] else 1)
    return np.array(ms), np.array(bs), np.array(y)


def _ci(values):
    v = np.asarray(values)
    v = v[np.isfinite(v)]
    return np.percentile(v, 2.5), np.percentile(v, 97.5)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=int, default=120, help="training captures per row")
    ap.add_argument("--test", type=int, default=200, help="captures per test set (two per row)")
    ap.add_argument("--rows", default=",".join(ROWS), help="comma-separated row names")
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args(argv)
    from defectkit.classifiers import load
    from defectkit.classifiers.training import train
    from defectkit.synth.dataset import MaterialChoice, default_distribution, generate

    # Three defect types, so that every class is trained and held back even in a small
    # quick run (rarer types, pores at weight 0.5, go missing from a 48-capture set).
    kinds = {d.type: d for d in default_distribution().defects}
    base = default_distribution().model_copy(update={
        "materials": (MaterialChoice(type="mirror"),),
        "defects": tuple(kinds[k].model_copy(update={"weight": 1.0}) for k in ("dent", "bump", "scratch"))})
    tmp = Path(tempfile.mkdtemp())
    rng = np.random.default_rng(0)
    out = []
    t0 = time.perf_counter()
    try:
        for name in args.rows.split(","):
            tr_over, te_over = ROWS[name]
            d_train = base.model_copy(update=tr_over)
            d_out = base.model_copy(update=te_over)
            row = tmp / name.replace(" ", "_")
            generate(row / "train", args.train, seed=11, dist=d_train, workers=args.workers, progress=False)
            generate(row / "in", args.test, seed=12, dist=d_train, workers=args.workers, progress=False)
            generate(row / "out", args.test, seed=13, dist=d_out, workers=args.workers, progress=False)
            model = load(train(row / "train", row / "model", name=f"held out: {name}"))
            res = {"name": name, "threshold": model.card.threshold}
            for k in ("in", "out"):
                res[k] = _scores(row / k, model)
            out.append(res)
            shutil.rmtree(row / "train")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"# bench_transfer: {len(out)} held-out factors, mirror parts, {args.train} training captures and "
          f"2 x {args.test} test captures per row ({time.perf_counter() - t0:.0f} s in all)\n")
    print("| held out | in-distribution image AUC [95 % CI] | transfer image AUC [95 % CI] | gap [95 % CI] "
          "| transfer: false calls (n) [CI] | transfer: recall (n) [CI] | matched filter, in / transfer AUC |")
    print("|---|---|---|---|---|---|---|")
    for r in out:
        (mi, bi, yi), (mo, bo, yo) = r["in"], r["out"]
        boots = [(rng.integers(0, len(yi), len(yi)), rng.integers(0, len(yo), len(yo))) for _ in range(2000)]
        ai, ao = _auc(yi, mi), _auc(yo, mo)
        ci_i = _ci([_auc(yi[a], mi[a]) for a, _ in boots])
        ci_o = _ci([_auc(yo[b], mo[b]) for _, b in boots])
        ci_g = _ci([_auc(yi[a], mi[a]) - _auc(yo[b], mo[b]) for a, b in boots])
        good, bad = yo == 0, yo == 1
        fc, rc = int(np.sum(mo[good] > r["threshold"])), int(np.sum(mo[bad] > r["threshold"]))
        print(f"| {r['name']} | {ai:.3f} [{ci_i[0]:.3f}, {ci_i[1]:.3f}] | {ao:.3f} [{ci_o[0]:.3f}, {ci_o[1]:.3f}] "
              f"| {ai - ao:+.3f} [{ci_g[0]:+.3f}, {ci_g[1]:+.3f}] "
              f"| {rate_cell(fc, int(good.sum()))} | {rate_cell(rc, int(bad.sum()))} "
              f"| {_auc(yi, bi):.3f} / {_auc(yo, bo):.3f} |")
    print("\nIssue 15's bars: a gap of at most 0.02 for every held-out factor, and at least 200 parts per row.\n")


if __name__ == "__main__":
    main()
