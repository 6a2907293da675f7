"""Rates and ROC AUCs with their uncertainty: every figure a card or a benchmark prints.

A rate measured on ``n`` parts is a binomial proportion; its exact (Clopper-Pearson)
interval is what issue 15 asks beside every rate. An AUC's interval is a bootstrap over
the parts (the unit that is sampled), percentile method.
"""

from __future__ import annotations

import numpy as np

__all__ = ["clopper_pearson", "roc_auc", "bootstrap_auc"]


def clopper_pearson(k: int, n: int, alpha: float = 0.05) -> tuple[float, float]:
    """Exact two-sided ``1 - alpha`` interval of a binomial proportion ``k / n``.

    ``(nan, nan)`` when ``n`` is 0; the bound at 0 (``k = 0``) or 1 (``k = n``) is exact.
    """
    from scipy.stats import beta

    k, n = int(k), int(n)
    if n == 0:
        return float("nan"), float("nan")
    lo = 0.0 if k == 0 else float(beta.ppf(alpha / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - alpha / 2, k + 1, n - k))
    return lo, hi


def roc_auc(y, s) -> float:
    """Image ROC AUC of scores ``s`` for labels ``y`` (1 = defective); NaN with one class.

    Scores of +inf (a tile beyond a model's fitted range, which ranks first) are kept in
    rank by capping them just above the largest finite score.
    """
    from sklearn.metrics import roc_auc_score

    y, s = np.asarray(y), np.asarray(s, dtype=np.float64)
    if len(np.unique(y)) < 2:
        return float("nan")
    fin = np.isfinite(s)
    top = float(np.max(s[fin])) if fin.any() else 0.0
    s = np.where(np.isposinf(s), top + 1.0, np.where(np.isneginf(s) | np.isnan(s), -np.inf, s))
    low = float(np.min(s[np.isfinite(s)])) if np.isfinite(s).any() else 0.0
    s = np.where(np.isfinite(s), s, low - 1.0)
    return float(roc_auc_score(y, s))


def bootstrap_auc(y, s, *, n_boot: int = 2000, rng=None, alpha: float = 0.05) -> tuple[float, float, float]:
    """``(auc, lo, hi)``: the ROC AUC and its percentile bootstrap interval over the parts."""
    y, s = np.asarray(y), np.asarray(s, dtype=np.float64)
    rng = np.random.default_rng(0 if rng is None else rng)
    a = roc_auc(y, s)
    b = [roc_auc(y[i], s[i]) for i in (rng.integers(0, len(y), len(y)) for _ in range(n_boot))]
    b = np.array([v for v in b if np.isfinite(v)])
    if not b.size:
        return a, float("nan"), float("nan")
    return a, float(np.percentile(b, 100 * alpha / 2)), float(np.percentile(b, 100 * (1 - alpha / 2)))
