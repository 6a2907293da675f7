"""Homogeneity classifiers (seed §4.2): RBF-SVMs and reference distances, run as ONNX.

- reference-based estimators fitted on good tiles (:class:`OneClassHomogeneity`,
  :class:`RBFDistance`, :class:`TrimmedDistance`, :class:`EuclideanDistance`), higher
  score = less homogeneous;
- :func:`load` a model directory (``model.onnx`` + ``model.json``), verified and run with
  onnxruntime; :func:`default_model_dir` the one shipped in ``defectkit.models``;
- ``defectkit.classifiers.training`` (train, teach, evaluate) is offline code: the inline
  path never imports it.
"""

from .model import ModelCard, OnnxModel, load

_ESTIMATORS = ("EuclideanDistance", "OneClassHomogeneity", "RBFDistance", "TrimmedDistance")


def __getattr__(name):
    # The estimators pull in scikit-learn's SVM code; the inline path (load + score via
    # onnxruntime) must not pay for it, so they are imported on first use.
    if name in _ESTIMATORS:
        from . import homogeneity

        return getattr(homogeneity, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = ["EuclideanDistance", "ModelCard", "OneClassHomogeneity", "OnnxModel", "RBFDistance", "TrimmedDistance",
           "default_model_dir", "load"]


def default_model_dir():
    """The model shipped with defectkit (``defectkit.models/default``)."""
    from defectkit.models import MODELS_DIR

    return MODELS_DIR / "default"
