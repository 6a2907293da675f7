"""Property tests (hypothesis): integrate(gradient(z)) gives z back up to a constant;
tile_index puts every pixel in exactly one tile."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from defectkit.features._utils import tile_index
from defectkit.reconstruct import integrate

coef = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=25, deadline=None)
@given(c=st.lists(coef, min_size=10, max_size=10), h=st.integers(8, 40), w=st.integers(8, 40),
       dx=st.sampled_from([0.5, 1.0]), dy=st.sampled_from([0.5, 1.0]), method=st.sampled_from(["dct", "lsq"]))
def test_integrate_inverts_the_gradient_of_a_cubic(c, h, w, dx, dy, method):
    """A random cubic z(x, y) (x along columns, y along rows, spacings dx, dy): its exact
    gradient integrates back to z up to a constant. The trapezoid rule is exact for
    quadratics; a cubic's error is O(d^2 * z''')."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x, y = (u - w / 2) * dx / w * 4, (v - h / 2) * dy / h * 4        # coordinates within about +-2
    sx, sy = 4 * dx / w, 4 * dy / h                                    # their spacing per pixel
    a = np.asarray(c)
    z = (a[0] * x + a[1] * y + a[2] * x * x + a[3] * x * y + a[4] * y * y
         + 0.1 * (a[5] * x ** 3 + a[6] * x * x * y + a[7] * x * y * y + a[8] * y ** 3) + a[9])
    zx = a[0] + 2 * a[2] * x + a[3] * y + 0.1 * (3 * a[5] * x * x + 2 * a[6] * x * y + a[7] * y * y)
    zy = a[1] + a[3] * x + 2 * a[4] * y + 0.1 * (a[6] * x * x + 2 * a[7] * x * y + 3 * a[8] * y * y)
    out = integrate(zx, zy, method=method, spacing=(sx, sy))
    # Third-order error of the trapezoid rule, growing with the cubic's coefficients, the
    # spacing squared and the field's size: measured at most 0.30 of this bound (60 draws).
    tol = 1e-9 + 0.03 * np.max(np.abs(a[5:9])) * max(sx, sy) ** 2 * max(h, w)
    assert_allclose(out - out.mean(), z - z.mean(), rtol=0, atol=tol)


@settings(max_examples=25, deadline=None)
@given(c=st.lists(coef, min_size=6, max_size=6), method=st.sampled_from(["dct", "lsq"]),
       h=st.integers(6, 40), w=st.integers(6, 40))
def test_integrate_is_exact_for_quadratics(c, method, h, w):
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    a = np.asarray(c)
    z = a[0] * u + a[1] * v + 0.05 * (a[2] * u * u + a[3] * u * v + a[4] * v * v) + a[5]
    zu = a[0] + 0.05 * (2 * a[2] * u + a[3] * v)
    zv = a[1] + 0.05 * (a[3] * u + 2 * a[4] * v)
    out = integrate(zu, zv, method=method)
    scale = 1.0 + np.max(np.abs(z - z.mean()))
    assert_allclose(out - out.mean(), z - z.mean(), rtol=0, atol=1e-6 * scale)


@settings(max_examples=200, deadline=None)
@given(h=st.integers(1, 90), w=st.integers(1, 90), tile=st.integers(1, 40))
def test_tile_index_covers_every_pixel_once(h, w, tile):
    idx, (ny, nx), boxes = tile_index((h, w), tile)
    assert idx.shape == (h, w) and len(boxes) == ny * nx
    assert idx.min() >= 0 and idx.max() < ny * nx
    # Every tile is used, and its box holds exactly its pixels: each pixel in one tile.
    count = np.zeros((h, w), np.int64)
    for k, (u0, v0, u1, v1) in enumerate(boxes):
        assert u1 > u0 and v1 > v0
        count[v0:v1, u0:u1] += 1
        assert (idx[v0:v1, u0:u1] == k).all()
    assert (count == 1).all()
    # Tiles are ``tile`` px, border tiles at most 2 tile - 1 px (or the whole field).
    widths, heights = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    assert widths.max() <= max(2 * tile - 1, w) and heights.max() <= max(2 * tile - 1, h)
    if w >= tile:
        assert widths.min() == (tile if nx > 1 else w) and widths.max() <= 2 * tile - 1
    if h >= tile:
        assert heights.min() == (tile if ny > 1 else h) and heights.max() <= 2 * tile - 1
