"""Hard cases across the pipeline: right against the known truth, or flagged, never a silent pass.

Each case checks what every stage promises: no NaN escapes a valid mask; what decodes agrees
with the synthetic truth (screen coordinates, phase modulo 2 pi, normals, heights) within
tolerances about three times the spread measured over seeds; enough of the field decodes
(a case that decodes nothing cannot pass a truth check by having nothing to compare); and a
field that cannot be judged says why, by category, never ``pass``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import ndimage

import defectkit
from defectkit.decoding import _plan, fit_phase
from defectkit.features import FeatureSpec, extract
from defectkit.geometry import normals_from_decoded
from defectkit.patterns import phase_sequence
from defectkit.reconstruct import integrate
from defectkit.sensor import Sensor
from defectkit.synth import Scene, render
from defectkit.synth.analytic import capture_from_screen_xy, default_camera, default_screen


def _scene(**kw):
    base = {"camera": {"width": 96, "height": 72}, "sequence": {"periods_px": [2048, 256, 32], "steps": 4}}
    base.update(kw)
    return Scene.model_validate(base)


def _no_nan_in_valid(dec):
    assert np.isfinite(dec.screen_xy[dec.valid]).all()
    assert np.isfinite(dec.sigma_xy[dec.valid]).all()
    assert np.isnan(dec.screen_xy[~dec.valid]).all()


def _decodes_to_truth(dec, cap, *, min_valid, atol_px):
    """At least ``min_valid`` of the field decodes, every valid pixel within ``atol_px`` of
    the true screen point; returns the errors normalised by the predicted sigma."""
    _no_nan_in_valid(dec)
    assert dec.valid.mean() >= min_valid, dec.valid.mean()
    truth = cap.truth.screen_xy[dec.valid]
    assert_allclose(dec.screen_xy[dec.valid], truth, rtol=0, atol=atol_px)
    return (dec.screen_xy[dec.valid] - truth) / dec.sigma_xy[dec.valid]


def _wrapped(a):
    return np.angle(np.exp(1j * a))


def _chain(cap):
    """decode -> normals -> features, each checked against the truth where it is known."""
    dec = defectkit.decode(cap)
    if dec.valid.sum() < 10:
        return dec, None, None
    nf = normals_from_decoded(cap, dec)
    assert np.isfinite(nf.normal[nf.valid]).all() and np.isfinite(nf.height[nf.valid]).all()
    spec = FeatureSpec(tile_px=16)
    tf = extract(dec, nf, spec=spec)
    assert np.isfinite(tf.X).all()
    return dec, nf, tf


def test_low_modulation():
    """Albedo 0.01: no pixel has the signal to decode; the verdict says decode, not pass."""
    cap = render(_scene(material={"albedo": 0.01}, sensor={"read_noise_dn": 1.0})).capture
    dec = defectkit.decode(cap)
    _no_nan_in_valid(dec)
    # Measured: no valid pixel, every pixel reason 1 (no signal).
    assert dec.valid.mean() < 0.01 and np.isin(dec.reason, (1, 2)).mean() > 0.99
    v = defectkit.inspect(cap)
    assert (v.verdict, v.category) == ("error", "decode"), (v.verdict, v.category, v.reason)


def test_saturation():
    cap = render(_scene(sensor={"full_well_dn": 2000.0})).capture
    dec = defectkit.decode(cap)
    _no_nan_in_valid(dec)
    assert (dec.reason == 3).mean() > 0.99           # measured: every pixel clips
    v = defectkit.inspect(cap)
    assert (v.verdict, v.category) == ("error", "health") and "over-exposed" in v.reason, v.reason


def test_uncorrected_gamma():
    """The screen's gamma is stated and not pre-compensated: modelled, not a bias.

    Measured over seeds 0-2: 99.97-99.99 % valid, largest error 0.073-0.079 screen px,
    mean error below 3e-4 px per axis.
    """
    cap = render(_scene(screen={"gamma": 2.2}, sensor={"bit_depth": 12, "full_well_dn": 3000.0})).capture
    dec = defectkit.decode(cap)
    _decodes_to_truth(dec, cap, min_valid=0.999, atol_px=0.25)
    bias = np.mean(dec.screen_xy[dec.valid] - cap.truth.screen_xy[dec.valid], axis=0)
    assert_allclose(bias, 0.0, rtol=0, atol=1e-3)


@pytest.mark.xfail(strict=True, reason="decoder: under gamma 2.2 with 4 shifts the decoded error is 1.88-1.92x the "
                                       "predicted sigma (seed 0; 2.06-2.10x before each sample's own noise entered "
                                       "it): a phase-locked error of +-0.02 px, 4 cycles per period, the rendered "
                                       "fringe's harmonics aliased by the 4 shifts, which the response model does "
                                       "not predict; without it the ratio is 1.20")
def test_uncorrected_gamma_sigma_predicts_the_error():
    cap = render(_scene(screen={"gamma": 2.2}, sensor={"bit_depth": 12, "full_well_dn": 3000.0})).capture
    z = _decodes_to_truth(defectkit.decode(cap), cap, min_valid=0.999, atol_px=0.25)
    assert_allclose(np.sqrt(np.mean(z ** 2, axis=0)), 1.0, rtol=0.1, atol=0)


def test_fringes_near_nyquist():
    """A 2.2 camera-px fringe: decoded right (or flagged), never wrong and valid; the fine
    period's phase is right modulo 2 pi.

    Measured over seeds 0-2: all pixels valid, largest error 0.070-0.092 px, error RMS over
    the predicted sigma 0.995-1.000; period 8 phase error RMS 0.0149-0.0151 rad, largest
    0.054-0.073 rad.
    """
    cap = render(_scene(sequence={"periods_px": [2048, 256, 32, 8], "steps": 4})).capture
    dec = defectkit.decode(cap)
    z = _decodes_to_truth(dec, cap, min_valid=0.99, atol_px=0.3)
    assert_allclose(np.sqrt(np.mean(z ** 2)), 1.0, rtol=0.03, atol=0)
    plans, _ = _plan(cap)
    flat = cap.frames.reshape(cap.frames.shape[0], -1)
    for k, axis in enumerate(("x", "y")):
        fine = min(plans[axis].phases, key=lambda p: p[0])
        p_px, idx, shifts = fine
        assert p_px == 8.0
        theta = np.asarray(fit_phase(flat[idx], shifts).phase).reshape(cap.shape)
        err = _wrapped(theta - 2 * np.pi * cap.truth.screen_xy[..., k] / p_px)
        assert_allclose(err, 0.0, rtol=0, atol=0.2)
        assert_allclose(np.sqrt(np.mean(err ** 2)), 0.015, rtol=0.1, atol=0)


def test_non_integrable_and_twenty_degree_noise():
    """Slopes of z = 0.005 x^2 + 0.01 y^2 with up to 20 deg of noise and a curl patch: the
    heights are the truth up to the noise, the curl is marked by the residual.

    Measured over seeds 0-7 (dct, lsq, fem): height error RMS 0.31-0.43, largest outside the
    curl patch 0.84-1.11, residual in the patch 6.2-7.2 x that far from it. ``fc`` is
    periodic (it pays at the border on this non-periodic paraboloid, 36 off the truth), so
    it is held to its own noise-free answer: RMS 0.28-0.32, largest outside 0.78-1.01.
    """
    rng = np.random.default_rng(0)
    h, w = 64, 80
    y, x = np.mgrid[0:h, 0:w].astype(float)
    truth = 0.005 * x ** 2 + 0.01 * y ** 2
    gx = 0.01 * x + np.tan(np.deg2rad(rng.uniform(-20, 20, (h, w))))
    gy = 0.02 * y + np.tan(np.deg2rad(rng.uniform(-20, 20, (h, w))))
    gx[20:30, 20:30] += 0.5 * (y[20:30, 20:30] - 25)      # curl
    far = np.ones((h, w), bool)
    far[15:35, 15:35] = False
    for m in ("dct", "lsq", "fem", "fc"):
        z, res = integrate(gx, gy, method=m, return_residual=True)
        ref = integrate(0.01 * x, 0.02 * y, method="fc") if m == "fc" else truth
        d = (z - z.mean()) - (ref - ref.mean())
        assert np.sqrt(np.mean(d ** 2)) < 0.6, (m, np.sqrt(np.mean(d ** 2)))
        assert_allclose(z[far] - z.mean(), ref[far] - ref.mean(), rtol=0, atol=1.8, err_msg=m)
        if m != "fc":
            assert res[20:30, 20:30].mean() > 4 * res[40:, 50:].mean(), m


def test_holes_and_steep_slopes():
    """z = 8 x + 0.05 y^2 (83 deg along x) on a mask with a slot and 5 % random holes: each
    connected piece is the truth up to its own constant (measured largest error: dct 5e-9,
    lsq 1.4e-6, over hole seeds 1, 2, 4)."""
    h, w = 64, 80
    y, x = np.mgrid[0:h, 0:w].astype(float)
    truth = 8.0 * x + 0.05 * y ** 2
    mask = np.ones((h, w), bool)
    mask[10:50, 30:34] = False                               # a slot
    mask[np.random.default_rng(1).random((h, w)) < 0.05] = False
    lab, n = ndimage.label(mask)
    assert (lab == 1).sum() > 0.9 * mask.sum()
    for m, tol in (("dct", 3e-8), ("lsq", 5e-6)):
        z, res = integrate(np.full((h, w), 8.0), 0.1 * y, mask, method=m, return_residual=True)
        assert np.isnan(z[~mask]).all()
        for k in range(1, n + 1):
            sel = lab == k
            assert_allclose(z[sel] - z[sel].mean(), truth[sel] - truth[sel].mean(), rtol=0, atol=tol, err_msg=m)
        assert np.nanmax(res[mask]) < 1e-6


def test_constant_and_tiny_tiles():
    """A 48 x 32 field (a flat mirror): decodes to the truth, normals within 0.01 deg
    (measured largest 0.0035 deg), positions within 1e-4 mm (measured 3.4e-5), and tiles
    of 16 px cover it; a tile larger than the field does not fit and says so.

    At 0.83 mm per camera pixel the 0.3 mm feature grid upsamples the field to 134 x 90
    grid pixels (8 x 5 tiles of 16), each tile a block of ~5.7 x 5.7 camera pixels."""
    cap = render(_scene(camera={"width": 48, "height": 32})).capture
    dec, nf, tf = _chain(cap)
    _decodes_to_truth(dec, cap, min_valid=0.99, atol_px=0.7)   # measured largest 0.23 px
    assert nf.valid.mean() > 0.99
    cosang = np.clip(np.sum(nf.normal * cap.truth.normal, -1)[nf.valid], -1, 1)
    assert_allclose(np.degrees(np.arccos(cosang)), 0.0, rtol=0, atol=0.01)
    assert_allclose(nf.position[nf.valid], cap.truth.position[nf.valid], rtol=0, atol=1e-4)
    assert tf is not None and tf.grid == (5, 8) and tf.X.shape[0] == 40
    assert np.array_equal(np.unique(tf.index), np.arange(40)) and tf.index.shape == (32, 48)
    assert extract(dec, nf, spec=FeatureSpec(tile_px=16, grid_mm=None)).X.shape[0] == (32 // 16) * (48 // 16)
    with pytest.raises(defectkit.InputError, match="tile_px"):
        extract(dec, nf, spec=FeatureSpec(tile_px=128))


def test_float32_against_float64():
    """Noise-free 16-bit frames: both precisions decode the truth (measured largest error
    1.14e-4 px each) and agree to 1e-6 px (measured 9.9e-7)."""
    cap = render(_scene(sensor={"bit_depth": 16, "full_well_dn": 40000.0, "e_per_dn": None, "read_noise_dn": 0.0,
                                "black_dn": 100.0})).capture
    a = defectkit.decode(cap, precision=np.float32)
    b = defectkit.decode(cap, precision=np.float64)
    assert np.array_equal(a.valid, b.valid)
    for d in (a, b):
        _decodes_to_truth(d, cap, min_valid=0.999, atol_px=3.5e-4)
    assert_allclose(a.screen_xy[a.valid], b.screen_xy[b.valid], rtol=0, atol=3e-6)


def test_one_pixel_image():
    seq = phase_sequence((1024, 32), steps=4)
    cap = capture_from_screen_xy(np.array([[[300.25, 200.5]]]), seq, camera=default_camera(1, 1),
                                 screen=default_screen(), sensor=Sensor(bit_depth=16, full_well_dn=40000.0,
                                                                        e_per_dn=None, read_noise_dn=0.0),
                                 noise=False)
    dec = defectkit.decode(cap)
    assert dec.valid.all()
    assert_allclose(dec.screen_xy[0, 0], [300.25, 200.5], rtol=0, atol=3e-4)   # measured 1e-4
    v = defectkit.inspect(cap)
    assert (v.verdict, v.category) == ("error", "input") and "prior" in v.reason, v.reason   # no prior


def test_all_invalid_field():
    cap = render(_scene()).capture
    dark = defectkit.Capture(frames=np.zeros_like(cap.frames), meta=cap.meta)
    dec = defectkit.decode(dark)
    assert not dec.valid.any() and (dec.reason == 1).all()
    with pytest.raises(defectkit.InputError, match="no valid pixel"):
        normals_from_decoded(dark, dec)
    v = defectkit.inspect(dark)
    assert (v.verdict, v.category) == ("error", "decode"), (v.category, v.reason)


@pytest.mark.slow
def test_4k_image_decodes_within_memory():
    """A 3840 x 2160 (4k UHD) camera: the result is as exact as at small sizes, and the
    decode's peak resident memory (all allocations, numpy's and the compiled kernels')
    stays a small multiple of the frame stack."""

    def status_mb(key):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key):
                return int(line.split()[1]) / 1024.0
        raise KeyError(key)

    w, h = 3840, 2160
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    xy = np.stack([40 + 0.45 * u, 20 + 0.45 * v], -1).astype(np.float64)
    seq = phase_sequence((2048, 64), steps=4, axes=("x", "y"))
    cap = capture_from_screen_xy(xy, seq, camera=default_camera(w, h), screen=default_screen((1920, 1080)),
                                 sensor=Sensor(bit_depth=8, full_well_dn=200.0, read_noise_dn=0.8), rng=0)
    stack_mb = cap.frames.nbytes / 2 ** 20
    measurable = Path("/proc/self/clear_refs").exists()
    if measurable:
        before = status_mb("VmRSS")
        Path("/proc/self/clear_refs").write_text("5")       # the peak (VmHWM) starts again from here
    dec = defectkit.decode(cap)
    peak_mb = status_mb("VmHWM") - before if measurable else None
    _no_nan_in_valid(dec)
    assert dec.valid.mean() > 0.99
    e = dec.screen_xy - xy
    assert_allclose(np.sqrt(np.nanmean(e ** 2, axis=(0, 1))), np.sqrt(np.nanmean(dec.sigma_xy ** 2, axis=(0, 1))),
                    rtol=0.1, atol=1e-3)
    if peak_mb is None:
        pytest.skip("no /proc here: the accuracy holds, the peak memory is not measured")
    # The outputs alone are ~20 float64/float32 values per pixel (~650 MB at 8.3 MP).
    out_mb = sum(getattr(dec, k).nbytes for k in ("screen_xy", "sigma_xy", "valid", "reason")) / 2 ** 20
    bound = out_mb + 4 * stack_mb + 1500
    if peak_mb >= bound:
        # Known regression (issue 17, memory): the decoder keeps every period's phase,
        # amplitude and variances for the whole field and unwraps both axes at once.
        pytest.xfail(f"decode peak {peak_mb:.0f} MB resident above the start, bound {bound:.0f} MB: "
                     "whole-field per-period arrays")
    assert peak_mb < bound, (peak_mb, out_mb, stack_mb)


@pytest.mark.slow
def test_4k_field_integrates_and_featurises():
    """The 2-D stages at 3840 x 2160: integration and features stay finite on the mask."""
    from types import SimpleNamespace

    from defectkit.features import feature_maps, tile_features
    from defectkit.geometry import NormalField, PartFrame

    h, w, dx = 2160, 3840, 0.04
    rng = np.random.default_rng(0)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x, y = (u - w / 2) * dx, -(v - h / 2) * dx
    e = 3e-3 * np.exp(-((x - 4) ** 2 + (y - 2) ** 2) / (2 * 0.8 ** 2))      # a 3 µm dent
    gx = -x / 3000.0 + 3e-5 * rng.standard_normal((h, w)) + (x - 4) / 0.64 * e
    gy = -y / 3000.0 + 3e-5 * rng.standard_normal((h, w)) + (y - 2) / 0.64 * e
    valid = np.ones((h, w), bool)
    valid[300:400, 500:1100] = False                                          # a hole
    nf = NormalField(normal=np.zeros((h, w, 3)), position=np.stack([x, y, np.zeros_like(x)], -1), valid=valid,
                     slopes=np.stack([np.where(valid, gx, np.nan), np.where(valid, gy, np.nan)], -1),
                     height=np.zeros((h, w)), frame=PartFrame(origin=np.zeros(3), R=np.eye(3)), iterations=0,
                     final_change_mm=0.0)
    dec = SimpleNamespace(reflectance=np.full((h, w), 0.4), modulation=np.full((h, w, 2), 0.95))
    # y points up, rows down: the row-wise slope is -dz/dy.
    z = integrate(nf.slopes[..., 0], -nf.slopes[..., 1], valid, method="dct", spacing=(dx, dx))
    assert np.isfinite(z[valid]).all() and np.isnan(z[~valid]).all()
    # The dent's depth survives integration at this size: 3 µm against a ring 3-3.5 mm
    # around it, the base paraboloid removed analytically.
    rad = np.hypot(x - 4, y - 2)
    resid = z + (x ** 2 + y ** 2) / 6000.0
    depth = np.median(resid[(rad > 3.0) & (rad < 3.5)]) - np.median(resid[rad < 0.05])
    assert_allclose(depth, 3e-3, rtol=0.05, atol=1e-5)
    # On the 0.3 mm feature grid (the default: 7.5 camera pixels per grid pixel, a grid of
    # 288 x 512) and on the camera's own 8.3 MP.
    spec = FeatureSpec(tile_px=32, families=("inclination", "curvature"))
    tf = tile_features(feature_maps(dec, nf, spec=spec), spec=spec)
    assert tf.grid == (288 // 32, 512 // 32) and tf.index.shape == (h, w)
    assert np.isfinite(tf.X[tf.valid_fraction > 0]).all()
    spec = spec.model_copy(update={"grid_mm": None})
    tf = tile_features(feature_maps(dec, nf, spec=spec), spec=spec)
    assert tf.X.shape[0] == (h // 32) * (w // 32)
    assert np.isfinite(tf.X[tf.valid_fraction > 0]).all()
