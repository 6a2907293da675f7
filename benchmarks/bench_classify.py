"""Classifiers: ROC AUC against inline latency over feature families and model size (the
Pareto front), and onnxruntime against scikit-learn on the same models.

A labelled set (analytic mirrors with dents, bumps and scratches, 30 % good) is
synthesised and featurised in the run; a calibrated RBF-SVM (good against defective) is trained for each
(feature families, training tiles) pair on three quarters of the captures, exported to
ONNX and scored on the held-back quarter (tile ROC AUC, good against defective). Latency
is what the inline path pays per field for that model: the families' feature maps and
tile statistics on a ``--field`` x ``--field`` field (``bench_features.field``) plus
onnxruntime scoring its tiles; the baseline beside it, measured in the same run, is one
Gaussian filter of one slope map of that field.

Run: ``python benchmarks/bench_classify.py [--captures 48] [--field 1024] [--plots DIR]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import add_plot_option, figure, pareto, save, timed  # noqa: E402  (benchmarks/ is the script's folder)

sys.path.insert(0, str(Path(__file__).resolve().parent))

FAMILY_SETS = (("inclination",), ("curvature",), ("inclination", "curvature"), ("lbp", "glcm"),
               ("inclination", "curvature", "ar"), ("matched",), ("inclination", "curvature", "ar", "matched"),
               ("inclination", "curvature", "ar", "lbp", "glcm", "reflectance", "matched"))


def svm(n_features):
    from sklearn.calibration import CalibratedClassifierCV
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    return make_pipeline(StandardScaler(), CalibratedClassifierCV(
        SVC(kernel="rbf", class_weight="balanced", gamma=0.3 / n_features), ensemble=False, cv=3))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--captures", type=int, default=48)
    ap.add_argument("--field", type=int, default=1024, help="edge of the field the latency is measured on (px)")
    add_plot_option(ap)
    args = ap.parse_args(argv)
    from scipy.ndimage import gaussian_filter
    from sklearn.metrics import roc_auc_score

    import bench_features
    from defectkit.classifiers import load
    from defectkit.classifiers.model import export_model
    from defectkit.classifiers.training import _split, dataset_tiles
    from defectkit.features import FeatureSpec, feature_maps, tile_features
    from defectkit.synth.dataset import DefectChoice, Distribution, generate

    tmp = Path(tempfile.mkdtemp())
    dist = Distribution(width=128, height=96, materials=({"type": "mirror"},), good_fraction=0.3,
                        defects=(DefectChoice(type="dent"), DefectChoice(type="bump"),
                                 DefectChoice(type="scratch", radius_mm=(1.5, 4.0), depth_um=(1.0, 4.0))))
    t0 = time.perf_counter()
    generate(tmp / "ds", args.captures, seed=5, dist=dist, progress=False)
    t_gen = time.perf_counter() - t0
    dec, nf = bench_features.field(args.field, np.random.default_rng(0))
    t_base, _ = timed(lambda: gaussian_filter(nf.slopes[..., 0], 2.0), 3)

    rows, speed = [], []
    rng = np.random.default_rng(1)
    for fams in FAMILY_SETS:
        spec = FeatureSpec().model_copy(update={"families": fams})
        data = dataset_tiles(tmp / "ds", spec, progress=False)
        X, types, caps = data["X"], data["types"], data["capture"]
        # Good against defective: the homogeneity question the inline verdict asks.
        classes = ["good", "defect"]
        y = (types != "good").astype(int)
        held = _split(caps, seed=0)
        t_feat, tf = timed(lambda: tile_features(feature_maps(dec, nf, spec=spec), spec=spec), 2)
        idx_tr = np.flatnonzero(~held)
        sizes = sorted({min(n, len(idx_tr)) for n in (250, 1000, len(idx_tr))})
        for n in sizes:
            sub = np.sort(rng.choice(idx_tr, size=n, replace=False))
            model = svm(X.shape[1]).fit(X[sub], y[sub])
            nsv = int(model[-1].calibrated_classifiers_[0].estimator.n_support_.sum())
            auc = roc_auc_score(y[held] > 0, 1 - model.predict_proba(X[held])[:, 0])
            d = export_model(model, tmp / f"m{len(rows)}", kind="supervised", spec=spec, feature_names=data["names"],
                             threshold=0.5, threshold_rule="bench", classes=classes)
            onnx_model = load(d)
            t_onnx, s_onnx = timed(lambda: onnx_model.score(tf.X), 3)
            rows.append(dict(fams=fams, nfeat=X.shape[1], tiles=n, nsv=nsv, auc=auc, t_feat=t_feat, t_onnx=t_onnx))
            if len(fams) == len(FAMILY_SETS[-1]):
                t_skl, s_skl = timed(lambda: 1 - model.predict_proba(tf.X)[:, 0], 3)
                speed.append((n, nsv, t_skl, t_onnx, float(np.max(np.abs(s_skl - s_onnx)))))

    ntiles = tf.X.shape[0]
    print(f"# bench_classify: {args.captures} training captures (made in {t_gen:.0f} s), latency on a "
          f"{args.field} x {args.field} field ({ntiles} tiles of 16 px)\n")
    print(f"Baseline: one Gaussian filter (sigma 2 px) of one slope map of the field, {t_base * 1e3:.1f} ms.\n")
    print("| feature families | features | training tiles | support vectors | held-back tile ROC AUC "
          "| features (ms) | ONNX scoring (ms) | latency / baseline | on the Pareto front |")
    print("|---|---|---|---|---|---|---|---|---|")
    lat = [(r["t_feat"] + r["t_onnx"], 1 - r["auc"]) for r in rows]
    front = set(pareto(lat))
    for i, r in enumerate(rows):
        print(f"| {', '.join(r['fams'])} | {r['nfeat']} | {r['tiles']} | {r['nsv']} | {r['auc']:.3f} | "
              f"{r['t_feat'] * 1e3:.0f} | {r['t_onnx'] * 1e3:.1f} | {lat[i][0] / t_base:.0f} | "
              f"{'yes' if i in front else ''} |")
    print()
    print("| training tiles (all families) | support vectors | scikit-learn (ms) | onnxruntime (ms) | speed-up "
          "| max abs score diff |")
    print("|---|---|---|---|---|---|")
    for n, nsv, t_skl, t_onnx, diff in speed:
        print(f"| {n} | {nsv} | {t_skl * 1e3:.1f} | {t_onnx * 1e3:.1f} | {t_skl / t_onnx:.1f}x | {diff:.1e} |")
    print()
    best = max(rows, key=lambda r: r["auc"])
    cheap = min((rows[i] for i in front), key=lambda r: r["t_feat"] + r["t_onnx"])
    print("Reading the tables:")
    print(f"- The most accurate model ({', '.join(best['fams'])}; {best['tiles']} tiles) reaches AUC {best['auc']:.3f} "
          f"at {(best['t_feat'] + best['t_onnx']) * 1e3:.0f} ms per field; the cheapest model on the front "
          f"({', '.join(cheap['fams'])}) reaches {cheap['auc']:.3f} at {(cheap['t_feat'] + cheap['t_onnx']) * 1e3:.0f} ms. "
          "Feature extraction, not the SVM, dominates latency: choosing families moves the cost far more than "
          "model size does.")
    full_on_front = any(len(rows[i]["fams"]) == len(FAMILY_SETS[-1]) for i in front)
    if not full_on_front:
        print("- No model with all seven families is on the front for this set (mirrors with dents, bumps and "
              "scratches): more features cost latency here and, with a fixed kernel width, some accuracy too. "
              "The shipped model keeps all seven because its distribution also has rough and painted parts; "
              "`bench_needs.py` measures what a reduced spec saves.")
    sp = [s[2] / s[3] for s in speed]
    span = f"{min(sp):.1f}x" if f"{min(sp):.1f}" == f"{max(sp):.1f}" else f"{min(sp):.1f}-{max(sp):.1f}x"
    print(f"- onnxruntime scores the same models {span} faster than scikit-learn with the "
          f"same scores (max difference {max(s[4] for s in speed):.1e}); its cost grows with the support vectors.\n")

    fig, ax = figure(figsize=(6.5, 4.2))
    labels = {fs: i for i, fs in enumerate(FAMILY_SETS)}
    for r, (t, e) in zip(rows, lat):
        ax.scatter(t * 1e3, r["auc"], color=f"C{labels[r['fams']]}", s=12 + 40 * r["tiles"] / max(x["tiles"] for x in rows))
    for fs, i in labels.items():
        ax.scatter([], [], color=f"C{i}", label=" + ".join(fs) if len(fs) < len(FAMILY_SETS[-1]) else "all seven families")
    f = sorted(front, key=lambda i: lat[i][0])
    ax.step([lat[i][0] * 1e3 for i in f], [rows[i]["auc"] for i in f], "k--", lw=0.8, where="post", label="Pareto front")
    ax.set_xscale("log")
    ax.set_xlabel(f"inline latency per {args.field}² field: features + ONNX scoring (ms)")
    ax.set_ylabel("held-back tile ROC AUC")
    ax.set_title("classifiers: accuracy against latency (marker size: training tiles)", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    save(fig, args.plots, "classifiers-pareto.png", "classifiers: ROC AUC against latency, the Pareto front")


if __name__ == "__main__":
    main()
