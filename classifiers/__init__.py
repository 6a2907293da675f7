"""Homogeneity classifiers (seed §4.2): RBF-SVMs and reference distances, run as ONNX.

- reference-based estimators fitted on good tiles (:class:`OneClassHomogeneity`,
  :class:`RBFDistance`, :class:`TrimmedDistance`, :class:`EuclideanDistance`), higher
  score = less homogeneous;
- :func:`load` a model directory (``model.onnx`` + ``model.json``), verified and run with
  onnxruntime; :func:`default_model_dir` the one shipped in ``defectkit.models``;
- ``defectkit.classifiers.training`` (train, teach, evaluate) is offline code: the inline
  path never imports it.
"""

from .homogeneity import EuclideanDistance, OneClassHomogeneity, RBFDistance, TrimmedDistance
from .model import ModelCard, OnnxModel, load

__all__ = ["EuclideanDistance", "ModelCard", "OneClassHomogeneity", "OnnxModel", "RBFDistance", "TrimmedDistance",
           "default_model_dir", "load"]


def default_model_dir():
    """The model shipped with defectkit (``defectkit.models/default``)."""
    from defectkit.models import MODELS_DIR

    return MODELS_DIR / "default"
