"""The measure stage reads windows, never whole maps: each window's values are the whole
map's (footprints, the feature grid's maps on the camera), and the hole-rim rule of the
inline features leaves a field without interior holes untouched."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from defectkit import measure
from defectkit.features._canonical import grid_map, to_camera, to_camera_window
from defectkit.features._curvature import whole_support

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_speed_equivalence import make_field  # noqa: E402


@pytest.mark.parametrize("shape, footprint_mm", [((1024, 1024), 0.0586), ((384, 384), 0.156), ((96, 128), 0.28),
                                                 ((200, 150), 0.4)])
def test_to_camera_window_is_to_camera_on_the_box(shape, footprint_mm):
    """Upsampled (0.0586, 0.156, 0.28 mm per pixel onto the 0.3 mm grid) and downsampled
    (0.4 mm): the same NaN pattern (5 % of the grid NaN) and values within 1e-12 of
    cv2.resize's on every box, the frame's corners and the whole frame included."""
    rng = np.random.default_rng(1)
    H, W = shape
    gm = grid_map(shape, 1.0 / footprint_mm, 0.3)
    a = rng.standard_normal(gm.grid_shape)
    a[rng.random(a.shape) < 0.05] = np.nan
    full = to_camera(gm, a)
    for box in [(slice(0, 40), slice(0, 50)), (slice(H - 33, H), slice(W - 20, W)),
                (slice(10, H // 2), slice(7, W - 3)), (slice(0, H), slice(0, W))]:
        win = to_camera_window(gm, a, box)
        np.testing.assert_array_equal(np.isnan(win), np.isnan(full[box]))
        np.testing.assert_allclose(win, full[box], rtol=0, atol=1e-12)


def test_footprints_windows_are_the_whole_maps_values():
    """Footprints on a box, a bool mask and pixel index pairs equal pixel_area_map's there
    exactly (a sheared, perspective footprint with holes and an invalid border strip);
    the lattice median is the whole map's to 1e-6 relative."""
    _, nf = make_field(300, 400, 0.05, 3)
    whole = measure.pixel_area_map(nf)
    fp = measure.Footprints(nf)
    for box in [(slice(0, 10), slice(0, 400)), (slice(295, 300), slice(390, 400)), (slice(40, 90), slice(100, 180))]:
        np.testing.assert_array_equal(fp[box], whole[box])
    m = np.zeros(whole.shape, bool)
    m[50:70, 30:44] = np.random.default_rng(0).random((20, 14)) > 0.5
    np.testing.assert_array_equal(fp[m], whole[m])
    np.testing.assert_array_equal(fp[np.nonzero(m)], whole[m])
    assert fp.median() == pytest.approx(np.nanmedian(whole), rel=1e-6)
    np.testing.assert_array_equal(fp.whole(), whole)


def test_whole_support_marks_interior_hole_rims_only():
    """A 7 x 7 hole in a 60 x 80 field, smoothing of 4 px: False on a rim band around the
    hole (at 90 % support, measured: every pixel within 3 px, 9 of 14 at 4 px, 128 in
    all) and inside it, True at the field's edges and beyond 4 px of the hole; True
    everywhere without a hole."""
    m = np.ones((60, 80), bool)
    assert whole_support(m, 4.0).all()
    m[30:37, 40:47] = False
    keep = whole_support(m, 4.0)
    assert keep[0].all() and keep[-1].all() and keep[:, 0].all() and keep[:, -1].all()
    from scipy import ndimage
    dist = ndimage.distance_transform_edt(m)
    assert not keep[(dist > 0) & (dist <= 3)].any() and not keep[~m].any()
    assert keep[dist > 4.5].all()
    assert (~keep & m).sum() == 128


def test_quadratic_fit_is_lstsq_of_the_design():
    """The normal-equations fit of the nominal quadratic against ``np.linalg.lstsq`` of the
    (n, 6) design (the former formulation): rings of a few mm at 0.06 and 0.3 mm per
    pixel, heights of a curved part plus µm texture; coefficients and residuals agree to
    rounding."""
    rng = np.random.default_rng(3)
    for half_mm, pitch in [(4.0, 0.06), (2.0, 0.3), (12.0, 0.06)]:
        g = np.arange(-half_mm, half_mm, pitch)
        X, Y = np.meshgrid(g, g * 0.9)
        ring = np.hypot(X, Y) > 0.6 * half_mm
        x, y = X[ring] - X[ring].mean(), Y[ring] - Y[ring].mean()
        h = 1e-3 + 2e-4 * x - 1e-4 * y + (x * x + 0.3 * x * y + y * y) / 5000.0 + 1e-4 * rng.standard_normal(x.size)
        A = measure._quadratic_design(x, y)
        ref, *_ = np.linalg.lstsq(A, h, rcond=None)
        coef = measure._quadratic_fit(x, y, h)
        np.testing.assert_allclose(coef, ref, rtol=1e-8, atol=1e-15)
        np.testing.assert_allclose(h - measure._quadratic(coef, x, y), h - A @ ref, rtol=0, atol=1e-12)


def test_fill_holes_is_binary_fill_holes():
    """Random masks (sparse to dense, holes touching the border and not) and a ring: the
    labelling fill equals ``ndimage.binary_fill_holes`` pixel for pixel."""
    from scipy import ndimage

    rng = np.random.default_rng(4)
    masks = [ndimage.binary_dilation(rng.random((60, 80)) < p) for p in (0.02, 0.05, 0.1, 0.3)]
    yy, xx = np.mgrid[0:50, 0:50]
    r = np.hypot(yy - 25, xx - 25)
    masks += [(r > 8) & (r < 15), np.zeros((5, 7), bool), np.ones((5, 7), bool)]
    for m in masks:
        np.testing.assert_array_equal(measure._fill_holes(m), ndimage.binary_fill_holes(m))


def test_part_xy_is_to_part():
    """measure's part-frame x, y of a PartFrame against ``to_part(...)[..., :2]`` (rounding
    only), NaN points included; a frame with only ``to_part`` is passed through."""
    import types

    from defectkit.geometry import PartFrame

    rng = np.random.default_rng(5)
    R = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    frame = PartFrame(np.array([1.0, -2.0, 300.0]), R)
    pts = rng.standard_normal((40, 50, 3)) * 20 + [0, 0, 300]
    pts[3, 4] = np.nan
    ref = frame.to_part(pts)[..., :2]
    got = measure._part_xy(frame, pts)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(measure._part_xy(frame, pts[5]), ref[5], rtol=1e-12, atol=1e-12)
    plain = types.SimpleNamespace(to_part=lambda p: np.asarray(p) * 2.0)
    np.testing.assert_array_equal(measure._part_xy(plain, pts), pts[..., :2] * 2.0)
