"""Features are deterministic: the same field gives the same numbers, run after run
(the AR fit subsamples fields above 200 000 pixels; it must do so with a fixed seed)."""

from __future__ import annotations

import numpy as np

from defectkit.features import fit_ar


def test_ar_fit_on_a_large_field_is_repeatable():
    rng = np.random.default_rng(3)
    field = rng.normal(size=(520, 520))            # 270 400 pixels: above the subsample limit
    field = field + 0.6 * np.roll(field, 1, axis=1)
    a = fit_ar(field, max_order=2, kind="noncausal")
    b = fit_ar(field, max_order=2, kind="noncausal")
    assert np.array_equal(a.coef, b.coef) and a.order == b.order
    # The fixed subsample still finds the row-neighbour correlation the field was built with.
    strongest = {tuple(o) for o in a.offsets[np.argsort(-np.abs(a.coef))[:2]]}
    assert strongest == {(0, -1), (0, 1)} and np.min(np.abs(a.coef[np.argsort(-np.abs(a.coef))[:2]])) > 0.3
