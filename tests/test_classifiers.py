"""Classifiers: the scikit-learn contract, ONNX parity, training, teach-in and bad models."""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.testing import assert_allclose
from sklearn.utils.estimator_checks import parametrize_with_checks
from typer.testing import CliRunner

import defectkit
from defectkit.classifiers import EuclideanDistance, OneClassHomogeneity, RBFDistance, TrimmedDistance, load
from defectkit.cli import app
from defectkit.features import FEATURES_VERSION


@parametrize_with_checks([OneClassHomogeneity(), RBFDistance(), TrimmedDistance(), EuclideanDistance()])
def test_sklearn_contract(estimator, check):
    check(estimator)


@pytest.mark.parametrize("cls", [OneClassHomogeneity, RBFDistance, TrimmedDistance, EuclideanDistance])
def test_scores_rank_outliers_and_honour_false_call_rate(cls):
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(800, 6))
    est = cls(false_call_rate=0.05).fit(ref)
    good = est.decision_function(rng.normal(size=(2000, 6)))
    bad = est.decision_function(rng.normal(size=(200, 6)) + 4.0)
    assert np.median(bad) > np.percentile(good, 99)
    # On new good samples the false-call rate is near its target. Measured over seeds
    # 0-19: standard deviation 0.006-0.010 per estimator (binomial on 2000 samples and the
    # quantile of 800): atol 0.03 is 3x the largest, not 0.04 of a 0.05 target.
    assert_allclose(np.mean(good > est.threshold_), 0.05, rtol=0, atol=0.03)
    assert set(np.unique(est.predict(np.vstack([ref[:5], ref[:5] + 9])))) <= {0, 1}


_BIASED = pytest.mark.xfail(strict=True, reason="held-out K-fold thresholds of nearest-neighbour scores run high: "
                                                "measured false-call rate 0.040 +- 0.006 (seeds 0-19) for a 0.05 target")


@pytest.mark.parametrize("cls", [OneClassHomogeneity, pytest.param(RBFDistance, marks=_BIASED), TrimmedDistance,
                                 pytest.param(EuclideanDistance, marks=_BIASED)])
def test_false_call_rate_is_unbiased(cls):
    """Averaged over 10 seeds (spread of the mean about 0.003) the false-call rate on new
    good samples is the target within 0.01: a bias a single draw's 0.03 hides."""
    rates = []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        est = cls(false_call_rate=0.05).fit(rng.normal(size=(800, 6)))
        rates.append(np.mean(est.decision_function(rng.normal(size=(2000, 6))) > est.threshold_))
    assert_allclose(np.mean(rates), 0.05, rtol=0, atol=0.01)


def _tiny_dataset(tmp_path, n=24, seed=0, types=("dent",)):
    from defectkit.synth.dataset import DefectChoice, Distribution, generate

    dist = Distribution(width=96, height=72, materials=({"type": "mirror"},), good_fraction=0.4, max_defects=1,
                        defects=tuple(DefectChoice(type=t, radius_mm=(1.0, 1.8), depth_um=(4.0, 8.0),
                                                   width_mm=(0.4, 0.6)) for t in types),
                        orange_peel_um=(0.05, 0.15), waviness_um=(0.0, 0.5), field_mm=(30.0, 32.0))
    return generate(tmp_path / f"ds{seed}", n, seed=seed, dist=dist, workers=2, progress=False)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from defectkit.classifiers import training

    tmp = tmp_path_factory.mktemp("train")
    ds = _tiny_dataset(tmp, n=24, seed=1, types=("dent", "scratch"))
    model_dir = training.train(ds, tmp / "model", progress=False, matched_filter=True)
    return ds, model_dir, tmp


@pytest.mark.slow
def test_training_separates_dents_and_scratches(trained):
    from defectkit.classifiers import training

    ds, model_dir, tmp = trained
    card = json.loads((model_dir / "model.json").read_text())
    assert card["classes"][0] == "good" and {"dent", "scratch"} <= set(card["classes"])
    assert card["metrics"]["tile_roc_auc"] > 0.9
    # 24 captures hold too few good ones to resolve the threshold's rate: the card says so.
    n_good = card["metrics"]["threshold_good_captures"]
    assert 1 / (n_good + 1) > 0.01 and any(f"{n_good} good captures" in w for w in card["metrics"]["warnings"])
    test = _tiny_dataset(tmp, n=16, seed=7, types=("dent", "scratch"))
    res = training.evaluate(test, model_dir, tmp / "eval", progress=False)
    assert res["image_roc_auc"] > 0.85
    assert (tmp / "eval" / "roc_pr.png").stat().st_size > 1000
    # Every rate with its n and exact interval: in the card and in the evaluation.
    from defectkit.classifiers.metrics import clopper_pearson

    rates = card["metrics"]["rates_with_intervals"]
    assert {"tile_false_call", "tile_recall_dent", "tile_recall_scratch"} <= set(rates)
    for r in rates.values():
        assert r["n"] > 0 and r["rate"] == pytest.approx(r["k"] / r["n"], rel=1e-12, abs=0)
        assert r["ci95"] == pytest.approx(list(clopper_pearson(r["k"], r["n"])), rel=1e-12, abs=1e-15)
    assert res["n_good"] + res["n_defective"] == 16
    lo, hi = res["false_alarm_rate_ci"]
    assert lo <= res["false_alarm_rate"] <= hi and hi > 0
    assert set(res["false_alarms_per_material"]) == {"mirror"}
    print("per-class recall:", card["metrics"]["recall_per_type"], card["metrics"]["class_accuracy_per_type"])
    acc = card["metrics"]["class_accuracy_per_type"]
    assert min(acc.values()) > 0.5          # dents and scratches are told apart


def _svm_alone(model_dir):
    """The model with the matched filter's rule taken off its card: the SVM's score alone."""
    m = load(model_dir)
    object.__setattr__(m, "card", m.card.model_copy(update={"matched_threshold": None}))
    return m


@pytest.mark.slow
def test_the_matched_filter_stands_beside_the_svm(trained):
    from defectkit.classifiers import load

    ds, model_dir, tmp = trained
    m = load(model_dir)
    zt, thr = m.card.matched_threshold, m.card.threshold
    assert zt is not None and zt > 0 and "half" in m.card.matched_threshold_rule and "half" in m.card.threshold_rule
    rng = np.random.default_rng(0)
    lo, hi = (np.asarray(r) for r in m.card.feature_range)
    X = lo + (hi - lo) * rng.uniform(0.2, 0.8, size=(64, len(lo)))
    col = m.card.feature_names.index("matched_max")
    X[:32, col] = zt * rng.uniform(0.1, 0.9, 32)                 # below the filter's threshold
    X[32:, col] = zt * rng.uniform(1.1, 3.0, 32)                 # above it
    s, s0 = m.score(X), _svm_alone(model_dir).score(X)
    assert_allclose(s, np.maximum(s0, thr * X[:, col] / zt), rtol=1e-12, atol=1e-12)
    assert np.all(s[32:] > thr)                                   # the filter calls them whatever the SVM says
    assert_allclose(s[:32][s0[:32] > thr * X[:32, col] / zt], s0[:32][s0[:32] > thr * X[:32, col] / zt],
                    rtol=0, atol=0)


@pytest.mark.slow
def test_onnx_agrees_with_scikit_learn(trained):
    from defectkit.classifiers import training
    from defectkit.features import FeatureSpec

    ds, model_dir, tmp = trained
    model = load(model_dir)
    data = training.dataset_tiles(ds, FeatureSpec.model_validate(model.card.feature_spec), progress=False)
    X = data["X"]
    s_onnx = _svm_alone(model_dir).score(X)          # the ONNX graph's own score, without the filter's rule
    # Rebuild the scikit-learn side: the same training run, deterministic.
    m2 = training.train(ds, tmp / "model2", progress=False, matched_filter=True)
    assert json.loads((m2 / "model.json").read_text())["onnx_sha256"] == model.card.onnx_sha256
    # Parity against scikit-learn on the exported pipeline itself.
    est = _refit_pipeline(ds, model.card)
    s_skl = 1.0 - est.predict_proba(X)[:, 0]
    assert np.max(np.abs(s_onnx - s_skl)) <= 1e-4
    away = np.abs(s_skl - model.card.threshold) > 1e-3
    assert np.array_equal((s_onnx > model.card.threshold)[away], (s_skl > model.card.threshold)[away])


def _refit_pipeline(ds, card):
    """The exact scikit-learn pipeline ``train`` exports (same data, split and parameters)."""
    from sklearn.calibration import CalibratedClassifierCV
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    from defectkit.classifiers import training
    from defectkit.features import FeatureSpec

    data = training.dataset_tiles(ds, FeatureSpec.model_validate(card.feature_spec), progress=False)
    classes = list(card.classes)
    y = np.array([classes.index(t) for t in data["types"]])
    held = training._split(data["capture"], seed=0)
    g = card.metrics["gamma"]
    svc = SVC(kernel="rbf", class_weight="balanced", C=card.metrics["C"], gamma=g if g == "scale" else float(g))
    est = make_pipeline(StandardScaler(), CalibratedClassifierCV(svc, ensemble=False, cv=3))
    return est.fit(data["X"][~held], y[~held])


@pytest.mark.slow
def test_teach_in_on_good_parts(tmp_path):
    from defectkit.synth import Scene, render

    folders = []
    for i in range(4):
        sc = Scene.model_validate({"camera": {"width": 96, "height": 72}, "seed": i,
                                   "textures": [{"type": "orange_peel", "amplitude_um": 0.1, "scale_mm": 1.0,
                                                 "seed": i}]})
        f = tmp_path / f"good{i}"
        defectkit.write_capture(f, render(sc).capture)
        folders.append(str(f))
    res = CliRunner().invoke(app, ["teach", *folders, "--out", str(tmp_path / "t"), "--false-call-rate", "0.05"])
    assert res.exit_code == 0, res.output
    # Four parts cannot resolve 5 % per part: the command says how many it would take.
    assert "resolve a part-level false-call rate of 0.2" in res.stderr and "at least 19 good parts" in res.stderr
    model = load(tmp_path / "t")
    assert model.card.metrics["resolvable_false_call_rate"] == pytest.approx(0.2, rel=1e-12, abs=0)
    assert model.card.kind == "one_class"
    dent = Scene.model_validate({"camera": {"width": 96, "height": 72}, "seed": 9,
                                 "textures": [{"type": "orange_peel", "amplitude_um": 0.1, "scale_mm": 1.0, "seed": 9}],
                                 "defects": [{"type": "dent", "center_mm": [2.0, 1.0], "radius_mm": 1.2,
                                              "depth_um": 6.0}]})
    from defectkit.classifiers.training import capture_tiles

    tf, _, _ = capture_tiles(render(dent).capture, model.spec)
    s = model.score(tf.X)
    assert s.max() > model.card.threshold


# ---------------------------------------------------------------- bad models

def _write_fake_model(tmp_path):
    """A real, small one-class model exported through teach's code path (robust scaler, SVM)."""
    from sklearn.pipeline import make_pipeline
    from sklearn.svm import OneClassSVM

    from defectkit.classifiers.model import export_model
    from defectkit.features import FeatureSpec, RobustZScaler

    rng = np.random.default_rng(0)
    X = rng.normal(size=(100, 4)).astype(np.float32)
    pipe = make_pipeline(RobustZScaler(), OneClassSVM(gamma="scale")).fit(X)
    spec = FeatureSpec()
    d = export_model(pipe, tmp_path / "m", kind="one_class", spec=spec, feature_names=["a", "b", "c", "d"],
                     threshold=0.0, threshold_rule="test")
    return d, pipe, X


def test_one_class_onnx_parity(tmp_path):
    d, pipe, X = _write_fake_model(tmp_path)
    m = load(d)
    assert_allclose(m.score(X), -pipe.decision_function(X), rtol=0, atol=1e-4)


def test_one_class_pipeline_is_the_homogeneity_estimator():
    """teach exports ``make_pipeline(RobustZScaler(), OneClassSVM)``: the same scores as the
    OneClassHomogeneity it cross-fits with, which scales through the same RobustZScaler."""
    from sklearn.pipeline import make_pipeline
    from sklearn.svm import OneClassSVM

    from defectkit.features import RobustZScaler

    X = np.random.default_rng(1).normal(size=(120, 5)) * [1.0, 3.0, 0.1, 10.0, 1.0]
    X[:, 4] = 2.0                                   # constant on the references: scale 1
    est = OneClassHomogeneity(false_call_rate=0.05).fit(X)
    pipe = make_pipeline(RobustZScaler(), OneClassSVM(kernel="rbf", nu=est.nu, gamma=est.gamma)).fit(X)
    assert_allclose(est.decision_function(X), -pipe.decision_function(X), rtol=0, atol=1e-12)
    assert_allclose(pipe[0].scale_[4], 1.0, rtol=0, atol=0)


def test_shipped_model_records_the_one_default_spec():
    """``FeatureSpec()`` is the default of training, teach-in and the shipped model alike."""
    from defectkit.classifiers import default_model_dir
    from defectkit.features import FeatureSpec

    m = load(default_model_dir())
    assert m.spec == FeatureSpec()
    assert m.card.feature_spec_sha256 == FeatureSpec().fingerprint()
    assert (FeatureSpec().tile_px, FeatureSpec().scales_mm, FeatureSpec().highpass_mm) == (16, (0.0, 0.5, 1.2), 1.5)


def test_model_without_card_is_refused(tmp_path):
    d, _, _ = _write_fake_model(tmp_path)
    (d / "model.json").unlink()
    with pytest.raises(defectkit.InputError, match="missing: a model needs its card"):
        load(d)


def test_card_with_foreign_feature_spec_is_refused(tmp_path):
    d, _, _ = _write_fake_model(tmp_path)
    card = json.loads((d / "model.json").read_text())
    card["features_version"] = 99
    (d / "model.json").write_text(json.dumps(card))
    with pytest.raises(defectkit.InputError, match="features_version"):
        load(d)
    card["features_version"] = FEATURES_VERSION
    card["feature_spec"]["wavelet_levels"] = 3
    (d / "model.json").write_text(json.dumps(card))
    with pytest.raises(defectkit.InputError, match="feature_spec"):
        load(d)


@pytest.mark.parametrize("damage", ["edit", "truncate"])
def test_edited_or_truncated_onnx_is_refused(tmp_path, damage):
    d, _, _ = _write_fake_model(tmp_path)
    data = bytearray((d / "model.onnx").read_bytes())
    if damage == "edit":
        data[len(data) // 2] ^= 0xFF
    else:
        data = data[: len(data) // 2]
    (d / "model.onnx").write_bytes(bytes(data))
    with pytest.raises(defectkit.InputError, match="sha256 differs"):
        load(d)


def test_evaluate_cli_refuses_bad_model_with_one_line(tmp_path):
    d, _, _ = _write_fake_model(tmp_path)
    (d / "model.json").write_text("{broken")
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "manifest.jsonl").write_text('{"id": 0, "path": "x", "good": true}\n')
    res = CliRunner().invoke(app, ["evaluate", str(tmp_path / "ds"), "--model", str(d)])
    assert res.exit_code == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "model.json" in res.stderr


def test_the_matched_threshold_is_a_fitted_gumbel_quantile():
    """Each good part's largest z follows the Gumbel law of maxima: the fitted 0.99 quantile
    from 94 parts (the shipped model's count) lands near the law's own, where the empirical
    quantile of 94 at a rate below 1/94 is the largest part's, and one outlying part moves
    the fit a little and the empirical quantile all the way."""
    from scipy.stats import gumbel_r

    from defectkit.classifiers.training import _extreme_value_threshold

    true = gumbel_r.ppf(0.99, 3.6, 0.49)                      # 5.85
    fitted = []
    for seed in range(20):
        x = gumbel_r.rvs(3.6, 0.49, size=94, random_state=seed)
        t, how = _extreme_value_threshold(x, 0.01)
        fitted.append(t)
        assert "Gumbel" in how
    assert_allclose(np.mean(fitted), true, rtol=0.02, atol=0)
    assert_allclose(np.std(fitted), 0.0, rtol=0, atol=0.35)
    x = gumbel_r.rvs(3.6, 0.49, size=94, random_state=0)
    x[0] = 8.55                                               # the border artefact of version 3
    t, _ = _extreme_value_threshold(x, 0.01)
    assert 5.5 < t < 6.6 and np.quantile(x, 0.99, method="higher") == 8.55
    # Under 20 parts there is too little to fit: the empirical quantile, said so.
    t, how = _extreme_value_threshold(x[:10], 0.01)
    assert t == np.max(x[:10]) and how == "the empirical quantile"


def _parts_of_iid_tiles(n_tiles, loc, scale, rng):
    """Each part's largest tile score, its tiles' logits iid Gumbel(loc, scale): the
    largest of n is then Gumbel(loc + scale log n, scale) exactly."""
    from scipy.special import expit

    return np.array([expit(rng.gumbel(loc, scale, size=int(k)).max()) for k in n_tiles])


def test_the_threshold_grows_with_the_tile_count_as_the_largest_of_n_does():
    """Parts of 6-48 iid tiles (a training set's spread): the fitted slope is the tiles'
    Gumbel scale, and at 130 tiles (bench_transfer's coarse parts) the moved threshold
    false-calls at the stated rate, where the one at the reference count calls far more."""
    from defectkit.classifiers.model import threshold_at
    from defectkit.classifiers.training import threshold_count_law

    rng = np.random.default_rng(3)
    loc, scale, rate = -4.0, 0.6, 0.02
    n = rng.integers(6, 49, size=400)
    worst = _parts_of_iid_tiles(n, loc, scale, rng)
    n_ref, n_min, slope, words = threshold_count_law(worst, n)
    assert n_ref == np.median(n) and n_min == n.min() and "Gumbel" in words
    assert_allclose(slope, scale, rtol=0.15, atol=0)
    # The law's own quantile at the reference count (train takes the empirical quantile of
    # the parts' maxima moved there), then moved to 130 tiles.
    from scipy.stats import gumbel_r

    thr = 1 / (1 + np.exp(-gumbel_r.ppf(1 - rate, loc + scale * np.log(n_ref), scale)))
    big = _parts_of_iid_tiles(np.full(3000, 130), loc, scale, rng)
    moved = threshold_at(thr, (n_ref, n_min, slope), 130)
    assert moved > thr
    assert_allclose(np.mean(big > moved), rate, rtol=0.5, atol=0.005)
    assert np.mean(big > thr) > 4 * rate
    # Below the least count fitted the threshold stays at its value there.
    assert threshold_at(thr, (n_ref, n_min, slope), 1) == threshold_at(thr, (n_ref, n_min, slope), n_min)


def test_no_count_law_without_a_spread_of_tile_counts():
    from defectkit.classifiers.training import threshold_count_law

    rng = np.random.default_rng(4)
    n = rng.integers(30, 40, size=200)            # one station: counts within 1.3x
    _, _, slope, words = threshold_count_law(_parts_of_iid_tiles(n, -4.0, 0.6, rng), n)
    assert slope == 0.0 and "no growth" in words
    _, _, slope, _ = threshold_count_law(_parts_of_iid_tiles(n[:10], -4.0, 0.6, rng), n[:10] * np.tile([1, 4], 5))
    assert slope == 0.0                             # 10 parts: too few to fit


def test_card_threshold_at_and_count_adjusted_agree(tmp_path):
    """A part is called exactly when its count-adjusted score exceeds the card's threshold;
    cards without a law judge every count alike; a law on a one-class card is refused."""
    from defectkit.classifiers import default_model_dir
    from defectkit.classifiers.model import ModelCard

    card = load(default_model_dir()).card.model_copy(
        update={"threshold_tiles": 20.0, "threshold_min_tiles": 6, "threshold_log_slope": 0.5})
    rng = np.random.default_rng(5)
    s, n = rng.uniform(0.01, 0.999, 500), rng.integers(1, 300, 500)
    called = np.array([a > card.threshold_at(k) for a, k in zip(s, n)])
    adjusted = card.count_adjusted(s, n)
    away = np.abs(adjusted - card.threshold) > 1e-9
    assert np.array_equal(called[away], (adjusted > card.threshold)[away]) and away.mean() > 0.99
    assert card.threshold_at(20) == pytest.approx(card.threshold, rel=1e-12, abs=0)
    t = card.threshold
    assert_allclose(np.log(card.threshold_at(200) / (1 - card.threshold_at(200))) - np.log(t / (1 - t)),
                    0.5 * np.log(10), rtol=1e-9, atol=1e-12)
    assert card.count_adjusted(np.inf, 500) == np.inf
    flat = card.model_copy(update={"threshold_log_slope": 0.0})
    assert flat.threshold_at(500) == flat.threshold and flat.count_adjusted(0.7, 500) == 0.7
    # A law on a card whose score is not a probability (a teach-in model) is refused at load.
    d = tmp_path / "m"
    import shutil

    shutil.copytree(default_model_dir(), d)
    raw = json.loads((d / "model.json").read_text())
    raw.update(score_rule="negate", kind="one_class", threshold_log_slope=0.5, threshold_tiles=20.0)
    (d / "model.json").write_text(json.dumps(raw))
    with pytest.raises(defectkit.InputError, match="threshold_log_slope"):
        load(d)
    # ... and on a card with the matched filter's rule, whose mapped z would not move with it.
    raw.update(score_rule="one_minus_first_probability", kind="supervised", matched_threshold=5.0)
    (d / "model.json").write_text(json.dumps(raw))
    with pytest.raises(defectkit.InputError, match="threshold_log_slope"):
        load(d)
    # Arrays in, arrays out, on either kind of card.
    assert card.threshold_at(np.array([6, 24])).shape == (2,) and flat.threshold_at(np.array([6, 24])).shape == (2,)
    assert ModelCard.model_validate(json.loads((default_model_dir() / "model.json").read_text())).threshold_tiles > 0


def test_the_count_law_is_not_bent_by_low_outliers_and_its_threshold_holds_at_every_count():
    """Six parts at the probability's floor or below (1e-7, 1e-5) leave the slope where the
    clean parts put it (the lower fifth is censored); the threshold train takes (the
    quantile of the maxima moved to the reference count) false-calls fresh parts of 8 and
    of 150 tiles at the stated rate alike."""
    from defectkit.classifiers.model import threshold_at
    from defectkit.classifiers.training import counted_threshold, threshold_count_law

    rng = np.random.default_rng(7)
    loc, scale, rate = -4.0, 0.6, 0.05
    n = np.exp(rng.uniform(np.log(4), np.log(165), size=400)).astype(int)
    worst = _parts_of_iid_tiles(n, loc, scale, rng)
    _, _, clean, _ = threshold_count_law(worst, n)
    bad = worst.copy()
    bad[:3], bad[3:6] = 1e-7, 1e-5
    _, _, bent, _ = threshold_count_law(bad, n)
    assert_allclose([clean, bent], scale, rtol=0.15, atol=0)
    assert_allclose(bent, clean, rtol=0.05, atol=0)
    thr, law, _ = counted_threshold(worst, n, rate)
    for k in (8, 150):
        fresh = _parts_of_iid_tiles(np.full(2000, k), loc, scale, rng)
        assert_allclose(np.mean(fresh > threshold_at(thr, law, k)), rate, rtol=0.4, atol=0.005)
