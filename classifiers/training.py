"""Offline training, teach-in and evaluation of homogeneity classifiers.

Training data are synthesised captures (``defectkit synth``): each is decoded, its
normals computed, its tile features extracted with a recorded ``FeatureSpec``, and each
tile labelled from the truth mask: ``good`` when neither it nor its neighbours touch a
defect, the defect's type when enough of its pixels lie on one, and left out otherwise
(a tile that grazes a defect is neither, and would only teach noise).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
import warnings
from pathlib import Path

import numpy as np
from scipy.ndimage import binary_dilation
from sklearn.base import clone
from sklearn.calibration import CalibratedClassifierCV
from sklearn.metrics import average_precision_score, precision_recall_curve, roc_auc_score, roc_curve
from sklearn.model_selection import GridSearchCV, GroupKFold
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.svm import SVC, OneClassSVM
from defectkit import checks
from defectkit._errors import CannotJudge, InputError
from defectkit._progress import progress as _progress
from defectkit.decoding import decode
from defectkit.features import (FeatureSpec, RobustZScaler, feature_maps, localised_score_map, matched_filter_z,
                                 tile_features)
from defectkit.features._extraction import REFERENCE_VALID_FRACTION
from defectkit.checks import part_core, part_mask, prior_footprint_mm
from defectkit.geometry import INLINE_BLOCK_MM, normals_from_decoded
from defectkit.io import read_capture

from .homogeneity import OneClassHomogeneity
from .metrics import bootstrap_auc, clopper_pearson
from .model import export_model, load, threshold_at

__all__ = ["capture_maps", "capture_tiles", "matched_image_score", "dataset_tiles", "train", "teach", "evaluate", "tile_labels",
           "part_score", "PartScore", "threshold_count_law", "counted_threshold"]



def tile_labels(truth, tf, *, min_pixels: int = 3, min_fraction: float = 0.02):
    """Per tile: label (-1 ignore, 0 good, k >= 1 the defect index) and the defect type.

    Counts are of camera pixels (the truth mask's), per tile of ``tf.index``; a tile is a
    defect's when at least ``min_pixels`` and ``min_fraction`` of a full tile's camera
    pixels are that defect's, and is ignored when it touches a defective tile otherwise.
    """
    ny, nx = tf.grid
    n_t = ny * nx
    m = np.asarray(truth.defect_mask)
    n_def = len(truth.defects)
    # One bincount of (tile, defect id) pairs: every tile's count of every defect's pixels.
    pair = np.bincount(tf.index.ravel() * (n_def + 1) + np.clip(m.ravel(), 0, n_def),
                       minlength=n_t * (n_def + 1)).reshape(n_t, n_def + 1)
    counts = pair[:, 1:]
    any_def = (counts.sum(axis=1) > 0).reshape(ny, nx)
    near = binary_dilation(any_def, structure=np.ones((3, 3), bool)).ravel()
    label = np.where(near, -1, 0)
    types = np.array(["good"] * (ny * nx), dtype=object)
    if n_def:
        best = counts.argmax(axis=1)
        bc = counts.max(axis=1)
        strong = bc >= max(min_pixels, min_fraction * tf.tile_area_px)
        label = np.where(strong, best + 1, label)
        for i in np.flatnonzero(strong):
            types[i] = truth.defects[best[i]]["type"]
        types[label == -1] = "ignore"
    return label, types


def capture_maps(capture, spec, *, checked: bool = False):
    """Decode, normals and feature maps of one capture: ``(FeatureMaps, decoded, normals)``.

    Normals are refined as inline inspection refines them (``INLINE_BLOCK_MM``) and the
    maps leave out the part's rim as inspection does (``checks.part_core`` of the
    automatic part mask), so a model sees at training time the features it will score.

    ``checked``: run inspection's checks on the way (camera, exposure and motion, the
    decode's signal, focus and period agreement, the screen region, the normals against
    the stated geometry) and raise ``CannotJudge`` where ``inspect`` would refuse the
    capture; the model's scale range is the one check left out (teach-in sets it).
    """
    if checked:
        checks.check_camera(capture)
        checks.check_frames(capture, capture.part_mask)
    dec = decode(capture)
    part, _ = part_mask(dec, capture.part_mask)
    if checked:
        checks.check_screen_region(capture, dec, capture.part_mask)
        checks.check_decoded(dec, part)
    nf = normals_from_decoded(capture, dec, coarse_block_mm=INLINE_BLOCK_MM)
    if checked:
        checks.check_normals(nf)
    core = dataclasses.replace(nf, valid=nf.valid & part_core(part))
    return feature_maps(dec, core, spec=spec), dec, nf


def capture_tiles(capture, spec, *, checked: bool = False):
    """Decode, normals and tile features of one capture: ``(TileFeatures, decoded, normals)``
    (``capture_maps``, then ``features.tile_features``)."""
    fm, dec, nf = capture_maps(capture, spec, checked=checked)
    return tile_features(fm, spec=spec), dec, nf


@dataclasses.dataclass(frozen=True)
class PartScore:
    """One capture's tile scores and its part-level score, as a model's card judges them.

    Attributes
    ----------
    tiles : (n_tiles,) array
        Each tile's score; -inf on the tiles the card does not judge (valid fraction under
        ``min_valid_fraction``), +inf beyond the model's fitted range.
    top : float
        The largest tile score, capped at 2 (+inf ranks first; ROC code takes finite scores).
    n_tiles : int
        The judged tiles.
    threshold : float
        The card's threshold for a part of ``n_tiles`` tiles (``ModelCard.threshold_at``).
    adjusted : float
        ``top`` moved to the card's reference tile count (``ModelCard.count_adjusted``): it
        exceeds the card's ``threshold`` when ``top`` exceeds ``threshold`` (up to rounding
        at the threshold itself); the scale on which parts of different tile counts rank.
    """

    tiles: np.ndarray
    top: float
    n_tiles: int
    threshold: float
    adjusted: float

    @property
    def called(self) -> bool:
        return self.top > self.threshold


def part_score(model, tf) -> PartScore:
    """Score one capture's tile features (``TileFeatures``) with ``model`` as evaluation
    judges a part: the tiles at least ``min_valid_fraction`` valid, the count the card's
    law was fitted on (``inspect`` also judges the part's rim tiles on their part pixels,
    and counts the same way for its threshold)."""
    card = model.card
    judged = tf.valid_fraction >= card.min_valid_fraction
    s = np.where(judged, model.score(tf.X), -np.inf)
    n = int(judged.sum())
    top = min(float(np.max(s)), 2.0) if s.size else float("-inf")
    return PartScore(tiles=s, top=top, n_tiles=n, threshold=card.threshold_at(n),
                     adjusted=float(card.count_adjusted(top, n)))


def matched_image_score(fmaps, spec) -> float:
    """The textbook baseline's image score: the largest whitened matched-filter z-score on
    the part (``features.matched_filter_z`` on the base curvature; the ``matched`` map
    itself where the spec computes it). NaN on camera-pixel maps (``grid_mm=None``), whose
    pixel size the maps do not carry; 0 where the filter reads nothing."""
    z = fmaps.raw.get("matched")
    if z is None:
        if spec.grid_mm is None:
            return float("nan")
        z = matched_filter_z(fmaps.raw[f"curv_s{spec.scales_mm[0]:g}"], fmaps.mask, grid_mm=spec.grid_mm,
                             sigmas_mm=spec.matched_sigmas_mm)
    return float(np.nanmax(z)) if np.isfinite(z).any() else 0.0


def _manifest(dataset):
    d = Path(dataset)
    man = d / "manifest.jsonl"
    if not man.is_file():
        raise InputError(str(man), "", "missing: a dataset is a folder written by 'defectkit synth'")
    rows = [json.loads(x) for x in man.read_text(encoding="utf-8").splitlines() if x.strip()]
    if not rows:
        raise InputError(str(man), "", "lists no capture")
    return d, rows, hashlib.sha256(man.read_bytes()).hexdigest()


def dataset_tiles(dataset, spec, *, progress=None):
    """Tile features and labels of every capture of a dataset.

    Returns a dict with ``X`` (n, f), ``types`` (n,) object, ``capture`` (n,) ids, ``valid``
    (n,) valid fractions, ``names``, the manifest rows and its sha256.
    """
    d, rows, sha = _manifest(dataset)
    Xs, types, cap_ids, vf, footprints = [], [], [], [], []
    names = None
    for r in _progress(rows, desc="features", unit="capture", enable=progress):
        cap = read_capture(d / r["path"])
        if cap.truth is None:
            raise InputError(str(d / r["path"]), "truth.npz", "missing: training needs labelled captures")
        try:
            tf, _, nf = capture_tiles(cap, spec)
        except InputError:
            continue          # a capture with no valid pixel teaches nothing
        footprints.append(prior_footprint_mm(cap))
        label, ty = tile_labels(cap.truth, tf)
        keep = (label >= 0) & (tf.valid_fraction >= REFERENCE_VALID_FRACTION)
        Xs.append(tf.X[keep])
        types.append(ty[keep])
        cap_ids.append(np.full(int(keep.sum()), r["id"]))
        vf.append(tf.valid_fraction[keep])
        names = tf.names
    if names is None:
        raise InputError(str(d), "", "no capture gave features")
    return {"X": np.concatenate(Xs), "types": np.concatenate(types), "capture": np.concatenate(cap_ids),
            "valid": np.concatenate(vf), "names": names, "rows": rows, "sha256": sha,
            "pixel_mm": (float(np.nanmin(footprints)), float(np.nanmax(footprints)))}


def defect_size_mm(d) -> float:
    """A defect's size as the card and the evaluation state it (mm): a scratch's length, a
    sag's length, else its radius or sigma."""
    if d["type"] == "scratch":
        return float(np.hypot(d["end_mm"][0] - d["start_mm"][0], d["end_mm"][1] - d["start_mm"][1]))
    return float(d.get("radius_mm", d.get("length_mm", 0.0)))


def trained_defects(rows) -> dict:
    """Per defect type of a dataset's manifest: how many, and their size (mm) and depth
    (µm) ranges, the range a model trained on them was taught (recorded in its card)."""
    out = {}
    for r in rows:
        for d in (r.get("scene") or {}).get("defects", ()):
            e = out.setdefault(d["type"], {"n": 0, "size_mm": [np.inf, -np.inf], "depth_um": [np.inf, -np.inf]})
            size, depth = defect_size_mm(d), float(d.get("depth_um", d.get("height_um", 0.0)))
            e["n"] += 1
            e["size_mm"] = [min(e["size_mm"][0], size), max(e["size_mm"][1], size)]
            e["depth_um"] = [min(e["depth_um"][0], depth), max(e["depth_um"][1], depth)]
    return {k: {"n": v["n"], "size_mm": [round(x, 4) for x in v["size_mm"]],
                "depth_um": [round(x, 4) for x in v["depth_um"]]} for k, v in sorted(out.items())}


def _rate(k: int, n: int) -> dict:
    lo, hi = clopper_pearson(k, n)
    return {"rate": k / n if n else None, "k": int(k), "n": int(n), "ci95": [lo, hi]}


def _split(ids, frac=0.25, seed=0):
    u = np.unique(ids)
    rng = np.random.default_rng(seed)
    held = set(rng.choice(u, size=max(1, int(round(frac * len(u)))), replace=False).tolist())
    return np.array([i in held for i in ids])


def _worst_per_part(scores, is_good, caps, good_caps) -> np.ndarray:
    """Each good capture's largest good-tile score (the score that calls the part)."""
    return np.array([scores[(caps == c) & is_good].max() for c in good_caps if np.any((caps == c) & is_good)])


def _threshold_for(scores, is_good, caps, good_caps, false_call_rate):
    """Threshold for a part-level false-call rate: a good part is called when any of its
    tiles is, so the rate is set on each held-back good capture's largest tile score (a
    tile-level rate would be multiplied by the number of tiles per part)."""
    per_part = _worst_per_part(scores, is_good, caps, good_caps)
    if not per_part.size:
        return 0.5
    return float(np.quantile(per_part, 1 - false_call_rate, method="higher"))


def _extreme_value_threshold(per_part, false_call_rate: float, min_parts: int = 20):
    """The upper ``1 - false_call_rate`` quantile of each good part's largest score from a
    Gumbel law fitted to them (maximum likelihood), and the rule's words.

    A part's largest z-score over many nearly independent pixels follows the Gumbel law
    of maxima; its fitted quantile rests on every part, where the empirical quantile of N
    parts at a rate below 1 / N is their largest, one part's (on the shipped model's 94
    good training parts: 8.55, a border artefact, against a fitted 5.9 that no part of
    133 held out exceeded). Fewer than ``min_parts`` parts: the empirical quantile.
    """
    per_part = np.asarray(per_part, dtype=np.float64)
    if per_part.size < min_parts:
        return float(np.quantile(per_part, 1 - false_call_rate, method="higher")), "the empirical quantile"
    from scipy.stats import gumbel_r

    loc, scale = gumbel_r.fit(per_part)
    return (float(gumbel_r.ppf(1 - false_call_rate, loc, scale)),
            f"the quantile of a Gumbel law fitted to them (location {loc:.3g}, scale {scale:.3g})")


#: Least spread of good parts' tile counts (largest over smallest) from which the threshold's
#: growth with the count is fitted: over a narrower range the slope is noise.
COUNT_LAW_MIN_SPREAD = 2.0


def _tiles_per_part(caps, good_caps) -> np.ndarray:
    """Each good capture's number of judged tiles, in ``_worst_per_part``'s order."""
    return np.array([int(np.sum(caps == c)) for c in good_caps if np.any(caps == c)])


def _logit(p):
    p = np.clip(np.asarray(p, dtype=np.float64), 1e-9, 1 - 1e-9)
    return np.log(p) - np.log1p(-p)


def threshold_count_law(per_part, n_tiles):
    """How a part-level threshold on ``1 - P(good)`` grows with the part's tile count.

    A part is called when its largest tile score exceeds the threshold, and the largest of
    n scores grows with n: a threshold set on parts of 4-35 tiles false-calls good parts
    of 80-190 more often than on its own (bench_transfer's scale band). The slope does not
    depend on the rate: a Gumbel law's quantiles all move with its location. For scores
    with an exponential upper tail the largest of n follows a Gumbel law whose location
    grows with log n. Here the good parts' largest scores (as logits) are fitted, by
    maximum likelihood, to a Gumbel law of location ``a + c log(n / n_ref)`` and scale
    ``beta``, with ``0 <= c <= beta``: ``c = beta`` is the growth of the largest of n
    independent tiles with an exponential tail (correlated neighbours shift the location,
    not the slope), a lighter tail grows slower, and a steeper growth would be a
    difference between the parts of different sizes (other stations), which a law of the
    count should not extrapolate.

    Parameters
    ----------
    per_part : (n_parts,) array
        Each good part's largest out-of-fold tile score, in [0, 1].
    n_tiles : (n_parts,) int array
        Each part's number of judged tiles.

    Returns
    -------
    n_ref : float
        The median tile count: the card's ``threshold`` holds there.
    n_min : int
        The least tile count fitted; below it the threshold stays at its value there.
    slope : float
        ``c``: the threshold's logit grows by ``slope * log(n / n_ref)``; 0 where the
        counts span less than ``COUNT_LAW_MIN_SPREAD`` (nothing to fit a slope on).
    words : str
        The rule, for the card.
    """
    from scipy.optimize import minimize
    from scipy.stats import gumbel_r

    m = np.asarray(per_part, dtype=np.float64)
    n = np.asarray(n_tiles, dtype=np.float64)
    ok = np.isfinite(m) & (n > 0)
    m, n = m[ok], n[ok]
    if m.size < 20 or n.max() < COUNT_LAW_MIN_SPREAD * n.min():
        return (float(np.median(n)) if n.size else 1.0), int(n.min()) if n.size else 1, 0.0, \
            "no growth with the tile count fitted (too few good parts, or their tile counts too alike)"
    z, ln = _logit(m), np.log(n / np.median(n))
    # The threshold lives in the upper tail, and a calibrated probability has a floor
    # (parts whose every tile sits at the model's most confident "good" share one lowest
    # score): the parts below the lower fifth of the maxima are taken as censored there
    # (at most that value), so neither the floor nor a low outlier bends the fit.
    floor = float(np.quantile(z, 0.2))
    cens = z <= floor
    a0, b0 = gumbel_r.fit(z[~cens])

    def nll(p):
        # c = beta * expit(u): the slope stays within [0, beta] in the fit itself
        a, u, lb = p
        b = np.exp(lb)
        loc = a + b / (1.0 + np.exp(-u)) * ln
        return -(np.sum(gumbel_r.logpdf(z[~cens], loc[~cens], b)) + np.sum(gumbel_r.logcdf(floor, loc[cens], b)))

    res = minimize(nll, x0=[a0, 0.0, np.log(b0)], method="Nelder-Mead",
                   options={"xatol": 1e-7, "fatol": 1e-10, "maxiter": 6000})
    a, u, lb = res.x
    beta = float(np.exp(lb))
    slope = float(beta / (1.0 + np.exp(-u)))
    return float(np.median(n)), int(n.min()), slope, (
        f"its logit moves by {slope:.3g} x ln(max(n, {int(n.min())}) / {np.median(n):g}) for a part of n judged "
        f"tiles (a Gumbel law of the {m.size} good parts' largest logits, its location growing with ln n, "
        f"fitted by maximum likelihood: scale {beta:.3g}, the lower fifth of the parts censored; tile counts "
        f"{int(n.min())}-{int(n.max())})")


def counted_threshold(per_part, n_tiles, false_call_rate: float):
    """A part-level threshold that holds at every tile count: (threshold at the law's
    reference count, (n_ref, n_min, slope), words).

    The law is :func:`threshold_count_law`'s; the threshold is the upper
    ``1 - false_call_rate`` quantile of the parts' largest scores each moved to the
    reference count (a quantile pooled over parts of 4-165 tiles would hold at none of
    them). Without a law (slope 0) the plain quantile.
    """
    per_part = np.asarray(per_part, dtype=np.float64)
    n_ref, n_min, slope, words = threshold_count_law(per_part, n_tiles)
    moved = threshold_at(per_part, (n_ref, n_min, -slope), n_tiles) if slope > 0 else per_part
    return float(np.quantile(moved, 1 - false_call_rate, method="higher")), (n_ref, n_min, slope), words


def _out_of_fold_good_scores(model, X, y, caps, n_splits=4):
    """``1 - P(good)`` of every tile, each from a copy of ``model`` fitted without its
    capture (``GroupKFold`` over captures); None where a fold cannot be fitted (a class
    too rare to calibrate in it)."""
    oof = np.full(len(y), np.nan)
    for tr, te in GroupKFold(n_splits=n_splits).split(X, y, groups=caps):
        try:
            m = clone(model).fit(X[tr], y[tr])
        except ValueError:
            return None
        good_col = int(np.flatnonzero(m.classes_ == 0)[0])
        oof[te] = 1.0 - m.predict_proba(X[te])[:, good_col]
    return oof


#: Least number of tiles of each class (good, and each defect type present) in the training
#: share of the captures: the probability calibration cross-validates in three folds.
MIN_TILES_PER_CLASS = 3


def _check_classes(dataset, types, caps, *, held=None) -> None:
    """One line saying which classes have too few captures, and how many more each needs
    (scikit-learn's own complaints name folds and estimators, not what to synthesise)."""
    src = str(Path(dataset) / "manifest.jsonl")
    tiles, captures = {}, {}
    for t, c in zip(types, caps):
        tiles[str(t)] = tiles.get(str(t), 0) + 1
        captures.setdefault(str(t), set()).add(int(c))
    defects = sorted(k for k in tiles if k != "good")
    if held is None:
        if not defects:
            raise InputError(src, "", f"no capture shows a defect ({len(captures.get('good', ()))} good only): "
                                      f"training needs captures of each defect class it is to learn, for example "
                                      f"{', '.join(_expected_types(dataset))}: at least 4 of each (a quarter is "
                                      "held back); synthesise a dataset with defects (good_fraction below 1)")
        if "good" not in tiles:
            raise InputError(src, "", f"no good capture ({len(set(caps))} captures, all with defects): training "
                                      "needs at least 4 good captures (a quarter is held back); synthesise with "
                                      "good_fraction above 0")
        return
    train = ~held
    t_tiles, t_caps = {}, {}
    for t, c in zip(types[train], caps[train]):
        t_tiles[str(t)] = t_tiles.get(str(t), 0) + 1
        t_caps.setdefault(str(t), set()).add(int(c))
    short = []
    for k in ["good"] + defects:
        n_t, n_c = t_tiles.get(k, 0), len(t_caps.get(k, ()))
        if n_t < MIN_TILES_PER_CLASS or n_c < 2:
            per_cap = tiles[k] / max(1, len(captures.get(k, ())))
            more = max(1, math.ceil((MIN_TILES_PER_CLASS - n_t) / per_cap / 0.75), math.ceil((2 - n_c) / 0.75))
            short.append(f"{k}: {len(captures.get(k, ()))} capture(s) in the dataset, {n_c} in the training "
                         f"share with {n_t} tile(s), needs 2 captures and {MIN_TILES_PER_CLASS} tiles: add about "
                         f"{more} capture(s) with {'no defect' if k == 'good' else 'a ' + k}")
    if len(set(caps[train].tolist())) < 2:
        short.append(f"the training share holds {len(set(caps[train].tolist()))} capture(s), cross-validation "
                     "needs 2 or more: add captures")
    if short:
        raise InputError(src, "", "too few captures of some classes (a quarter of the captures is held back): "
                                  + "; ".join(short))


def _expected_types(dataset) -> list:
    """The defect types the dataset's distribution draws from (all types if unknown)."""
    try:
        doc = json.loads((Path(dataset) / "distribution.json").read_text(encoding="utf-8"))
        return [d["type"] for d in doc["defects"] if d.get("weight", 1) > 0] or ["dent"]
    except (OSError, ValueError, KeyError, TypeError):
        return ["dent", "bump", "crater", "pore", "inclusion", "scratch", "sag"]


def train(dataset, out, *, spec=None, false_call_rate: float = 0.02, seed: int = 0, name: str = "model",
          progress=None, overwrite: bool = False, command: str = "", matched_filter: bool = False) -> Path:
    """Train the supervised RBF-SVM (good vs each defect type) and export it as ONNX.

    Hyper-parameters (C, gamma) by grouped cross-validation over captures; probabilities
    calibrated with ``CalibratedClassifierCV(SVC(), ensemble=False)``; the threshold on
    ``1 - P(good)`` gives a part-level false-call rate ``false_call_rate`` on held-back good
    captures (each part judged by its worst tile).

    ``matched_filter`` (with the spec's ``matched`` family): the whitened matched filter
    stands beside the SVM as a second detector. Its threshold on ``matched_max`` (the
    card's ``matched_threshold``) and the SVM's each take half the part-level budget, and
    a tile is called when either calls it (``OnnxModel.score``). Off by default, by
    measurement: it found a few more faint dents and bumps (bench_faint's sets: dents 9 ->
    10 of 32, bumps 2 -> 4 of 17 at 1 of 45 false calls), but its z-score assumes the
    noise is the same over the part, and where it is not it calls good texture: on the
    1 MP inline capture (bench_inspect's) its largest z off the dent is 11.6, at a corner
    (the outermost ring the filter reads), and 14.6 without stated radiometry and with 12
    undecodable holes, where the whitening amplifies the kinks of the holes' smooth fill
    (``tests/test_matched_filter.py``, the xfail); the good parts' 1 % threshold is 8.55.
    The SVM reads the filter as features either way.
    """
    spec = spec or FeatureSpec()
    t0 = time.perf_counter()
    data = dataset_tiles(dataset, spec, progress=progress)
    X, types, caps = data["X"], data["types"], data["capture"]
    _check_classes(dataset, types, caps)
    classes = ["good"] + sorted(set(types) - {"good"})
    y = np.array([classes.index(t) for t in types])
    held = _split(caps, seed=seed)
    _check_classes(dataset, types, caps, held=held)
    Xtr, ytr, gtr = X[~held], y[~held], caps[~held]
    n_groups = len(np.unique(gtr))
    grid = GridSearchCV(make_pipeline(StandardScaler(), SVC(kernel="rbf", class_weight="balanced")),
                        {"svc__C": [1.0, 10.0], "svc__gamma": ["scale", 0.3 / X.shape[1]]},
                        cv=GroupKFold(n_splits=min(3, n_groups)), scoring="balanced_accuracy", n_jobs=1)
    with warnings.catch_warnings():
        # A fold whose captures lack a rare class still scores the classes it holds
        # (balanced accuracy over them); scikit-learn warns that a prediction names the
        # absent class, which is the miss being scored, not a fault.
        warnings.filterwarnings("ignore", message="y_pred contains classes not in y_true", category=UserWarning)
        grid.fit(Xtr, ytr, groups=gtr)
    best = grid.best_params_
    svc = SVC(kernel="rbf", class_weight="balanced", C=best["svc__C"], gamma=best["svc__gamma"])
    model = make_pipeline(StandardScaler(), CalibratedClassifierCV(svc, ensemble=False, cv=3))
    model.fit(Xtr, ytr)
    proba = model.predict_proba(X[held])
    score = 1.0 - proba[:, 0]
    yh = y[held]
    good_rows = {r["id"] for r in data["rows"] if r["good"]}
    held_good = [c for c in np.unique(caps[held]) if c in good_rows]
    # The threshold from every good capture, each scored out of fold: a part-level rate of
    # 2 % needs at least 49 good parts (1 / (N + 1)), which the held-back quarter alone
    # rarely holds (24 of the default 240 captures: the 0.98 quantile was their maximum,
    # and new good parts exceeded it 12-24 % of the time).
    all_good = [c for c in np.unique(caps) if c in good_rows]
    # With the matched filter beside the SVM, each detector gets half the part-level
    # budget, so that a part called by either stays within it.
    zt, zt_rule = None, ""
    rate = false_call_rate
    if matched_filter and "matched_max" in data["names"]:
        z = X[:, data["names"].index("matched_max")]
        rate = false_call_rate / 2
        zt, how = _extreme_value_threshold(_worst_per_part(z, y == 0, caps, all_good), rate)
        if zt > 0:
            zt_rule = (f"the {1 - rate:.3f} quantile of the largest matched_max of each of {len(all_good)} good "
                       f"captures, {how} (the filter learns nothing, so none is held out): half the part-level "
                       f"false-call budget of {false_call_rate}")
        else:
            zt, rate = None, false_call_rate
    share = f"half of {false_call_rate}, the other half the matched filter's" if zt is not None \
        else f"{false_call_rate}"
    oof = _out_of_fold_good_scores(model, X, y, caps, n_splits=min(4, len(np.unique(caps))))
    if oof is not None:
        thr = _threshold_for(oof, y == 0, caps, all_good, rate)
        thr_rule = (f"the {1 - rate:.3f} quantile (upper) of the largest out-of-fold tile score "
                    f"1 - P(good) of each of {len(all_good)} good captures (4-fold, grouped by capture): a "
                    f"part-level false-call rate of {share}")
    else:
        thr = _threshold_for(score, yh == 0, caps[held], held_good, rate)
        thr_rule = (f"the {1 - rate:.3f} quantile (upper) of the largest tile score "
                    f"1 - P(good) of each of {len(held_good)} held-back good captures: a "
                    f"part-level false-call rate of {share}")
    # The threshold's growth with the part's tile count, from the same out-of-fold maxima
    # (a probability scale: not with the matched filter's z mapped onto it).
    count_law = law = None           # law: the count law where its slope is not 0
    counts = _tiles_per_part(caps, all_good)
    if oof is not None and zt is None:
        thr_law, count_law, words = counted_threshold(_worst_per_part(oof, y == 0, caps, all_good), counts, rate)
        if count_law[2] > 0:
            law, n_ref = count_law, count_law[0]
            thr = thr_law
            thr_rule = (f"the {1 - rate:.3f} quantile (upper) of the largest out-of-fold tile score 1 - P(good) "
                        f"of each of {len(all_good)} good captures (4-fold, grouped by capture), each moved to "
                        f"{n_ref:g} judged tiles by the count law: a part-level false-call rate of {share} at any "
                        f"count; {words}")
        else:
            thr_rule += f"; {words}"
    if zt is not None:
        # The card's score (OnnxModel._with_matched): either detector calls the tile.
        zcol = data["names"].index("matched_max")
        score = np.maximum(score, thr * X[held, zcol] / zt)
        if oof is not None:
            oof = np.maximum(oof, thr * X[:, zcol] / zt)
    metrics = {"held_back_tiles": int(held.sum()), "train_tiles": int((~held).sum()),
               "held_back_captures": int(len(np.unique(caps[held]))),
               "cv_balanced_accuracy": float(grid.best_score_), "C": best["svc__C"], "gamma": str(best["svc__gamma"])}
    if len(np.unique(yh > 0)) == 2:
        metrics["tile_roc_auc"] = float(roc_auc_score(yh > 0, score))
    # Each held-back tile against its part's threshold (the card's for its capture's count).
    if law is not None:
        n_of = dict(zip(*np.unique(caps, return_counts=True)))
        thr_tiles = threshold_at(thr, law, np.array([n_of[c] for c in caps[held]]))
    else:
        thr_tiles = thr
    pred = np.where(score > thr_tiles, 1 + np.argmax(proba[:, 1:], axis=1), 0)
    metrics["tile_false_call_rate"] = float(np.mean(pred[yh == 0] > 0)) if (yh == 0).any() else None
    metrics["recall_per_type"] = {c: float(np.mean(pred[yh == k] > 0)) for k, c in enumerate(classes) if k and (yh == k).any()}
    metrics["class_accuracy_per_type"] = {c: float(np.mean(pred[yh == k] == k)) for k, c in enumerate(classes)
                                          if k and (yh == k).any()}
    # The same rates with their counts and exact 95 % intervals (issue 15: n and a
    # Clopper-Pearson interval beside every rate); tiles of one capture are not
    # independent, so read the tile intervals as lower bounds of the uncertainty.
    metrics["rates_with_intervals"] = {
        "tile_false_call": _rate(int(np.sum(pred[yh == 0] > 0)), int(np.sum(yh == 0))),
        **{f"tile_recall_{c}": _rate(int(np.sum(pred[yh == k] > 0)), int(np.sum(yh == k)))
           for k, c in enumerate(classes) if k and (yh == k).any()},
    }
    if oof is not None:
        # from the card's score: with the matched filter, oof now holds the two combined
        worst = _worst_per_part(oof, y == 0, caps, all_good)
        at_n = threshold_at(thr, law, counts) if law is not None else thr
        metrics["rates_with_intervals"]["part_false_call_out_of_fold"] = _rate(int(np.sum(worst > at_n)), len(worst))
    metrics["n_support_vectors"] = int(model[-1].calibrated_classifiers_[0].estimator.n_support_.sum())
    metrics["train_seconds"] = round(time.perf_counter() - t0, 1)
    metrics["trained_defects"] = trained_defects(data["rows"])
    n_thr = len(all_good) if oof is not None else len(held_good)
    metrics["threshold_good_captures"] = n_thr
    metrics["resolvable_false_call_rate"] = 1.0 / (n_thr + 1)
    metrics["warnings"] = teach_warnings(n_thr, rate, training=True)
    return export_model(model, out, kind="supervised", spec=spec, feature_names=data["names"], threshold=thr,
                        threshold_rule=thr_rule,
                        name=name, classes=classes, metrics=metrics, manifest_sha256=data["sha256"],
                        command=command, overwrite=overwrite, pixel_mm=data["pixel_mm"],
                        # The supervised RBF model's probabilities extrapolate to its priors far
                        # from every fitted tile: the card keeps the range (train and held-back
                        # tiles) beyond which a tile scores +inf. A one-class model needs no
                        # such guard: its decision falls on its own far from the good tiles.
                        fitted_tiles=X, matched_threshold=zt, matched_threshold_rule=zt_rule,
                        threshold_count_law=count_law)


def teach(captures, out, *, false_call_rate: float = 0.01, spec=None, name: str = "teach-in",
          overwrite: bool = False, command: str = "", progress=None) -> Path:
    """Fit a one-class reference model on a station's own good captures.

    The threshold is set by cross-fitting: each capture's tiles are scored by a model fitted
    without that capture, and the threshold is the upper ``1 - false_call_rate`` quantile of
    each capture's largest such score. A part is called when any tile is, so this is a
    part-level false-call rate, as in :func:`train`, and it holds for new parts, not only
    for the teach-in set; with fewer than ``1 / false_call_rate`` captures the quantile is
    their maximum, and a new good part's worst tile exceeds all N taught parts' with
    probability about 1 / (N + 1): teach at least ``1 / false_call_rate - 1`` parts.
    """
    if not 0 < false_call_rate < 1:
        raise InputError("--false-call-rate", "", "must be between 0 and 1")
    paths = [Path(c) for c in captures]
    if len(paths) < 2:
        raise InputError(", ".join(map(str, paths)) or "captures", "",
                         f"teach-in needs at least 2 good captures, got {len(paths)}: add {2 - len(paths)} more "
                         f"(and for a part-level false-call rate of {false_call_rate:g}, "
                         f"{max(2, math.ceil(1 / false_call_rate) - 1)} in all)")
    spec = spec or FeatureSpec()
    Xs, names, footprints, seen = [], None, [], {}
    for p in _progress(paths, desc="teach", unit="capture", enable=progress):
        cap = read_capture(p)
        # The same frames twice (a folder copied, a capture listed twice) would count one
        # part as two and make the threshold's quantile look better resolved than it is.
        key = _frames_sha256(cap)
        if key in seen:
            raise InputError(str(p), "frames.tif", f"holds the same frames as {seen[key]}: teach-in needs N "
                                                   "different good parts (a duplicate counts one part twice)")
        seen[key] = str(p)
        try:
            tf, _, nf = capture_tiles(cap, spec, checked=True)
        except CannotJudge as exc:
            raise InputError(str(p), "", f"inspect would refuse this capture ({exc.category}: {exc}); teach-in "
                                         "learns only from captures it can judge") from None
        keep = tf.valid_fraction >= REFERENCE_VALID_FRACTION
        if not keep.any():
            raise InputError(str(p), "", "no tile of this capture is at least half valid: it cannot teach what a "
                                         "good part looks like (check the capture with 'defectkit decode')")
        Xs.append(tf.X[keep])
        names = tf.names
        footprints.append(prior_footprint_mm(cap))
    ref = OneClassHomogeneity(false_call_rate=false_call_rate)
    held_scores = []
    for i in range(len(Xs)):
        rest = np.concatenate([x for j, x in enumerate(Xs) if j != i])
        held_scores.append(clone(ref).fit(rest).decision_function(Xs[i]))
    worst = np.array([float(np.max(h)) for h in held_scores])
    thr = float(np.quantile(worst, 1 - false_call_rate, method="higher"))
    X = np.concatenate(Xs)
    # The exported model is what each cross-fitted OneClassHomogeneity computes, as a
    # pipeline: its scaler, then its SVM (decision positive inside), on all the tiles.
    pipe = make_pipeline(RobustZScaler(), OneClassSVM(kernel="rbf", nu=ref.nu, gamma=ref.gamma)).fit(X)
    metrics = {"teach_captures": len(paths), "teach_tiles": int(X.shape[0]),
               "resolvable_false_call_rate": 1.0 / (len(paths) + 1),
               "cross_fitted_false_call_rate_target": false_call_rate,
               "warnings": teach_warnings(len(paths), false_call_rate)}
    return export_model(pipe, out, kind="one_class", spec=spec, feature_names=names, threshold=thr,
                        threshold_rule=(f"the {1 - false_call_rate:.3f} quantile (upper) of the largest "
                                        f"leave-one-capture-out tile score of each of {len(paths)} good captures: "
                                        f"a part-level false-call rate of {false_call_rate}"),
                        name=name, metrics=metrics, command=command, overwrite=overwrite,
                        pixel_mm=(float(np.nanmin(footprints)), float(np.nanmax(footprints))))


def teach_warnings(n_captures: int, false_call_rate: float, *, training: bool = False) -> list[str]:
    """What a threshold from ``n_captures`` good parts cannot promise at ``false_call_rate``.

    A new good part's worst tile beats all N parts' with probability 1 / (N + 1), so N
    parts resolve a part-level false-call rate of 1 / (N + 1) at best; the card records
    the warning and the CLI prints it. ``training``: the words for ``train``, whose
    threshold rests on the dataset's good captures (``teach``: on the taught parts).
    """
    resolvable = 1.0 / (n_captures + 1)
    if resolvable <= false_call_rate:
        return []
    need = math.ceil(1 / false_call_rate) - 1
    if training:
        return [f"the threshold rests on {n_captures} good captures, which resolve a part-level false-call rate of "
                f"{resolvable:.2g} at best; for {false_call_rate:g} the dataset needs at least {need} good captures "
                "(synthesise more, or a larger share of good parts)"]
    return [f"{n_captures} captures resolve a part-level false-call rate of {resolvable:.2g} at best; for "
            f"{false_call_rate:g} teach at least {need} good parts"]


def _frames_sha256(capture) -> str:
    """The frames' bytes alone (not capture.json): a copied folder with a new description
    is still the same part."""
    return hashlib.sha256(memoryview(np.ascontiguousarray(capture.frames)).cast("B")).hexdigest()


def evaluate(dataset, model_dir, out=None, *, progress=None) -> dict:
    """Image- and pixel-level metrics of a model on a labelled dataset; JSON and PNG plots."""
    model = load(model_dir)
    spec = model.spec
    d, rows, sha = _manifest(dataset)
    img_scores, img_truth, pix_s, pix_t, lat, base_scores, materials = [], [], [], [], [], [], []
    img_adjusted, img_thresholds = [], []
    per_type = {}
    for r in _progress(rows, desc="evaluate", unit="capture", enable=progress):
        cap = read_capture(d / r["path"])
        t0 = time.perf_counter()
        fm, _, _ = capture_maps(cap, spec)
        tf = tile_features(fm, spec=spec)
        model.check_names(tf.names)
        ps = part_score(model, tf)
        lat.append(time.perf_counter() - t0)
        base_scores.append(matched_image_score(fm, spec))
        materials.append(str(r.get("material", "?")))
        s, thr_n = ps.tiles, ps.threshold
        img_scores.append(float(np.max(s)))
        img_adjusted.append(ps.adjusted if np.isfinite(np.max(s)) else float(np.max(s)))
        img_thresholds.append(thr_n)
        img_truth.append(0 if r["good"] else 1)
        # The localised map (the tile's score times the pixel's surface anomaly), as
        # ``inspect`` gives it: pixel metrics judge where in a tile the defect lies.
        smap = localised_score_map(s[tf.index], fm)
        m = cap.truth.defect_mask
        valid = np.isfinite(smap)
        pix_s.append(smap[valid][::7])
        pix_t.append((m[valid] > 0)[::7])
        for k, dd in enumerate(cap.truth.defects, start=1):
            hit = bool(np.any(smap[m == k] > thr_n)) if (m == k).any() else False
            size = defect_size_mm(dd)
            depth = dd.get("depth_um", dd.get("height_um", 0.0))
            per_type.setdefault(dd["type"], []).append((hit, size, depth))
    # Ranked on the count-adjusted score (ModelCard.count_adjusted): the decision's scale,
    # so that parts of different tile counts order as their verdicts do.
    img_raw, img_scores = np.array(img_scores), np.array(img_adjusted)
    img_truth = np.array(img_truth)
    finite = np.isfinite(img_scores)
    ps, pt = np.concatenate(pix_s), np.concatenate(pix_t)
    res = {"model": model.card.name, "model_sha256": model.sha256, "dataset_manifest_sha256": sha,
           "captures": len(rows), "threshold": model.card.threshold, "threshold_tiles": model.card.threshold_tiles}
    if len(np.unique(img_truth[finite])) == 2:
        res["image_roc_auc"] = float(roc_auc_score(img_truth[finite], img_scores[finite]))
        a, lo, hi = bootstrap_auc(img_truth, img_scores)
        res["image_roc_auc_ci"] = [lo, hi]
        b = np.array(base_scores)
        if np.isfinite(b).all():
            a, lo, hi = bootstrap_auc(img_truth, b)
            res["matched_filter_image_roc_auc"], res["matched_filter_image_roc_auc_ci"] = a, [lo, hi]
    if len(np.unique(pt)) == 2:
        fin = np.isfinite(ps)
        res["pixel_roc_auc"] = float(roc_auc_score(pt[fin], ps[fin]))
        res["pixel_average_precision"] = float(average_precision_score(pt[fin], ps[fin]))
    good = img_truth == 0
    called = img_raw > np.array(img_thresholds)
    if model.card.threshold_log_slope > 0:
        res["threshold_per_capture"] = {"min": float(np.min(img_thresholds)), "max": float(np.max(img_thresholds))}
    res["n_good"], res["n_defective"] = int(good.sum()), int((~good).sum())
    res["false_alarm_rate"] = float(np.mean(called[good])) if good.any() else None
    res["false_alarm_rate_ci"] = list(clopper_pearson(int(called[good].sum()), int(good.sum())))
    res["image_recall"] = float(np.mean(called[~good])) if (~good).any() else None
    res["image_recall_ci"] = list(clopper_pearson(int(called[~good].sum()), int((~good).sum())))
    mats = np.array(materials)
    res["false_alarms_per_material"] = {
        m: {"false_alarms": int(called[good & (mats == m)].sum()), "n_good": int((good & (mats == m)).sum())}
        for m in sorted(set(materials))}
    res["recall_per_type"] = {k: float(np.mean([h for h, _, _ in v])) for k, v in per_type.items()}
    bins, sbins = {}, {}
    for k, v in per_type.items():
        for h, size, depth in v:
            key = f"{k}, depth {'< 3' if depth < 3 else '3-6' if depth < 6 else '>= 6'} µm"
            bins.setdefault(key, []).append(h)
            skey = f"{k}, size {'< 1' if size < 1 else '1-2' if size < 2 else '>= 2'} mm"
            sbins.setdefault(skey, []).append(h)
    res["recall_per_type_and_depth"] = {k: {"recall": float(np.mean(v)), "n": len(v)} for k, v in sorted(bins.items())}
    res["recall_per_type_and_size"] = {k: {"recall": float(np.mean(v)), "n": len(v)} for k, v in sorted(sbins.items())}
    res["latency_ms_per_capture"] = {"median": float(np.median(lat) * 1e3), "p95": float(np.percentile(lat, 95) * 1e3)}
    if out is not None:
        o = Path(out)
        o.mkdir(parents=True, exist_ok=True)
        (o / "evaluation.json").write_text(json.dumps(res, indent=1) + "\n", encoding="utf-8")
        # Optional: only the plots need matplotlib. Its own Figure and Agg canvas, not
        # pyplot, so the caller's backend stays as it was.
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=(9, 4))
        FigureCanvasAgg(fig)
        ax = fig.subplots(1, 2)
        if "image_roc_auc" in res:
            fpr, tpr, _ = roc_curve(img_truth[finite], img_scores[finite])
            ax[0].plot(fpr, tpr, label=f"image AUC {res['image_roc_auc']:.3f}")
        if "pixel_roc_auc" in res:
            fin = np.isfinite(ps)
            fpr, tpr, _ = roc_curve(pt[fin], ps[fin])
            ax[0].plot(fpr, tpr, label=f"pixel AUC {res['pixel_roc_auc']:.3f}")
            pr, rc, _ = precision_recall_curve(pt[fin], ps[fin])
            ax[1].plot(rc, pr)
        ax[0].plot([0, 1], [0, 1], "k:", lw=0.8)
        ax[0].set(xlabel="false-positive rate", ylabel="true-positive rate", title="ROC")
        ax[0].legend(loc="lower right")
        ax[1].set(xlabel="recall", ylabel="precision", title="pixel precision-recall")
        fig.tight_layout()
        fig.savefig(o / "roc_pr.png", dpi=110)
    return res
