"""A supervised RBF model says nothing trustworthy far from every tile it was fitted on:
its kernels all vanish and its probabilities fall back to its priors, so a gross defect
could score as good. The card keeps the fitted range; tiles far beyond it score +inf."""

from __future__ import annotations

import numpy as np

from defectkit.classifiers import default_model_dir, load


def test_far_outside_the_fitted_range_scores_inf_inside_is_unchanged():
    m = load(default_model_dir())
    lo, hi = (np.asarray(r) for r in m.card.feature_range)
    assert lo.shape == hi.shape == (len(m.card.feature_names),) and np.all(hi >= lo)
    mid = 0.5 * (lo + hi)
    far = np.tile(mid, (3, 1))
    k = m.card.feature_names.index("curv_s0_max")
    far[1, k] = hi[k] + 3 * (hi[k] - lo[k]) + 2 * abs(hi[k])          # a curvature far beyond any tile
    far[2, k] = hi[k] + 0.5 * (hi[k] - lo[k])                          # beyond, but within the margin
    s, _ = m.classify(far)
    assert np.isfinite(s[0]) and np.isinf(s[1]) and s[1] > 0 and np.isfinite(s[2])
    # Inside the range the guard changes nothing: the same score as the bare ONNX model.
    raw = 1.0 - m.session.run(None, {m.session.get_inputs()[0].name: far[:1].astype(np.float32)})[1][:, 0]
    np.testing.assert_allclose(s[0], raw[0], rtol=0, atol=1e-7)
    # Where the guard is off (a tile with too few pixels), the score is the clipped model's.
    g, _ = m.classify(far, guard=np.array([True, False, True]))
    assert np.isfinite(g[1]) and 0.0 <= g[1] <= 1.0
    assert m.out_of_range(far).tolist() == [False, True, False]
