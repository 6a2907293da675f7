"""Rates and AUCs with their intervals (classifiers.metrics) against exact values."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import binomtest

from defectkit.classifiers.metrics import bootstrap_auc, clopper_pearson, roc_auc


@pytest.mark.parametrize("k,n", [(0, 10), (1, 10), (5, 10), (10, 10), (3, 94), (0, 200)])
def test_clopper_pearson_is_scipys_exact_interval(k, n):
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
    lo, hi = clopper_pearson(k, n)
    assert lo == pytest.approx(ci.low, rel=1e-9, abs=1e-12)
    assert hi == pytest.approx(ci.high, rel=1e-9, abs=1e-12)


def test_clopper_pearson_textbook_values():
    # 0 of 10: the upper bound is 1 - 0.025^(1/10) = 0.3085 (the "rule of three" region).
    assert clopper_pearson(0, 10) == pytest.approx((0.0, 1 - 0.025 ** 0.1), rel=1e-9, abs=1e-12)
    assert all(np.isnan(clopper_pearson(0, 0)))


def test_roc_auc_ranks_infinite_scores_first_and_last():
    y = np.array([0, 0, 1, 1])
    assert roc_auc(y, [0.1, 0.2, 0.3, np.inf]) == pytest.approx(1.0, rel=0, abs=1e-12)
    assert roc_auc(y, [-np.inf, 0.4, 0.3, 0.5]) == pytest.approx(0.75, rel=0, abs=1e-12)
    assert np.isnan(roc_auc([1, 1], [0.1, 0.2]))


def test_bootstrap_auc_covers_the_population_value():
    # Two unit normals 1.5 apart: AUC = Phi(1.5 / sqrt 2) = 0.8556.
    rng = np.random.default_rng(1)
    y = np.r_[np.zeros(150), np.ones(150)].astype(int)
    s = np.r_[rng.normal(0, 1, 150), rng.normal(1.5, 1, 150)]
    a, lo, hi = bootstrap_auc(y, s, n_boot=500, rng=2)
    assert lo < 0.8556 < hi and hi - lo == pytest.approx(0.085, rel=0.35)
    assert a == pytest.approx(0.8556, rel=0, abs=0.05)
