"""Integrators against analytic surfaces, their convergence order, and hard cases."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

import defectkit
from defectkit import reconstruct
from defectkit.geometry import footprint_gradients
from defectkit.reconstruct import integrate, integrate_normals

METHODS = ["dct", "lsq", "fem"]


def grid(h=48, w=64, spacing=0.5):
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    return x * spacing, y * spacing


def quadratic():
    x, y = grid()
    z = 0.01 * x ** 2 - 0.02 * x * y + 0.03 * y ** 2 + 0.1 * x - 0.2 * y
    return z, 0.02 * x - 0.02 * y + 0.1, -0.02 * x + 0.06 * y - 0.2


def zero_mean(z, mask):
    return z - np.mean(z[mask])


@pytest.mark.parametrize("method", ["dct", "lsq", "fem"])
def test_quadratics_are_reproduced(method):
    """The trapezoid edge equations are exact for quadratics (FEM: on its uniform mesh)."""
    z, gx, gy = quadratic()
    out = integrate(gx, gy, method=method, spacing=(0.5, 0.5))
    assert_allclose(out, zero_mean(z, np.ones_like(z, bool)), rtol=0, atol=1e-7)


def test_fc_reproduces_periodic_surfaces():
    x, y = grid(64, 64, 1.0)
    k = 2 * np.pi / 64
    z = np.sin(3 * k * x) * np.cos(2 * k * y)
    gx = 3 * k * np.cos(3 * k * x) * np.cos(2 * k * y)
    gy = -2 * k * np.sin(3 * k * x) * np.sin(2 * k * y)
    out = integrate(gx, gy, method="fc")
    assert_allclose(out, z - z.mean(), rtol=0, atol=1e-10)


def _gauss(n):
    """A smooth bump on [0, 4] mm sampled n x n; returns heights, slopes and spacing."""
    h = 4.0 / (n - 1)
    y, x = np.mgrid[0:n, 0:n].astype(np.float64) * h
    e = np.exp(-((x - 2.1) ** 2 + (y - 1.9) ** 2) / 0.5)
    z = e
    gx = -2 * (x - 2.1) / 0.5 * e
    gy = -2 * (y - 1.9) / 0.5 * e
    return z, gx, gy, h


@pytest.mark.parametrize("method", METHODS)
def test_second_order_convergence(method):
    """Halving the spacing divides the error by ~4 (order >= 1.8 measured)."""
    errs = []
    for n in (33, 65, 129):
        z, gx, gy, h = _gauss(n)
        out = integrate(gx, gy, method=method, spacing=(h, h))
        errs.append(np.sqrt(np.mean((out - (z - z.mean())) ** 2)))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 1.8), (errs, orders)


@pytest.mark.parametrize("method", ["dct", "lsq", "fem"])
def test_holes_and_irregular_masks(method):
    z, gx, gy = quadratic()
    h, w = z.shape
    yy, xx = np.mgrid[0:h, 0:w]
    mask = ((xx - 30) ** 2 / 900 + (yy - 24) ** 2 / 400) < 1.0      # an ellipse
    mask &= ~(((xx - 36) ** 2 + (yy - 20) ** 2) < 16)               # with a hole
    gx = gx.copy()
    gx[~mask] = np.nan                                              # NaN where invalid
    out, res = integrate(gx, gy, mask, method=method, spacing=(0.5, 0.5), return_residual=True)
    assert np.isfinite(out[mask]).all() and np.isnan(out[~mask]).all()
    tol = 1e-7 if method != "fem" else 5e-3
    assert_allclose(out[mask], zero_mean(z, mask)[mask], rtol=0, atol=tol)
    # FEM nodal values are O(h^2) off the edge equations the residual is measured with.
    assert np.nanmax(res) < (1e-3 if method != "fem" else 1e-2)


def test_curl_is_marked_by_the_residual():
    """A non-integrable field: bounded heights; the residual map marks the curl region."""
    z, gx, gy = quadratic()
    h, w = z.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    bump = np.exp(-((xx - 40) ** 2 + (yy - 20) ** 2) / 20.0)
    gx2 = gx + 0.05 * (yy - 20) * bump / 5      # a rotational (curl) field
    gy2 = gy - 0.05 * (xx - 40) * bump / 5
    for method in ("dct", "lsq", "fem"):
        out, res = integrate(gx2, gy2, method=method, spacing=(0.5, 0.5), return_residual=True)
        assert np.isfinite(out).all()
        assert np.max(np.abs(out - zero_mean(z, np.ones_like(z, bool)))) < 0.5
        inside = res[bump > 0.5].mean()
        outside = res[bump < 1e-3].mean()
        assert inside > 10 * outside


def test_step_discontinuity_is_marked():
    x, y = grid()
    z = np.where(x > 16.0, 1.0, 0.0)
    gx = np.zeros_like(z)
    gx[:, 32] = 1.0 / 0.5          # a one-pixel ramp the slopes see as a spike
    gy = np.zeros_like(z)
    gy[:24, 32] = 3.0              # and a slope inconsistent with it on half the rows
    out, res = integrate(gx, gy, method="lsq", spacing=(0.5, 0.5), return_residual=True)
    assert np.isfinite(out).all()
    assert res[:24, 31:34].mean() > 20 * res[:, :20].mean()
    robust = integrate(gx, gy, method="lsq", spacing=(0.5, 0.5), robust=True)
    assert np.isfinite(robust).all()


def test_twenty_degree_normal_noise_is_bounded():
    """Normals disturbed by up to 20° (seed fig. 8): heights stay bounded, no NaN."""
    rng = np.random.default_rng(8)
    z, gx, gy = quadratic()
    ang = np.deg2rad(rng.uniform(-20, 20, z.shape))
    gx_n = np.tan(np.arctan(gx) + ang)
    gy_n = np.tan(np.arctan(gy) + rng.permutation(ang.ravel()).reshape(ang.shape))
    ref = zero_mean(z, np.ones_like(z, bool))
    for method in ("dct", "lsq", "fem"):
        out = integrate(gx_n, gy_n, method=method, spacing=(0.5, 0.5))
        assert np.isfinite(out).all()
        assert np.sqrt(np.mean((out - ref) ** 2)) < 0.3      # noise RMS ~0.2 per edge
    rob = integrate(gx_n, gy_n, method="lsq", spacing=(0.5, 0.5), robust=True)
    assert np.isfinite(rob).all()


def test_steep_slopes():
    x, y = grid()
    z = 5.0 * x + 0.2 * y ** 2           # 79° from the horizontal along x
    out = integrate(np.full_like(z, 5.0), 0.4 * y, method="dct", spacing=(0.5, 0.5))
    assert_allclose(out, z - z.mean(), rtol=0, atol=1e-8)


def test_non_uniform_grid_public_data(shared_data):
    """The keystone / distorted / jittered grid of the quadrilateral-geometry benchmark."""
    import scipy.io as sio

    d = sio.loadmat(shared_data / "normal-integration/huang_quadrilateral_deflectometry/"
                                  "Step_01_GenerateSlopesInQuadrilateralGeometry.mat")
    xy = np.stack([d["x"], d["y"]], axis=-1)
    mask = np.ones(d["x"].shape, bool)
    gu, gv = footprint_gradients(np.stack([d["sx_anal"], d["sy_anal"]], -1), xy, mask)
    z = integrate(gu, gv, mask, method="lsq")
    truth = d["z_anal"] - d["z_anal"].mean()
    rms = np.sqrt(np.mean((z - truth) ** 2))
    assert rms < 0.01 * np.ptp(truth)


def test_integrate_normals_perspective_sphere():
    """A sphere's camera-frame normals integrate to its depth (log-depth), up to scale."""
    h, w, f = 60, 80, 100.0
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    v, u = np.mgrid[0:h, 0:w].astype(float)
    d = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u)], -1)
    dn = d / np.linalg.norm(d, axis=-1, keepdims=True)
    c = np.array([0.0, 0.0, 100.0])
    R = 60.0
    b = dn @ c
    disc = b ** 2 - (c @ c - R * R)
    mask = disc > 0
    t = b - np.sqrt(np.where(mask, disc, 0))
    P = dn * t[..., None]
    n = (P - c) / R
    depth_true = np.where(mask, P[..., 2], np.nan)
    n[~mask] = np.nan
    depth = integrate_normals(n, mask, K=K)
    s = np.nanmedian(depth_true / depth)
    assert_allclose((s * depth)[mask], depth_true[mask], rtol=2e-3, atol=0)
    ortho = integrate_normals(n, mask)
    assert np.isfinite(ortho[mask]).all()


def test_bad_input():
    z, gx, gy = quadratic()
    with pytest.raises(defectkit.InputError, match="shape"):
        integrate(gx, gy[:-1])
    with pytest.raises(defectkit.InputError, match="empty"):
        integrate(gx, gy, np.zeros_like(gx, bool))
    with pytest.raises(defectkit.InputError, match="empty"):
        integrate(np.full_like(gx, np.nan), gy)
    with pytest.raises(defectkit.InputError, match="method"):
        integrate(gx, gy, method="magic")
    with pytest.raises(defectkit.InputError, match="spacing"):
        integrate(gx, gy, spacing=(0.0, 1.0))
    with pytest.raises(defectkit.InputError, match="mask"):
        integrate(gx, gy, np.ones((3, 3), bool))


def test_reconstruct_stays_a_module():
    import types

    assert isinstance(defectkit.reconstruct, types.ModuleType)
    assert callable(defectkit.reconstruct.from_capture)
    assert "reconstruct" not in defectkit.__all__ or isinstance(getattr(defectkit, "reconstruct"), types.ModuleType)


def test_from_capture_heights_and_cli(tmp_path):
    from typer.testing import CliRunner

    from defectkit.cli import app
    from defectkit.patterns import phase_sequence
    from defectkit.sensor import Sensor
    from defectkit.synth.analytic import render_mirror
    from defectkit.synth.station import mirror_station
    from defectkit.synth.surfaces import GaussianDent, Sphere

    st = mirror_station(96, 72)
    surf = Sphere(1500.0) + GaussianDent((6.0, 4.0), 1.2, 4.0)
    sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=None, read_noise_dn=1.0)
    cap = render_mirror(st, surf, phase_sequence((2048, 256, 32), steps=8), sensor=sensor, rng=2)
    rec = reconstruct.from_capture(cap)
    from defectkit.geometry import part_frame

    frame = part_frame(cap.prior, cap.camera)
    h_true = frame.to_part(cap.truth.position)[..., 2]
    err = rec.height - h_true
    assert rec.valid.mean() > 0.99
    assert np.sqrt(np.nanmean(err[rec.valid] ** 2)) < 1.5e-3     # µm-level heights
    folder = tmp_path / "cap"
    defectkit.write_capture(folder, cap)
    out = tmp_path / "r.npz"
    res = CliRunner().invoke(app, ["reconstruct", str(folder), "--out", str(out), "--method", "lsq"])
    assert res.exit_code == 0, res.output
    with np.load(out) as d:
        assert set(d.files) >= {"height", "position", "valid"}
    res = CliRunner().invoke(app, ["reconstruct", str(folder), "--out", str(out), "--method", "magic"])
    assert res.exit_code == 2 and "--method" in res.stderr


def test_lsq_without_pyamg_falls_back_to_a_direct_solve(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_pyamg(name, *args, **kwargs):
        if name == "pyamg" or name.startswith("pyamg."):
            raise ImportError("pyamg hidden for this test")
        return real(name, *args, **kwargs)

    z, gx, gy = quadratic()
    mask = np.ones_like(z, bool)
    mask[10:20, 10:20] = False
    with_amg = integrate(gx, gy, mask, method="lsq", spacing=(0.5, 0.5))
    monkeypatch.setattr(builtins, "__import__", no_pyamg)
    direct = integrate(gx, gy, mask, method="lsq", spacing=(0.5, 0.5))
    assert_allclose(direct[mask], with_amg[mask], rtol=0, atol=1e-7)
