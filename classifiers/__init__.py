"""Homogeneity classifiers (seed §4.2): RBF-SVMs and reference distances, run as ONNX.

- reference-based estimators fitted on good tiles (:class:`OneClassHomogeneity`,
  :class:`RBFDistance`, :class:`TrimmedDistance`, :class:`EuclideanDistance`), higher
  score = less homogeneous;
- :func:`load` a model directory (``model.onnx`` + ``model.json``), verified and run with
  onnxruntime; :func:`default_model_dir` the one shipped in ``defectkit.models``;
- ``defectkit.classifiers.training`` (train, teach, evaluate) is offline code: the inline
  path never imports it.

Names load on first use (``__init__.pyi``): the estimators pull in scikit-learn's SVM
code, which the inline path (load + score via onnxruntime) must not pay for.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach_stub(__name__, __file__)
