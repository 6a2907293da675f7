"""Derivatives on non-uniform pixel grids: curvature of known surfaces on rotated and
sheared footprints (the pixel -> part map of a tilted camera is neither symmetric nor
orthogonal), and invariance under a rotation of the part frame."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from defectkit._grid import grid_jacobian
from defectkit.features import curvature

R_MM = 40.0


def _grid(theta_deg, shear, *, n=81, pitch=0.05):
    """Part-frame coordinates of an n x n pixel grid: rotated by theta, sheared, anisotropic."""
    t = np.deg2rad(theta_deg)
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    M = rot @ np.array([[1.0, shear], [0.0, 0.8]]) * pitch          # columns: d(x,y)/du, d(x,y)/dv
    v, u = np.mgrid[0:n, 0:n].astype(np.float64) - (n - 1) / 2
    xy = np.stack([u, v], -1) @ M.T
    return xy, M


def _quadric(xy, phi_deg, kind):
    """Height slopes and exact mean / Gaussian curvature of a cylinder or a saddle whose
    axes are rotated by phi in the part frame."""
    f = np.deg2rad(phi_deg)
    xr = xy[..., 0] * np.cos(f) + xy[..., 1] * np.sin(f)
    yr = -xy[..., 0] * np.sin(f) + xy[..., 1] * np.cos(f)
    if kind == "cylinder":           # h = sqrt(R^2 - xr^2) - R: curved across its axis only
        hx_r = -xr / np.sqrt(R_MM ** 2 - xr ** 2)
        hy_r = np.zeros_like(xr)
        hxx_r = -R_MM ** 2 / (R_MM ** 2 - xr ** 2) ** 1.5
        hxy_r = np.zeros_like(xr)
        hyy_r = np.zeros_like(xr)
    else:                            # h = (xr^2 - yr^2) / (2 R)
        hx_r, hy_r = xr / R_MM, -yr / R_MM
        hxx_r = np.full_like(xr, 1 / R_MM)
        hxy_r = np.zeros_like(xr)
        hyy_r = np.full_like(xr, -1 / R_MM)
    c, s = np.cos(f), np.sin(f)
    # Gradient and Hessian back into the part frame (h_x = c h_xr - s h_yr, ...).
    p = c * hx_r - s * hy_r
    q = s * hx_r + c * hy_r
    hxx = c * c * hxx_r - 2 * c * s * hxy_r + s * s * hyy_r
    hyy = s * s * hxx_r + 2 * c * s * hxy_r + c * c * hyy_r
    hxy = c * s * (hxx_r - hyy_r) + (c * c - s * s) * hxy_r
    w2 = 1 + p * p + q * q
    mean = -((1 + q * q) * hxx - 2 * p * q * hxy + (1 + p * p) * hyy) / (2 * w2 ** 1.5)
    gauss = (hxx * hyy - hxy * hxy) / (w2 * w2)
    return np.stack([p, q], -1), mean, gauss


def test_jacobian_is_the_inverse_of_the_grid_map():
    xy, M = _grid(35.0, 0.4)
    inv = grid_jacobian(xy)
    assert_allclose(inv[40, 40], np.linalg.inv(M), rtol=1e-9, atol=1e-9)
    # The chain rule recovers a linear function's part-frame gradient exactly.
    f = 3.0 * xy[..., 0] - 2.0 * xy[..., 1]
    fu = np.gradient(f, axis=1)
    fv = np.gradient(f, axis=0)
    g = np.stack([fu, fv], -1)[..., None, :] @ inv
    assert_allclose(g[..., 0, :], np.broadcast_to([3.0, -2.0], g[..., 0, :].shape), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("kind", ["cylinder", "saddle"])
@pytest.mark.parametrize("theta, shear, phi", [(0.0, 0.0, 0.0), (35.0, 0.0, 20.0), (35.0, 0.4, 20.0),
                                               (-60.0, -0.3, 75.0)])
def test_curvature_on_rotated_and_sheared_grids(kind, theta, shear, phi):
    xy, _ = _grid(theta, shear)
    slopes, mean, gauss = _quadric(xy, phi, kind)
    c = curvature(slopes, xy=xy)
    core = (slice(3, -3), slice(3, -3))
    # Second-order finite differences on a 0.05 mm grid of a 40 mm radius: ~1e-6 relative;
    # the transposed inverse this replaced was 8 % off on the sheared cases.
    scale = 1 / (2 * R_MM)
    assert_allclose(c.mean[core], mean[core], rtol=1e-4, atol=1e-5 * scale)
    assert_allclose(c.gaussian[core], gauss[core], rtol=1e-4, atol=1e-5 * scale ** 2)


@settings(max_examples=25, deadline=None)
@given(alpha=st.floats(-180, 180), theta=st.floats(-80, 80), shear=st.floats(-0.5, 0.5))
def test_curvature_does_not_change_under_a_rotation_of_the_part_frame(alpha, theta, shear):
    """Rotating the part frame moves the coordinates and turns the slope vector with them;
    curvature is a property of the surface, not of the frame."""
    xy, _ = _grid(theta, shear, n=41)
    slopes, _, _ = _quadric(xy, 30.0, "saddle")
    a = np.deg2rad(alpha)
    Ra = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    c0 = curvature(slopes, xy=xy)
    c1 = curvature(slopes @ Ra.T, xy=xy @ Ra.T)
    core = (slice(2, -2), slice(2, -2))
    assert_allclose(c1.mean[core], c0.mean[core], rtol=1e-9, atol=1e-12)
    assert_allclose(c1.gaussian[core], c0.gaussian[core], rtol=1e-9, atol=1e-14)


def _reference_diff(f, axis):
    """The general (moveaxis, nested where) central difference, the path every field that is
    not 2-D float64 takes: reached here through a leading axis of one."""
    from defectkit._grid import _diff
    return _diff(np.asarray(f)[None], axis + 1)[0]


@pytest.mark.parametrize("shape", [(37, 53), (1, 9), (9, 1), (2, 2), (2, 7)])
def test_fast_gradient_and_jacobian_planes_equal_the_general_code_bit_for_bit(shape):
    """The 2-D fast path of ``grid_gradient`` and ``jacobian_planes`` change no value:
    holes, isolated NaN and one-pixel-wide fields included."""
    from defectkit._grid import _abs_det, grid_gradient, jacobian_planes, pixel_area_mm2, px_per_mm
    rng = np.random.default_rng(5)
    xy = np.cumsum(rng.uniform(0.04, 0.06, shape + (2,)), axis=0) + rng.normal(0, 0.01, shape + (2,))
    xy[..., 0] += np.cumsum(rng.uniform(0.04, 0.06, shape), axis=1)
    mask = rng.random(shape) > 0.15
    f = np.where(mask, xy[..., 0], np.nan)
    for axis, g in zip((1, 0), grid_gradient(f)):
        np.testing.assert_array_equal(g, _reference_diff(f, axis))
    xu, xv = _reference_diff(f, 1), _reference_diff(f, 0)
    y = np.where(mask, xy[..., 1], np.nan)
    yu, yv = _reference_diff(y, 1), _reference_diff(y, 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        det = xu * yv - xv * yu
        ref = np.stack([np.stack([yv / det, -xv / det], -1), np.stack([-yu / det, xu / det], -1)], -2)
    masked = np.where(mask[..., None], xy, np.nan)
    np.testing.assert_array_equal(grid_jacobian(masked), ref)
    planes = jacobian_planes(xy, mask)
    for k, a in enumerate(planes):
        assert a.flags.c_contiguous
        np.testing.assert_array_equal(a, ref[..., k // 2, k % 2])
    np.testing.assert_array_equal(_abs_det(planes), _abs_det(ref))
    np.testing.assert_array_equal(pixel_area_mm2(planes), pixel_area_mm2(ref))
    assert px_per_mm(planes) == px_per_mm(ref) or np.isnan(px_per_mm(ref))
