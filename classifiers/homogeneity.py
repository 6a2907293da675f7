"""Reference-based homogeneity (seed §4.2): how far do a tile's features lie from those of
good surface?

Each estimator is fitted on defect-free tiles (a learning region of the part, or a
predefined sample) and scores new tiles with ``decision_function``: **higher = less
homogeneous**. ``predict`` returns 1 (inhomogeneous) where the score exceeds
``threshold_``, which ``fit`` sets from 5-fold held-out scores of the references so that
a fraction ``false_call_rate`` of new good tiles is called.

- :class:`OneClassHomogeneity`: a one-class RBF-SVM (the decision boundary of the good
  surface's feature distribution);
- :class:`RBFDistance`: the distance the RBF kernel induces, averaged over the nearest
  references (close references weigh most);
- :class:`TrimmedDistance`: the seed's "band-pass" metric, the mean distance after the
  closest and the farthest references are dropped;
- :class:`EuclideanDistance`: the baseline, mean distance to the nearest references.

Features are standardised on the references first (``RobustZScaler``: median and MAD),
so every feature family counts.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.svm import OneClassSVM
from sklearn.utils.validation import check_is_fitted, validate_data

from defectkit.features._transformers import RobustZScaler, rbf_distance, squared_distances

__all__ = ["OneClassHomogeneity", "RBFDistance", "TrimmedDistance", "EuclideanDistance"]


class _Reference(BaseEstimator):
    """Fitted on references standardised by ``scaler_``, a :class:`RobustZScaler`."""

    def _held_out_scores(self, Xs, folds=5):
        """Scores of every reference sample by a model fitted without it (K-fold): a
        model scores its own training samples too kindly, so a threshold taken from them
        would call more new good tiles than ``false_call_rate``."""
        n = Xs.shape[0]
        if n < 4 * folds:
            return self._score(Xs)
        order = np.arange(n) % folds
        out = np.empty(n)
        for k in range(folds):
            test = order == k
            sub = self.__class__(**self.get_params())
            sub._fit_scaled(Xs[~test])
            out[test] = sub._score(Xs[test])
        return out

    def fit(self, X, y=None):
        X = validate_data(self, X, dtype=np.float64)
        if not 0.0 < float(self.false_call_rate) < 1.0:
            raise ValueError("false_call_rate must be in (0, 1)")
        self.scaler_ = RobustZScaler().fit(X)
        Xs = self.scaler_.transform(X)
        self._fit_scaled(Xs)
        held = self._held_out_scores(Xs)
        self.threshold_ = float(np.quantile(held, 1.0 - float(self.false_call_rate)))
        return self

    def decision_function(self, X):
        """Inhomogeneity score per sample (higher = farther from the good surface)."""
        check_is_fitted(self)
        X = validate_data(self, X, dtype=np.float64, reset=False)
        return self._score(self.scaler_.transform(X))

    def predict(self, X):
        """1 where the tile is inhomogeneous (score above ``threshold_``), else 0."""
        return (self.decision_function(X) > self.threshold_).astype(np.int64)


class OneClassHomogeneity(_Reference):
    """One-class RBF-SVM on reference tiles; score = minus the SVM's signed distance.

    Parameters
    ----------
    nu : float
        Upper bound on the fraction of reference tiles outside the boundary.
    gamma : 'scale' or float
        RBF width on the standardised features.
    false_call_rate : float
        Sets ``threshold_`` as the ``1 - false_call_rate`` quantile of reference scores.
    """

    def __init__(self, nu=0.05, gamma="scale", false_call_rate=0.01):
        self.nu = nu
        self.gamma = gamma
        self.false_call_rate = false_call_rate

    def _fit_scaled(self, Xs):
        self.svm_ = OneClassSVM(kernel="rbf", nu=self.nu, gamma=self.gamma).fit(Xs)

    def _score(self, Xs):
        return -self.svm_.decision_function(Xs)


class _Nearest(_Reference):
    def __init__(self, n_neighbors=20, false_call_rate=0.01, max_references=4000):
        self.n_neighbors = n_neighbors
        self.false_call_rate = false_call_rate
        self.max_references = max_references

    def _fit_scaled(self, Xs):
        if Xs.shape[0] > self.max_references:
            idx = np.linspace(0, Xs.shape[0] - 1, self.max_references).astype(int)
            Xs = Xs[idx]
        self.references_ = Xs
        var = Xs.var()
        self.gamma_ = 1.0 / (Xs.shape[1] * (var if var > 0 else 1.0))

    def _sq_dist(self, Xs):
        R = self.references_
        return squared_distances(Xs, R)

    def _k(self):
        return int(max(1, min(self.n_neighbors, self.references_.shape[0])))


class EuclideanDistance(_Nearest):
    """Mean Euclidean distance to the ``n_neighbors`` nearest references."""

    def _score(self, Xs):
        d = np.sqrt(self._sq_dist(Xs))
        k = self._k()
        return np.partition(d, k - 1, axis=1)[:, :k].mean(axis=1)


class RBFDistance(_Nearest):
    """Mean RBF-induced distance ``sqrt(2 - 2 exp(-gamma d^2))`` to the nearest references."""

    def _score(self, Xs):
        d2 = self._sq_dist(Xs)
        k = self._k()
        d2 = np.partition(d2, k - 1, axis=1)[:, :k]
        return rbf_distance(d2, self.gamma_).mean(axis=1)


class TrimmedDistance(_Nearest):
    """The band-pass distance: mean Euclidean distance to the references after dropping the
    closest and the farthest fraction ``trim`` of them (seed §4.2)."""

    def __init__(self, trim=0.1, false_call_rate=0.01, max_references=4000):
        self.trim = trim
        self.false_call_rate = false_call_rate
        self.max_references = max_references

    def _score(self, Xs):
        if not 0 <= self.trim < 0.5:
            raise ValueError("trim must be in [0, 0.5)")
        d = np.sort(np.sqrt(self._sq_dist(Xs)), axis=1)
        n = d.shape[1]
        k = int(np.floor(self.trim * n))
        return d[:, k:n - k].mean(axis=1) if n - 2 * k > 0 else d.mean(axis=1)
