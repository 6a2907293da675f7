"""Hard cases across the pipeline: bounded, flagged behaviour, never a silent pass.

Each case checks the two invariants every stage promises: no NaN escapes a valid mask,
and a field that cannot be judged says so (reason codes, ``error``), never ``pass``.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

import defectkit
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


def _chain(cap):
    """decode -> normals -> features; returns what each stage gave (or raised)."""
    dec = defectkit.decode(cap)
    _no_nan_in_valid(dec)
    if dec.valid.sum() < 10:
        return dec, None, None
    nf = normals_from_decoded(cap, dec)
    assert np.isfinite(nf.normal[nf.valid]).all() and np.isfinite(nf.height[nf.valid]).all()
    spec = FeatureSpec(tile_px=16)
    tf = extract(dec, nf, spec=spec)
    assert np.isfinite(tf.X).all()
    return dec, nf, tf


def test_low_modulation():
    cap = render(_scene(material={"albedo": 0.01}, sensor={"read_noise_dn": 1.0})).capture
    dec = defectkit.decode(cap)
    _no_nan_in_valid(dec)
    assert dec.valid.mean() < 0.05 and set(np.unique(dec.reason)) <= {0, 1, 2, 4}
    assert defectkit.inspect(cap).verdict == "error"


def test_saturation():
    cap = render(_scene(sensor={"full_well_dn": 2000.0})).capture
    dec = defectkit.decode(cap)
    _no_nan_in_valid(dec)
    assert (dec.reason == 3).mean() > 0.5
    assert defectkit.inspect(cap).verdict == "error"


def test_uncorrected_gamma():
    """The screen's gamma is stated and not pre-compensated: modelled, not a bias."""
    cap = render(_scene(screen={"gamma": 2.2}, sensor={"bit_depth": 12, "full_well_dn": 3000.0})).capture
    dec = defectkit.decode(cap)
    _no_nan_in_valid(dec)
    assert dec.valid.mean() > 0.95
    assert np.sqrt(np.nanmean((dec.screen_xy - cap.truth.screen_xy) ** 2)) < 0.1


def test_fringes_near_nyquist():
    """A 2.2 camera-px fringe: either decoded right or flagged, never wrong and valid."""
    cap = render(_scene(sequence={"periods_px": [2048, 256, 32, 8], "steps": 4})).capture
    dec = defectkit.decode(cap)
    _no_nan_in_valid(dec)
    err = np.abs(dec.screen_xy - cap.truth.screen_xy)[dec.valid]
    assert err.size == 0 or np.max(err) < 2.0


def test_non_integrable_and_twenty_degree_noise():
    rng = np.random.default_rng(0)
    h, w = 64, 80
    y, x = np.mgrid[0:h, 0:w].astype(float)
    gx = 0.01 * x + np.tan(np.deg2rad(rng.uniform(-20, 20, (h, w))))
    gy = 0.02 * y + np.tan(np.deg2rad(rng.uniform(-20, 20, (h, w))))
    gx[20:30, 20:30] += 0.5 * (y[20:30, 20:30] - 25)      # curl
    for m in ("dct", "lsq", "fem", "fc"):
        z, res = integrate(gx, gy, method=m, return_residual=True)
        assert np.isfinite(z).all() and np.isfinite(res).all()
        assert np.abs(z).max() < 100


def test_holes_and_steep_slopes():
    h, w = 64, 80
    y, x = np.mgrid[0:h, 0:w].astype(float)
    mask = np.ones((h, w), bool)
    mask[10:50, 30:34] = False                               # a slot
    mask[rng_holes := np.random.default_rng(1).random((h, w)) < 0.05] = False
    z, res = integrate(np.full((h, w), 8.0), 0.1 * y, mask, method="dct", return_residual=True)
    assert np.isfinite(z[mask]).all() and np.isnan(z[~mask]).all()
    del rng_holes


def test_constant_and_tiny_tiles():
    cap = render(_scene(camera={"width": 48, "height": 32})).capture
    dec, nf, tf = _chain(cap)
    assert tf is not None and tf.X.shape[0] == (32 // 16) * (48 // 16)
    with pytest.raises(defectkit.InputError, match="tile_px"):
        extract(dec, nf, spec=FeatureSpec(tile_px=64))


def test_float32_against_float64():
    cap = render(_scene(sensor={"bit_depth": 16, "full_well_dn": 40000.0, "e_per_dn": None, "read_noise_dn": 0.0,
                                "black_dn": 100.0})).capture
    a = defectkit.decode(cap, precision=np.float32)
    b = defectkit.decode(cap, precision=np.float64)
    assert np.array_equal(a.valid, b.valid)
    assert np.nanmax(np.abs(a.screen_xy - b.screen_xy)) < 1e-4


def test_one_pixel_image():
    seq = phase_sequence((1024, 32), steps=4)
    cap = capture_from_screen_xy(np.array([[[300.25, 200.5]]]), seq, camera=default_camera(1, 1),
                                 screen=default_screen(), sensor=Sensor(bit_depth=16, full_well_dn=40000.0,
                                                                        e_per_dn=None, read_noise_dn=0.0),
                                 noise=False)
    dec = defectkit.decode(cap)
    assert dec.valid.all()
    assert abs(dec.screen_xy[0, 0, 0] - 300.25) < 1e-3
    assert defectkit.inspect(cap).verdict == "error"     # no prior: cannot be judged


def test_all_invalid_field():
    cap = render(_scene()).capture
    dark = defectkit.Capture(frames=np.zeros_like(cap.frames), meta=cap.meta)
    dec = defectkit.decode(dark)
    assert not dec.valid.any() and (dec.reason == 1).all()
    with pytest.raises(defectkit.InputError, match="no valid pixel"):
        normals_from_decoded(dark, dec)
    assert defectkit.inspect(dark).verdict == "error"


@pytest.mark.slow
def test_4k_image_decodes_within_memory():
    """A 3840 x 2160 (4k UHD) camera: decoding is blockwise, so its peak memory stays a
    small multiple of the frame stack, and the result is as exact as at small sizes."""
    import tracemalloc

    w, h = 3840, 2160
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    xy = np.stack([40 + 0.45 * u, 20 + 0.45 * v], -1).astype(np.float64)
    seq = phase_sequence((2048, 64), steps=4, axes=("x", "y"))
    cap = capture_from_screen_xy(xy, seq, camera=default_camera(w, h), screen=default_screen((1920, 1080)),
                                 sensor=Sensor(bit_depth=8, full_well_dn=200.0, read_noise_dn=0.8), rng=0)
    stack_mb = cap.frames.nbytes / 2 ** 20
    tracemalloc.start()
    dec = defectkit.decode(cap)
    peak_mb = tracemalloc.get_traced_memory()[1] / 2 ** 20
    tracemalloc.stop()
    _no_nan_in_valid(dec)
    assert dec.valid.mean() > 0.99
    # The outputs alone are ~20 float64/float32 values per pixel (~650 MB at 8.3 MP);
    # the blockwise fit must not add a float copy of the whole stack on top.
    out_mb = sum(getattr(dec, k).nbytes for k in ("screen_xy", "sigma_xy", "valid", "reason")) / 2 ** 20
    assert peak_mb < out_mb + 4 * stack_mb + 1500, (peak_mb, out_mb, stack_mb)
    e = dec.screen_xy - xy
    assert_allclose(np.sqrt(np.nanmean(e ** 2, axis=(0, 1))), np.sqrt(np.nanmean(dec.sigma_xy ** 2, axis=(0, 1))),
                    rtol=0.1, atol=1e-3)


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
    spec = FeatureSpec(tile_px=32, families=("inclination", "curvature"))
    tf = tile_features(feature_maps(dec, nf, spec=spec), spec=spec)
    assert tf.X.shape[0] == (h // 32) * (w // 32)
    assert np.isfinite(tf.X[tf.valid_fraction > 0]).all()
