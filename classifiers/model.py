"""Models as ONNX files with a JSON model card, run by onnxruntime.

A model directory holds ``model.onnx`` and ``model.json``. The card records the feature
spec (and its fingerprint and version), the feature names, the decision threshold and
how it was chosen, held-back metrics, the training manifest's hash, the ONNX file's
sha256 and the package versions. :func:`load` refuses a directory without a card, a card
whose spec the installed features cannot honour, and an ONNX file whose hash differs
(edited or truncated). Pickles and joblib files are never loaded.

Loading needs only onnxruntime; exporting (``export_model``) needs skl2onnx.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import importlib.metadata as md
import json
import warnings
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import onnxruntime as ort
import pydantic
from pydantic import Field

from defectkit.checks import accepted_pixel_mm
from defectkit._errors import InputError
from defectkit._validation import StrictModel, field_path, load_document
from defectkit.features import FEATURES_VERSION, FeatureSpec
from defectkit.features._extraction import REFERENCE_VALID_FRACTION, spec_fingerprint
from defectkit.models import MODELS_DIR

__all__ = ["ModelCard", "OnnxModel", "load", "export_model", "sha256_file", "MODEL_FORMAT"]

MODEL_FORMAT = "defectkit.model/1"


class ModelCard(StrictModel):
    """The content of ``model.json``."""

    format: Literal["defectkit.model/1"] = MODEL_FORMAT
    name: str
    kind: Literal["supervised", "one_class"]
    onnx_file: str = "model.onnx"
    onnx_sha256: str
    output: str                      # ONNX output the score comes from
    score_rule: Literal["one_minus_first_probability", "negate"]
    classes: tuple[str, ...] = ()
    feature_spec: dict
    feature_spec_sha256: str
    features_version: int
    feature_names: tuple[str, ...]
    threshold: float
    threshold_rule: str
    # The tiles a model judges by default are the ones tile_features' texture reference averages.
    min_valid_fraction: float = REFERENCE_VALID_FRACTION
    # Range of the training (or teach-in) captures' pixel footprints on the part, mm:
    # tiles and filter widths are in pixels, so a model judges only near this scale.
    pixel_mm: Optional[tuple[float, float]] = None
    # The footprints inspection judges with it (defectkit.checks.accepted_pixel_mm of the
    # fitted range and the feature grid), written out so the card states it; the check
    # itself recomputes it from the two.
    accepts_pixel_mm: Optional[tuple[float, float]] = None
    # Per feature, the least and largest value among the tiles the model was fitted on.
    # An RBF model says nothing trustworthy far outside them (its kernels all vanish and
    # a gross defect may score as good): such tiles score +inf (see OnnxModel.score).
    feature_range: Optional[tuple[tuple[float, ...], tuple[float, ...]]] = None
    # The whitened matched filter beside the SVM (issue 15 item 4): where set, a tile is
    # also called when its ``matched_max`` feature (the filter's largest z-score on the
    # tile) exceeds this z, the two detectors sharing the card's false-call budget
    # (``matched_threshold_rule`` says how). None: the SVM's score alone.
    matched_threshold: Optional[float] = Field(None, gt=0)
    matched_threshold_rule: str = ""
    # The part's threshold by its number of judged tiles n (training.threshold_count_law):
    # ``threshold`` holds at ``threshold_tiles``; the logit of a supervised model's
    # threshold moves by ``threshold_log_slope * ln(max(n, threshold_min_tiles) /
    # threshold_tiles)``, up above the reference count and down below it. None / 0: one
    # threshold for every part (teach-in and matched-filter cards, training sets of one
    # part size, cards before stop 19).
    threshold_tiles: Optional[float] = Field(None, gt=0)
    threshold_min_tiles: Optional[int] = Field(None, ge=1)
    threshold_log_slope: float = Field(0.0, ge=0)
    training_manifest_sha256: Optional[str] = None
    metrics: dict = {}
    packages: dict = {}
    created: str = ""
    command: str = ""

    @property
    def count_law(self):
        """(n_ref, n_min, slope) of the card's count law, or None where it states none."""
        if self.threshold_tiles is None or self.threshold_log_slope == 0:
            return None
        return self.threshold_tiles, self.threshold_min_tiles or 1, self.threshold_log_slope

    def threshold_at(self, n_tiles) -> float:
        """The part-level threshold for a part of ``n_tiles`` judged tiles (its score is
        its largest tile's): ``threshold`` where the card states no count law."""
        law = self.count_law
        if law is None:
            return float(self.threshold) if np.ndim(n_tiles) == 0 else np.full(np.shape(n_tiles), float(self.threshold))
        return threshold_at(self.threshold, law, n_tiles)

    def count_adjusted(self, score, n_tiles):
        """A part's score (its largest tile's) moved to the card's reference tile count,
        so that ``count_adjusted(s, n) > threshold`` exactly when ``s > threshold_at(n)``:
        one scale on which parts of different tile counts rank (ROC curves across
        stations), up to rounding at the threshold itself. ``score`` unchanged where the card
        states no count law; scores outside (0, 1) (+inf, the benchmarks' cap of 2) stay."""
        if self.count_law is None:
            return score
        n_ref, n_min, slope = self.count_law
        law = (n_ref, n_min, -slope)
        s = np.asarray(score, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            out = np.where(np.isfinite(s) & (s > 0) & (s < 1), threshold_at(s, law, n_tiles), s)
        return float(out) if np.ndim(out) == 0 else out


def threshold_at(threshold, law, n_tiles):
    """``threshold`` moved to ``n_tiles`` judged tiles by ``law`` = (n_ref, n_min, slope):
    its logit plus ``slope * log(max(n, n_min) / n_ref)`` (scalar or array in, same out)."""
    n_ref, n_min, slope = law
    n = np.maximum(np.asarray(n_tiles, dtype=np.float64), float(n_min))
    t = np.clip(np.asarray(threshold, dtype=np.float64), 1e-9, 1 - 1e-9)
    z = np.log(t) - np.log1p(-t) + slope * np.log(n / float(n_ref))
    out = 1.0 / (1.0 + np.exp(-z))
    return float(out) if np.ndim(out) == 0 else out


def _feature_range(tiles):
    if tiles is None:
        return None
    x = np.asarray(tiles, dtype=np.float64)
    return tuple(float(v) for v in x.min(axis=0)), tuple(float(v) for v in x.max(axis=0))


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclasses.dataclass(frozen=True)
class OnnxModel:
    """A loaded, verified model: ``score(X)`` -> inhomogeneity per tile (higher = worse)."""

    card: ModelCard
    path: Path
    session: object

    @property
    def spec(self):
        return FeatureSpec.model_validate(self.card.feature_spec)

    @property
    def sha256(self) -> str:
        return self.card.onnx_sha256

    def out_of_range(self, X) -> np.ndarray:
        """(n,) bool: tiles with a feature far outside the range the model was fitted on.

        Far means beyond the fitted range by its own span plus half the feature's
        magnitude: a margin no station-to-station spread reaches, which a gross defect
        (curvature tens of robust sigmas beyond any training tile) exceeds.
        """
        if self.card.feature_range is None:
            return np.zeros(len(X), dtype=bool)
        lo, hi = (np.asarray(r, dtype=np.float64) for r in self.card.feature_range)
        margin = (hi - lo) + 0.5 * np.maximum(np.abs(lo), np.abs(hi)) + 1e-9
        X = np.asarray(X, dtype=np.float64)
        return np.any((X > hi + margin) | (X < lo - margin), axis=1)

    def _run(self, X):
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != len(self.card.feature_names):
            raise InputError(str(self.path), "feature_names",
                             f"model expects {len(self.card.feature_names)} features, got shape {X.shape}")
        if self.card.feature_range is not None:
            # Beyond the fitted range an RBF model extrapolates to its priors; the tile is
            # scored as the most extreme fitted tile of its direction would be.
            X = np.clip(X, *(np.asarray(r, dtype=np.float64) for r in self.card.feature_range))
        X = np.ascontiguousarray(X, dtype=np.float32)
        name = self.session.get_inputs()[0].name
        outs = self.session.run(None, {name: X})
        by_name = {o.name: v for o, v in zip(self.session.get_outputs(), outs)}
        return by_name

    def _with_matched(self, X, s):
        """The SVM's score, raised where the matched filter calls the tile: its z mapped
        linearly so that ``matched_threshold`` lands on ``threshold`` (a tile is called when
        either detector calls it, and the scores stay one ordered scale)."""
        zt = self.card.matched_threshold
        if zt is None:
            return s
        z = np.asarray(X, dtype=np.float64)[:, self.card.feature_names.index("matched_max")]
        return np.maximum(s, self.card.threshold * z / zt)

    def _guarded(self, X, s, guard):
        s = self._with_matched(X, s)
        far = self.out_of_range(X)
        if guard is not None:
            far &= np.asarray(guard, dtype=bool)
        return np.where(far, np.inf, s)

    def score(self, X, *, guard=None) -> np.ndarray:
        """Inhomogeneity per tile (higher = worse); +inf where :meth:`out_of_range`.

        ``guard`` (n,) bool limits the out-of-range rule to those tiles (inspection leaves
        out tiles with too few pixels for their statistics to mean anything).
        """
        return self._score(self._run(X), X, guard)

    def _score(self, outs, X, guard):
        out = outs[self.card.output]
        if self.card.score_rule == "negate":
            s = -np.asarray(out, dtype=np.float64).ravel()
        else:
            s = 1.0 - np.asarray(out, dtype=np.float64)[:, 0]
        return self._guarded(X, s, guard)

    def classify(self, X, *, guard=None):
        """Scores and, for supervised models, the most probable defect class per tile."""
        out = self._run(X)
        if self.card.kind != "supervised":
            # The scores of this one run (``score`` would run the session again).
            return self._score(out, X, guard), np.array(["inhomogeneous"] * len(X), dtype=object)
        proba = np.asarray(out[self.card.output], dtype=np.float64)
        score = self._guarded(X, 1.0 - proba[:, 0], guard)
        cls = np.array(self.card.classes, dtype=object)[1 + np.argmax(proba[:, 1:], axis=1)] \
            if proba.shape[1] > 1 else np.array(["defect"] * len(X), dtype=object)
        return score, cls

    def check_names(self, names) -> None:
        if tuple(names) != tuple(self.card.feature_names):
            raise InputError(str(self.path / "model.json"), "feature_names",
                             "differ from the features extracted with its spec (installed features changed)")


def default_model_dir() -> Path:
    """The model shipped with defectkit (``defectkit.models/default``)."""
    return MODELS_DIR / "default"


def load(model_dir) -> OnnxModel:
    """Load and verify a model directory (card, checksum, feature spec), run with onnxruntime."""
    d = Path(model_dir)
    card_path = d / "model.json"
    if not d.is_dir():
        raise InputError(str(d), "", "no such model directory")
    if not card_path.is_file():
        raise InputError(str(card_path), "", "missing: a model needs its card")
    card = load_document(card_path, ModelCard)
    if card.features_version != FEATURES_VERSION:
        raise InputError(str(card_path), "features_version",
                         f"is {card.features_version}; the installed features are version {FEATURES_VERSION}")
    try:
        spec = FeatureSpec.model_validate(card.feature_spec)
    except pydantic.ValidationError as exc:
        e = exc.errors()[0]
        raise InputError(str(card_path), "feature_spec." + field_path(e["loc"]),
                         f"not understood by the installed features: {e['msg']}") from None
    if spec_fingerprint(card.feature_spec) != card.feature_spec_sha256:
        raise InputError(str(card_path), "feature_spec_sha256", "does not match the feature spec it records")
    if card.matched_threshold is not None and "matched_max" not in card.feature_names:
        raise InputError(str(card_path), "matched_threshold",
                         "is set, but the model has no 'matched_max' feature (the spec's 'matched' family) to apply it to")
    if card.threshold_log_slope > 0 and (card.threshold_tiles is None or card.score_rule == "negate"
                                         or card.matched_threshold is not None):
        raise InputError(str(card_path), "threshold_log_slope",
                         "is set, but needs threshold_tiles and a probability score (a supervised model without "
                         "matched_threshold, whose mapped z would not move with it)")
    onnx_path = d / card.onnx_file
    if not onnx_path.is_file():
        raise InputError(str(onnx_path), "", "missing (named by model.json onnx_file)")
    if sha256_file(onnx_path) != card.onnx_sha256:
        raise InputError(str(onnx_path), "", "sha256 differs from model.json: the file was edited or truncated")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    try:
        sess = ort.InferenceSession(str(onnx_path), sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise InputError(str(onnx_path), "", f"onnxruntime cannot load it ({type(exc).__name__})") from None
    names = [o.name for o in sess.get_outputs()]
    if card.output not in names:
        raise InputError(str(card_path), "output", f"{card.output!r} is not an output of the ONNX graph ({names})")
    return OnnxModel(card=card, path=d, session=sess)


def _package_versions() -> dict:
    out = {}
    for p in ("defectkit", "numpy", "scikit-learn", "scikit-image", "onnxruntime", "skl2onnx", "onnx", "mitsuba"):
        try:
            out[p] = md.version(p)
        except md.PackageNotFoundError:
            pass
    return out


def _convert_robust_z_scaler(scope, operator, container):
    """``RobustZScaler`` as ONNX: one ``ai.onnx.ml`` Scaler node, ``(x - center_) * (1 / scale_)``,
    the node skl2onnx writes for a StandardScaler."""
    op = operator.raw_operator
    container.add_node("Scaler", operator.inputs[0].full_name, operator.outputs[0].full_name,
                       op_domain="ai.onnx.ml", name=scope.get_unique_operator_name("Scaler"),
                       offset=op.center_.astype(np.float32), scale=(1.0 / op.scale_).astype(np.float32))


def _register_converters() -> None:
    """Teach skl2onnx defectkit's own pipeline steps (idempotent)."""
    # skl2onnx and scikit-learn: export is offline, the inline path only loads models.
    from skl2onnx import update_registered_converter
    from skl2onnx.shape_calculators.scaler import calculate_sklearn_scaler_output_shapes

    from defectkit.features import RobustZScaler

    update_registered_converter(RobustZScaler, "DefectkitRobustZScaler", calculate_sklearn_scaler_output_shapes,
                                _convert_robust_z_scaler)


def export_model(estimator, out_dir, *, kind, spec, feature_names, threshold, threshold_rule, name="model",
                 classes=(), metrics=None, manifest_sha256=None, command="", overwrite=False,
                 pixel_mm=None, fitted_tiles=None, matched_threshold=None, matched_threshold_rule="",
                 threshold_count_law=None) -> Path:
    """Convert a fitted scikit-learn pipeline to ONNX and write the model directory.

    ``kind='supervised'``: a classifier with ``predict_proba`` whose first class is
    ``good``; the score is ``1 - P(good)``. ``kind='one_class'``: a pipeline whose ONNX
    ``scores`` output is the SVM decision (positive inside); the score is its negation.
    ``pixel_mm``: (least, largest) pixel footprint on the part among the captures it was
    fitted on, mm; inspection refuses captures far outside it. ``fitted_tiles``: the
    (n, features) matrix the model was fitted on; its range per feature goes into the card,
    and tiles far outside it score +inf. ``matched_threshold``: the matched filter's z at
    which a tile is called besides the model's own score (``ModelCard.matched_threshold``).
    ``threshold_count_law``: (n_ref, n_min, slope) of ``training.threshold_count_law``, the
    threshold's growth with a part's tile count (``ModelCard.threshold_at``).
    """
    from skl2onnx import to_onnx     # optional: exporting is offline (the 'train' extra)

    out = Path(out_dir)
    if (out / "model.json").exists() and not overwrite:
        raise InputError(str(out / "model.json"), "", "exists already; refusing to overwrite it")
    out.mkdir(parents=True, exist_ok=True)
    sample = np.zeros((1, len(feature_names)), dtype=np.float32)
    _register_converters()
    with warnings.catch_warnings():
        # skl2onnx 1.20 reads SVC.probA_, which scikit-learn 1.9 deprecates; the converter
        # does not use it for our calibrated (probability=False) SVC.
        warnings.filterwarnings("ignore", category=FutureWarning, message=".*probA_.*")
        warnings.filterwarnings("ignore", category=FutureWarning, message=".*probB_.*")
        if kind == "supervised":
            onx = to_onnx(estimator, sample, target_opset=17, options={"zipmap": False})
            output, rule = "probabilities", "one_minus_first_probability"
        else:
            onx = to_onnx(estimator, sample, target_opset=17)
            output, rule = "scores", "negate"
    path = out / "model.onnx"
    path.write_bytes(onx.SerializeToString())
    card = ModelCard(name=name, kind=kind, onnx_sha256=sha256_file(path), output=output, score_rule=rule,
                     classes=tuple(classes), feature_spec=spec.model_dump(mode="json"),
                     feature_spec_sha256=spec.fingerprint(), features_version=spec.version,
                     feature_names=tuple(feature_names), threshold=float(threshold), threshold_rule=threshold_rule,
                     pixel_mm=None if pixel_mm is None else (float(pixel_mm[0]), float(pixel_mm[1])),
                     accepts_pixel_mm=None if pixel_mm is None else accepted_pixel_mm(pixel_mm, spec.grid_mm),
                     feature_range=_feature_range(fitted_tiles),
                     matched_threshold=None if matched_threshold is None else float(matched_threshold),
                     matched_threshold_rule=matched_threshold_rule,
                     **({} if threshold_count_law is None else {
                         "threshold_tiles": float(threshold_count_law[0]),
                         "threshold_min_tiles": int(threshold_count_law[1]),
                         "threshold_log_slope": float(threshold_count_law[2])}),
                     training_manifest_sha256=manifest_sha256, metrics=metrics or {}, packages=_package_versions(),
                     created=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                     command=command)
    (out / "model.json").write_text(card.model_dump_json(indent=1) + "\n", encoding="utf-8")
    return out
