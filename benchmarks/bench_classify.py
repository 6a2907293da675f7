"""Scoring every tile of a 1024 x 1024 field: onnxruntime against scikit-learn, and the
number of support vectors against accuracy (speed against error).

A small labelled set (analytic mirrors with dents and scratches) is synthesised and
featurised in the run; RBF-SVMs are trained on growing subsets and exported to ONNX; each
scores the 4096 tiles of a 1024 x 1024 field (``bench_features.field``).

Run: ``python benchmarks/bench_classify.py [--captures 48]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import timed  # noqa: E402  (benchmarks/ is the script's folder)

sys.path.insert(0, str(Path(__file__).resolve().parent))




def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--captures", type=int, default=48)
    args = ap.parse_args(argv)
    from sklearn.calibration import CalibratedClassifierCV
    from sklearn.metrics import roc_auc_score
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    import bench_features
    from defectkit.classifiers import load
    from defectkit.classifiers.model import export_model
    from defectkit.classifiers.training import _split, dataset_tiles, default_spec
    from defectkit.features import feature_maps, tile_features
    from defectkit.synth.dataset import DefectChoice, Distribution, generate

    spec = default_spec()
    tmp = Path(tempfile.mkdtemp())
    dist = Distribution(width=128, height=96, materials=({"type": "mirror"},), good_fraction=0.3,
                        defects=(DefectChoice(type="dent"), DefectChoice(type="scratch", radius_mm=(1.5, 4.0),
                                                                         depth_um=(1.0, 4.0))))
    t0 = time.perf_counter()
    generate(tmp / "ds", args.captures, seed=5, dist=dist, progress=False)
    data = dataset_tiles(tmp / "ds", spec, progress=False)
    prep = time.perf_counter() - t0
    X, types, caps = data["X"], data["types"], data["capture"]
    classes = ["good"] + sorted(set(types) - {"good"})
    y = np.array([classes.index(t) for t in types])
    held = _split(caps, seed=0)
    dec, nf = bench_features.field(1024, np.random.default_rng(0))
    tf = tile_features(feature_maps(dec, nf, spec=spec), spec=spec)
    Xf = tf.X
    print(f"# bench_classify: {Xf.shape[0]} tiles of a 1024 x 1024 field, {Xf.shape[1]} features "
          f"(training set: {args.captures} captures, {len(y)} tiles, made in {prep:.0f} s)\n")
    print("| training tiles | support vectors | held-back tile ROC AUC | scikit-learn (ms) | onnxruntime (ms) "
          "| speed-up | max abs score diff |")
    print("|---|---|---|---|---|---|---|")
    rng = np.random.default_rng(1)
    idx_tr = np.flatnonzero(~held)
    for n in (250, 500, 1000, len(idx_tr)):
        sub = np.sort(rng.choice(idx_tr, size=min(n, len(idx_tr)), replace=False))
        model = make_pipeline(StandardScaler(), CalibratedClassifierCV(SVC(kernel="rbf", class_weight="balanced",
                                                                           gamma=0.3 / X.shape[1]),
                                                                       ensemble=False, cv=3))
        model.fit(X[sub], y[sub])
        nsv = int(model[-1].calibrated_classifiers_[0].estimator.n_support_.sum())
        s_held = 1 - model.predict_proba(X[held])[:, 0]
        auc = roc_auc_score(y[held] > 0, s_held)
        d = export_model(model, tmp / f"m{n}", kind="supervised", spec=spec, feature_names=data["names"],
                         threshold=0.5, threshold_rule="bench", classes=classes)
        onnx_model = load(d)
        t_skl, s_skl = timed(lambda: 1 - model.predict_proba(Xf)[:, 0], 3)
        t_onnx, s_onnx = timed(lambda: onnx_model.score(Xf), 3)
        print(f"| {len(sub)} | {nsv} | {auc:.3f} | {t_skl * 1e3:.1f} | {t_onnx * 1e3:.1f} | "
              f"{t_skl / t_onnx:.1f}x | {np.max(np.abs(s_skl - s_onnx)):.1e} |")


if __name__ == "__main__":
    main()
