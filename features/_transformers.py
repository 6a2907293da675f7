"""scikit-learn transformers over tile feature matrices.

They follow the estimator contract (``__init__`` stores, learned state ends in ``_``) and
compose in Pipelines with the classifiers.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, TransformerMixin
from sklearn.utils.validation import check_is_fitted, validate_data

from ._utils import median_mad

__all__ = ["RobustZScaler", "FamilySelector", "ReferenceDistance", "squared_distances", "rbf_distance"]


def squared_distances(X, R) -> np.ndarray:
    """Squared Euclidean distances between the rows of ``X`` (n, f) and ``R`` (m, f)."""
    return np.maximum((X * X).sum(1)[:, None] - 2 * X @ R.T + (R * R).sum(1)[None, :], 0.0)


def rbf_distance(d2, gamma) -> np.ndarray:
    """The distance the RBF kernel induces, ``sqrt(2 - 2 exp(-gamma d^2))``."""
    return np.sqrt(np.maximum(2.0 - 2.0 * np.exp(-gamma * d2), 0.0))


class RobustZScaler(TransformerMixin, BaseEstimator):
    """Centre on the median and scale by 1.4826 MAD of the fitted (reference) tiles.

    The one robust scaler of tile features: compose it, ``make_pipeline(RobustZScaler(),
    estimator)``. A feature whose MAD is zero on the reference is scaled by its standard
    deviation, and a constant one keeps scale 1, so every output stays finite.
    ``classifiers.model.export_model`` converts it to ONNX (one ``Scaler`` node).
    """

    def fit(self, X, y=None):
        X = validate_data(self, X, dtype=np.float64)
        self.center_, mad = median_mad(X, axis=0)
        sd = X.std(axis=0)
        self.scale_ = np.where(mad > 0, mad, np.where(sd > 0, sd, 1.0))
        return self

    def transform(self, X):
        check_is_fitted(self)
        X = validate_data(self, X, dtype=np.float64, reset=False)
        return (X - self.center_) / self.scale_


class FamilySelector(TransformerMixin, BaseEstimator):
    """Keep the columns whose feature name starts with one of ``prefixes``.

    Parameters
    ----------
    names : sequence of str, optional
        The feature names of the columns (``TileFeatures.names``); without them every
        column is kept.
    prefixes : sequence of str, optional
        Name prefixes to keep (``"curv_"``, ``"glcm_"``, ...); all when None.
    """

    def __init__(self, names=None, prefixes=None):
        self.names = names
        self.prefixes = prefixes

    def fit(self, X, y=None):
        X = validate_data(self, X, dtype=np.float64)
        n = X.shape[1]
        if self.names is None or self.prefixes is None:
            self.support_ = np.ones(n, dtype=bool)
        else:
            if len(self.names) != n:
                raise ValueError(f"names has {len(self.names)} entries but X has {n} columns")
            self.support_ = np.array([any(str(nm).startswith(p) for p in self.prefixes) for nm in self.names])
            if not self.support_.any():
                raise ValueError(f"no feature name starts with {list(self.prefixes)}")
        return self

    def transform(self, X):
        check_is_fitted(self)
        X = validate_data(self, X, dtype=np.float64, reset=False)
        return X[:, self.support_]


class ReferenceDistance(TransformerMixin, BaseEstimator):
    """Distances of each tile to reference (good-surface) feature vectors (seed §4.2).

    Parameters
    ----------
    metric : {'euclidean', 'rbf'}
        Euclidean distance, or the distance the RBF kernel induces,
        ``sqrt(2 - 2 exp(-gamma |x - r|^2))``, which weighs nearby references most.
    gamma : float, optional
        RBF width; default ``1 / (n_features * var)`` of the references.
    trim : float
        Fraction of the closest and of the farthest references ignored before averaging
        (the seed's "band-pass" distance); 0 averages all.
    max_references : int
        References kept (a deterministic subsample), bounding memory and time.

    ``transform`` returns one column: the (trimmed) mean distance.
    """

    def __init__(self, metric="euclidean", gamma=None, trim=0.1, max_references=2000):
        self.metric = metric
        self.gamma = gamma
        self.trim = trim
        self.max_references = max_references

    def fit(self, X, y=None):
        X = validate_data(self, X, dtype=np.float64)
        if self.metric not in ("euclidean", "rbf"):
            raise ValueError(f"unknown metric {self.metric!r}")
        if not 0 <= self.trim < 0.5:
            raise ValueError("trim must be in [0, 0.5)")
        if X.shape[0] > self.max_references:
            idx = np.linspace(0, X.shape[0] - 1, self.max_references).astype(int)
            X = X[idx]
        self.references_ = X
        var = X.var()
        self.gamma_ = float(self.gamma) if self.gamma is not None else 1.0 / (X.shape[1] * (var if var > 0 else 1.0))
        return self

    def transform(self, X):
        check_is_fitted(self)
        X = validate_data(self, X, dtype=np.float64, reset=False)
        R = self.references_
        d2 = squared_distances(X, R)
        d = np.sqrt(d2) if self.metric == "euclidean" else rbf_distance(d2, self.gamma_)
        n = d.shape[1]
        k = int(np.floor(self.trim * n))
        if k > 0 and n - 2 * k > 0:
            d = np.sort(d, axis=1)[:, k:n - k]
        return d.mean(axis=1, keepdims=True)
