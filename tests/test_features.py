"""Features against analytic truth, scikit-image, and the scikit-learn contract."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest
from numpy.testing import assert_allclose
from sklearn.utils.estimator_checks import parametrize_with_checks

import defectkit
from defectkit.features import (
    FamilySelector,
    FeatureSpec,
    ReferenceDistance,
    ReferencePattern,
    RobustZScaler,
    ar_residual,
    curvature,
    extract,
    feature_maps,
    fit_ar,
    glcm_properties,
    glcm_tiles,
    inclination,
    lbp_histograms,
    local_contrast,
    local_energy,
    ring_descriptor,
    robust_z,
)
from defectkit.features import GLCM_PROPERTIES
from defectkit.synth.surfaces import Cylinder, GaussianDent, Plane, Saddle, Sphere


def part_grid(h=80, w=100, dx=0.2):
    v, u = np.mgrid[0:h, 0:w].astype(float)
    return np.stack([(u - w / 2) * dx, -(v - h / 2) * dx], -1)      # part y up, as seen


def slopes_of(surface, xy):
    gx, gy = surface.gradient(xy[..., 0], xy[..., 1])
    return np.stack([gx, gy], -1)


# ---------------------------------------------------------------------------- curvature

@pytest.mark.parametrize("R", [100.0, 800.0])
def test_sphere_curvature(R):
    xy = part_grid()
    c = curvature(slopes_of(Sphere(R), xy), xy=xy)
    assert_allclose(c.mean[5:-5, 5:-5], 1 / R, rtol=1e-4, atol=0)
    assert_allclose(c.gaussian[5:-5, 5:-5], 1 / R ** 2, rtol=1e-4, atol=0)
    concave = curvature(slopes_of(Sphere(R, concave=True), xy), xy=xy)
    assert_allclose(concave.mean[5:-5, 5:-5], -1 / R, rtol=1e-4, atol=0)


def test_cylinder_principal_curvatures():
    xy = part_grid()
    c = curvature(slopes_of(Cylinder(50.0), xy), xy=xy)
    assert_allclose(c.k1[5:-5, 5:-5], 1 / 50.0, rtol=1e-3, atol=0)
    assert_allclose(c.k2[5:-5, 5:-5], 0.0, rtol=0, atol=1e-9)
    assert_allclose(c.mean[5:-5, 5:-5], 0.5 / 50.0, rtol=1e-3, atol=0)


def test_saddle_has_negative_gaussian_curvature():
    xy = part_grid()
    c = curvature(slopes_of(Saddle(80.0), xy), xy=xy)
    assert_allclose(c.gaussian[40, 50], -1 / 80.0 ** 2, rtol=1e-3, atol=0)
    assert np.all(c.gaussian[30:50, 40:60] < 0)
    assert_allclose(c.mean[40, 50], 0.0, rtol=0, atol=1e-9)


def test_mm_scaling_and_non_uniform_grid():
    """The same surface on grids of 0.1 and 0.3 mm, and on a distorted grid: same 1/mm."""
    s = Sphere(200.0)
    for xy in (part_grid(dx=0.1), part_grid(dx=0.3)):
        assert_allclose(np.nanmedian(curvature(slopes_of(s, xy), xy=xy).mean), 1 / 200, rtol=1e-4, atol=0)
    xy = part_grid(dx=0.2)
    warped = xy * (1 + 0.002 * xy[..., :1]) + 0.01 * xy[..., ::-1] ** 2 / 10   # keystone-like, smooth
    c = curvature(slopes_of(s, warped), xy=warped)
    assert_allclose(np.nanmedian(c.mean), 1 / 200, rtol=2e-3, atol=0)
    # A uniform spacing gives the same as the equivalent xy grid.
    dx = 0.2
    cu = curvature(slopes_of(s, xy), spacing=(dx, -dx))
    assert_allclose(cu.mean, curvature(slopes_of(s, xy), xy=xy).mean, rtol=1e-9, atol=1e-12)


def test_curvature_of_decoded_capture():
    """Through decode and normals, the part-frame footprint gives 1/R in 1/mm."""
    from defectkit.geometry import normals_from_decoded
    from defectkit.patterns import phase_sequence
    from defectkit.sensor import Sensor
    from defectkit.synth.analytic import render_mirror
    from defectkit.synth.station import mirror_station

    st = mirror_station(128, 96)
    sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=None, read_noise_dn=1.0)
    cap = render_mirror(st, Sphere(500.0), phase_sequence((2048, 256, 32), steps=8), sensor=sensor, rng=1)
    nf = normals_from_decoded(cap, defectkit.decode(cap))
    xy = nf.frame.to_part(nf.position)[..., :2]
    c = curvature(nf.slopes, xy=xy, mask=nf.valid, sigma_mm=1.0)
    assert_allclose(np.nanmedian(c.mean), 1 / 500.0, rtol=0.02, atol=0)


def test_constant_nan_and_masked_inputs():
    xy = part_grid()
    flat = curvature(np.zeros(xy.shape), xy=xy)
    assert_allclose(flat.mean, 0.0, rtol=0, atol=1e-15)
    sl = slopes_of(Sphere(100.0), xy)
    sl[20:30, 20:30] = np.nan
    mask = np.ones(xy.shape[:2], bool)
    mask[:, :10] = False
    c = curvature(sl, xy=xy, mask=mask, sigma_mm=0.5)
    ok = mask & np.isfinite(sl).all(-1)
    assert np.isnan(c.mean[~ok]).all()
    # Smoothing never leaks NaN into valid pixels; derivatives next to holes stay finite.
    assert np.isfinite(c.mean[ok]).mean() > 0.99
    assert_allclose(robust_z(np.full((5, 5), 3.0)), 0.0, rtol=0, atol=0)
    assert np.isnan(robust_z(np.full((3, 3), np.nan))).all()


@pytest.mark.parametrize("call, field", [
    (lambda sl, m: curvature(sl, mask=m, spacing=(1.0, 1.0)), "mask"),
    (lambda sl, m: inclination(sl, mask=m), "mask"),
    (lambda sl, m: fit_ar(sl[..., 0], m), "mask"),
    (lambda sl, m: local_contrast(sl[..., 0], m), "mask"),
    (lambda sl, m: curvature(sl[..., 0], spacing=(1.0, 1.0)), "slopes"),
    (lambda sl, m: fit_ar(sl, None), "field"),
])
def test_inputs_are_checked_in_one_place(call, field):
    """Every family validates through ``defectkit._validation``: one line naming the argument."""
    sl = np.zeros((12, 10, 2))
    with pytest.raises(defectkit.InputError) as err:
        call(sl, np.ones((12, 9), bool))
    assert err.value.source == field and err.value.field == "shape"
    assert "\n" not in str(err.value)


def test_robust_z_is_the_robust_scaler_of_one_column():
    """The dense maps and the tile pipeline share one robust-scale kernel."""
    f = np.random.default_rng(5).standard_t(3, size=(20, 30))
    mask = np.ones(f.shape, bool)
    mask[:, :4] = False
    col = f[mask].reshape(-1, 1)
    z = RobustZScaler().fit(col).transform(f.reshape(-1, 1)).reshape(f.shape)
    assert_allclose(robust_z(f, mask)[mask], z[mask], rtol=1e-12, atol=1e-12)
    assert np.isnan(robust_z(f, mask)[~mask]).all()


def test_median_and_mad_equal_numpy_exactly():
    """The narrowed selection behind robust_z gives np.median's values exactly: odd and
    even sizes around the narrowing threshold, ties, sorted and reversed input, heavy tails."""
    from defectkit.features._utils import _NARROW_MIN, MAD_TO_SIGMA, _median_mad_flat

    rng = np.random.default_rng(11)
    for n in (1, 2, 3, _NARROW_MIN - 1, _NARROW_MIN, _NARROW_MIN + 1, 200_001, 200_002):
        for x in (rng.standard_normal(n), rng.integers(0, 3, n).astype(float), np.sort(rng.standard_normal(n)),
                  np.sort(rng.standard_normal(n))[::-1].copy(), np.full(n, 2.5), rng.standard_cauchy(n),
                  np.concatenate([np.zeros(n - n // 3), rng.standard_normal(n // 3)])):
            med = np.median(x)
            got = _median_mad_flat(x.copy(), overwrite=True)
            assert got == (med, MAD_TO_SIGMA * np.median(np.abs(x - med))), n


def test_inclination_highpass_separates_waviness():
    xy = part_grid(120, 160, 0.1)
    wavy = Plane(0.01, 0.0) + GaussianDent((0.0, 0.0), 0.3, 2.0)
    gx, gy = wavy.gradient(xy[..., 0], xy[..., 1])
    # add a long waviness (period 40 mm) to the slopes
    gx = gx + 2e-4 * np.cos(2 * np.pi * xy[..., 0] / 40.0)
    inc = inclination(np.stack([gx, gy], -1), xy=xy, highpass_mm=1.0)
    assert_allclose(np.nanmedian(inc.magnitude), np.arctan(0.01), rtol=0.05, atol=0)
    far = np.hypot(xy[..., 0], xy[..., 1]) > 3.0
    near = np.hypot(xy[..., 0], xy[..., 1]) < 0.5
    assert np.nanmax(inc.deviation_magnitude[far & (np.abs(xy[..., 0]) < 6)]) < 2e-5
    assert np.nanmax(inc.deviation_magnitude[near]) > 1e-3


# ---------------------------------------------------------------------------- AR

def ar_texture(h, w, coef, sigma, rng):
    e = rng.normal(0, sigma, (h, w))
    x = np.zeros((h, w))
    a, b, c = coef
    for i in range(1, h):
        row = x[i]
        up = x[i - 1]
        for j in range(1, w):
            row[j] = a * row[j - 1] + b * up[j] + c * up[j - 1] + e[i, j]
    return x


def test_ar_residual_energy_equals_driving_noise():
    rng = np.random.default_rng(0)
    x = ar_texture(160, 160, (0.5, 0.4, -0.2), 0.5, rng)
    model = fit_ar(x[20:, 20:], max_order=2, kind="causal")
    assert model.order == 1                      # BIC picks the generating order
    res = ar_residual(x[20:, 20:], model)
    assert_allclose(np.nanmean(res ** 2), 0.25, rtol=0.05, atol=0)
    assert_allclose(np.nanmedian(local_energy(res)), 0.25, rtol=0.15, atol=0)
    assert_allclose(model.noise_var, 0.25, rtol=0.08, atol=0)


def test_ar_flags_inhomogeneity_and_constant_region():
    rng = np.random.default_rng(1)
    x = ar_texture(120, 120, (0.5, 0.4, -0.2), 0.5, rng)
    spot = x.copy()
    spot[60, 60] += 4.0                           # a pit: no neighbour predicts it
    model = fit_ar(spot, max_order=1, kind="noncausal")
    res = ar_residual(spot, model)
    sigma = 1.4826 * np.nanmedian(np.abs(res))
    assert abs(res[60, 60]) > 5 * sigma
    assert np.nanmax(np.abs(np.delete(res.ravel(), 60 * 120 + 60))) < abs(res[60, 60])
    # A 6 x 6 plateau: its interior is predicted well, so the AR energy barely rises, but
    # the contrast feature it is paired with does.
    block = x.copy()
    block[60:66, 60:66] += 4.0
    e_block = local_energy(ar_residual(block, fit_ar(block, max_order=1, kind="noncausal")))
    contrast = local_contrast(block)
    assert np.nanmax(e_block[55:70, 55:70]) < 5 * np.nanmedian(e_block)
    assert np.nanmax(contrast[55:70, 55:70]) > 2.5 * np.nanmedian(contrast)
    const = np.full((40, 40), 2.5)
    m = fit_ar(const, max_order=1)
    assert_allclose(ar_residual(const, m)[1:-1, 1:-1], 0.0, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------- LBP, GLCM

def test_lbp_invariant_to_90_degree_rotation():
    rng = np.random.default_rng(2)
    img = rng.normal(size=(64, 64))
    m = np.ones_like(img, bool)
    h0, _ = lbp_histograms(img, m, 64, radii=(1, 2), resolution=1e-3)
    h1, _ = lbp_histograms(np.rot90(img), m, 64, radii=(1, 2), resolution=1e-3)
    assert_allclose(h0, h1, rtol=0, atol=1e-12)
    assert_allclose(h0.sum(), 2.0, rtol=0, atol=1e-12)          # two radii, each normalised


@pytest.mark.parametrize("shape", [(48, 61), (5, 7), (1, 12), (3, 3), (37, 2)])
def test_lbp_uniform_equals_scikit_image(shape):
    """The LBP (compiled, and the former vectorised numpy passes) is scikit-image's
    ``uniform`` method code for code: integer images with many ties (few levels),
    borders (zero outside), every radius."""
    import cv2
    from scipy.ndimage import binary_erosion
    from skimage.feature import local_binary_pattern

    from defectkit.features._texture import _CROSS, _lbp_uniform_numpy, lbp_uniform

    rng = np.random.default_rng(sum(shape))
    for levels in (2, 3, 40, 32000):
        img = rng.integers(-levels, levels, shape).astype(np.int32)
        for R in (1, 2, 3):
            want = local_binary_pattern(img, 8 * R, R, method="uniform").astype(np.int64)
            np.testing.assert_array_equal(lbp_uniform(img, 8 * R, R), want)
            # The compiled loop against the numpy passes it replaced, code for code.
            np.testing.assert_array_equal(lbp_uniform(img, 8 * R, R), _lbp_uniform_numpy(img, 8 * R, R))
    m = rng.random(shape) > 0.2
    for R in (1, 2, 3):
        ero = cv2.erode(m.view(np.uint8), _CROSS, iterations=R, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        np.testing.assert_array_equal(ero.view(bool), binary_erosion(m, iterations=R, border_value=0))


def test_glcm_equals_scikit_image_on_random_tiles():
    from skimage.feature import graycomatrix, graycoprops

    rng = np.random.default_rng(3)
    L, t = 8, 16
    img = rng.integers(0, L, (48, 64))
    img[:16, :16] = 3                                            # a constant tile
    d, a = (1, 2), (0, np.pi / 4, np.pi / 2, 3 * np.pi / 4)
    P = glcm_tiles(img, t, L, distances=d, angles=a)
    props = glcm_properties(P)
    k = 0
    for ti in range(3):
        for tj in range(4):
            sub = img[ti * t:(ti + 1) * t, tj * t:(tj + 1) * t].astype(np.uint8)
            g = graycomatrix(sub, d, a, levels=L, symmetric=True, normed=True)
            assert_allclose(P[k], g, rtol=0, atol=1e-12)
            for p in GLCM_PROPERTIES:
                assert_allclose(props[p][k], graycoprops(g, p), rtol=1e-10, atol=1e-12)
            k += 1
    assert_allclose(props["correlation"][0], 1.0, rtol=0, atol=0)   # constant tile: defined


# ---------------------------------------------------------------------------- reference matching

def _pattern_maps(surface, xy):
    sl = slopes_of(surface, xy)
    c = curvature(sl, xy=xy, sigma_mm=0.1)
    inc = inclination(sl, xy=xy, highpass_mm=2.0)
    return c.mean, inc.deviation_magnitude


class _Ridge:
    """An elongated emblem-like bump (an ellipse-shaped Gaussian), rotatable."""

    def __init__(self, angle_deg):
        self.a = np.deg2rad(angle_deg)

    def _r(self, x, y):
        c, s = np.cos(self.a), np.sin(self.a)
        return c * x + s * y, -s * x + c * y

    def gradient(self, x, y):
        u, v = self._r(x, y)
        e = 3e-3 * np.exp(-(u ** 2 / (2 * 1.5 ** 2) + v ** 2 / (2 * 0.4 ** 2)))
        gu, gv = -u / 1.5 ** 2 * e, -v / 0.4 ** 2 * e
        c, s = np.cos(self.a), np.sin(self.a)
        return c * gu - s * gv, s * gu + c * gv


def test_reference_matcher_accepts_rotated_pattern_rejects_dent():
    xy = part_grid(120, 120, 0.05)
    ref_c, ref_i = _pattern_maps(_Ridge(0.0), xy)
    ref = ReferencePattern(ring_descriptor(ref_c, ref_i, (0.0, 0.0), xy, radius_mm=2.5))
    rot_c, rot_i = _pattern_maps(_Ridge(30.0), xy)
    d_rot = ref.distance(ring_descriptor(rot_c, rot_i, (0.0, 0.0), xy, radius_mm=2.5))
    dent_c, dent_i = _pattern_maps(GaussianDent((0.0, 0.0), 0.8, 3.0), xy)
    d_dent = ref.distance(ring_descriptor(dent_c, dent_i, (0.0, 0.0), xy, radius_mm=2.5))
    assert ref.matches(ring_descriptor(rot_c, rot_i, (0.0, 0.0), xy, radius_mm=2.5))
    assert not ref.matches(ring_descriptor(dent_c, dent_i, (0.0, 0.0), xy, radius_mm=2.5))
    assert d_dent > 3 * d_rot


# ---------------------------------------------------------------------------- spec, extract

def test_feature_spec_round_trip_and_strictness():
    spec = FeatureSpec(tile_px=16, scales_mm=(0.0, 1.0))
    back = FeatureSpec.model_validate_json(spec.model_dump_json())
    assert back == spec and back.fingerprint() == spec.fingerprint()
    assert FeatureSpec().fingerprint() != spec.fingerprint()
    with pytest.raises(pydantic.ValidationError):
        FeatureSpec(tile_px=16, colour="red")
    with pytest.raises(pydantic.ValidationError):
        FeatureSpec(families=("curvature", "magic"))


@pytest.fixture(scope="module")
def dented_capture():
    from defectkit.geometry import normals_from_decoded
    from defectkit.patterns import phase_sequence
    from defectkit.sensor import Sensor
    from defectkit.synth.analytic import render_mirror
    from defectkit.synth.station import mirror_station

    st = mirror_station(192, 160)
    sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=None, read_noise_dn=1.0)
    cap = render_mirror(st, Sphere(2000.0) + GaussianDent((5.0, 3.0), 0.8, 3.0),
                        phase_sequence((2048, 256, 32), steps=8), sensor=sensor, rng=3)
    dec = defectkit.decode(cap)
    return cap, dec, normals_from_decoded(cap, dec)


def test_extract_finds_the_dent_tile(dented_capture):
    from defectkit.geometry import project_points

    cap, dec, nf = dented_capture
    spec = FeatureSpec()                      # the default: 16 px tiles, the shipped model's spec
    tf = extract(dec, nf, spec=spec)
    assert tf.X.shape == (len(tf.boxes), len(tf.names)) and np.isfinite(tf.X).all()
    assert len(set(tf.names)) == len(tf.names)
    u, v = project_points(cap.camera, nf.frame.to_camera(np.array([5.0, 3.0, 0.0])))
    col = tf.names.index("curv_s0.5_min")
    k = int(np.argmin(tf.X[:, col]))
    u0, v0, u1, v1 = tf.boxes[k]
    assert u0 - 8 <= u <= u1 + 8 and v0 - 8 <= v <= v1 + 8


def test_matched_family_marks_the_dent_tile_and_leaves_the_others_unchanged(dented_capture):
    from defectkit.geometry import project_points

    cap, dec, nf = dented_capture
    spec = FeatureSpec()
    tf = extract(dec, nf, spec=spec)
    without = extract(dec, nf, spec=spec.model_copy(update={"families": spec.families[:-1]}))
    assert spec.families[-1] == "matched" and tf.names[-2:] == ("matched_max", "matched_mean")
    assert tf.names[:-2] == without.names
    assert_allclose(tf.X[:, :-2], without.X, rtol=0, atol=0)
    # The 3 µm dent (sigma 0.8 mm) under the whitened filter: its tile holds the part's
    # largest z, far above the good surface's (a robust z: |N(0,1)| tops out near 4 on
    # a few thousand grid pixels).
    u, v = project_points(cap.camera, nf.frame.to_camera(np.array([5.0, 3.0, 0.0])))
    mx = tf.X[:, tf.names.index("matched_max")]
    k = int(np.argmax(mx))
    u0, v0, u1, v1 = tf.boxes[k]
    assert u0 - 8 <= u <= u1 + 8 and v0 - 8 <= v <= v1 + 8
    # Tiles clear of the dent (centres over two tile widths away) read the good surface: a
    # texture-free sphere whose z-scale is the sensor noise's, so the dent's far tail
    # still reads tens there; the dent's own tile reads over twenty times more.
    c = 0.5 * (tf.boxes[:, :2] + tf.boxes[:, 2:])
    far = (np.hypot(*(c - c[k]).T) > 2.0 * (u1 - u0)) & (tf.valid_fraction > 0.5)
    assert far.sum() >= 10
    assert mx[k] > 100.0 and mx[k] > 20.0 * np.max(mx[far]) and np.median(mx[far]) < 5.0


def test_texture_families_are_relative_to_the_part(dented_capture):
    # Features version 5: AR, LBP and GLCM tile features are each tile's difference from
    # the part's mean judged tile (weighted by valid fraction); every other feature is the
    # absolute one, unchanged.
    from defectkit.features._extraction import REFERENCE_VALID_FRACTION, part_reference

    cap, dec, nf = dented_capture
    spec = FeatureSpec()
    assert spec.relative_to_part == ("ar", "lbp", "glcm")
    rel = extract(dec, nf, spec=spec)
    ab = extract(dec, nf, spec=spec.model_copy(update={"relative_to_part": ()}))
    assert rel.names == ab.names
    tex = np.array([n.startswith(("ar_", "contrast_", "lbp_", "glcm_")) for n in rel.names])
    assert tex.sum() == 3 + (8 + 2) + (16 + 2) + 2 * len(GLCM_PROPERTIES) and (~tex).sum() == 2 + 3 * 4 + 4 + 2
    assert_allclose(rel.X[:, ~tex], ab.X[:, ~tex], rtol=0, atol=0)
    judged = ab.valid_fraction >= REFERENCE_VALID_FRACTION
    assert judged.sum() >= 10
    w = ab.valid_fraction[judged]
    ref = (w[:, None] * ab.X[judged][:, tex]).sum(axis=0) / w.sum()
    assert_allclose(rel.X[:, tex], ab.X[:, tex] - ref, rtol=1e-12, atol=1e-12)
    assert_allclose((w[:, None] * rel.X[judged][:, tex]).sum(axis=0), 0.0, rtol=0, atol=1e-9)
    # The absolute level is far from zero (a uniform LBP share of the part, a GLCM
    # homogeneity): the shift is real, not a no-op.
    assert np.max(np.abs(ref)) > 0.3
    # Edge cases: no tile judged -> the tiles with any valid pixel; none -> no shift.
    X = np.arange(12.0).reshape(4, 3)
    assert_allclose(part_reference(X, np.array([0.1, 0.3, 0.0, 0.0])), [2.25, 3.25, 4.25], rtol=1e-12, atol=0)
    assert_allclose(part_reference(X, np.zeros(4)), [0.0, 0.0, 0.0], rtol=0, atol=0)
    assert_allclose(part_reference(X, np.array([1.0, 0.5, 1.0, 0.0])), [3.0, 4.0, 5.0], rtol=1e-12, atol=0)


def test_localised_score_map_falls_to_the_dent_within_its_tile(dented_capture):
    from defectkit.features import localised_score_map
    from defectkit.geometry import project_points

    cap, dec, nf = dented_capture
    fm = feature_maps(dec, nf, spec=FeatureSpec())
    a = fm.surface_anomaly()
    assert a.shape == dec.valid.shape and np.all((a >= 0) & (a <= 1))
    u, v = (int(round(float(c))) for c in project_points(cap.camera, nf.frame.to_camera(np.array([5.0, 3.0, 0.0]))))
    vv, uu = np.mgrid[0:a.shape[0], 0:a.shape[1]]
    r = np.hypot(uu - u, vv - v)
    # The 3 µm dent (sigma 0.8 mm, ~5 px here) against a texture-free sphere: its ring of
    # largest slope reads near 1, the surface three sigmas and more away near 0.
    assert np.max(a[r < 8]) > 0.95
    # On a textured surface (z of N(0, 1), the robust z's good surface) a defect's z of 30
    # reads tanh(3) = 0.995 and the surface itself tanh(|z| / 10), below 0.33 for |z| < 3.4.
    rng = np.random.default_rng(0)
    zi, zc = rng.standard_normal((2, 60, 80))
    zi[20:24, 30:34] = 30.0
    zc[40:42, 10:12] = -30.0
    zc[0, 0] = zi[0, 0] = np.nan
    syn = type(fm)(maps={"incl_dev": zi, "curvedness_s0": 50 + zc, "curvedness_s0.5": zc}, raw={},
                   mask=np.ones((60, 80), bool))
    sa = syn.surface_anomaly()
    expect = np.tanh(np.fmax(np.abs(zi), np.abs(zc)) / 10.0)
    expect[0, 0] = 1.0
    assert_allclose(sa, expect, rtol=1e-12, atol=0)
    assert np.all(sa[20:24, 30:34] > 0.99) and np.all(sa[40:42, 10:12] > 0.99)
    assert np.quantile(sa[30:, 40:], 0.99) < 0.33
    # The map never exceeds the tile's score; +inf and NaN tiles stay as they are; where
    # no normal exists the tile's score is kept.
    t = np.full(a.shape, 0.7)
    t[:10] = np.inf
    t[10:20] = np.nan
    loc = localised_score_map(t, fm)
    assert np.isinf(loc[:10]).all() and np.isnan(loc[10:20]).all()
    assert np.all(loc[20:] <= 0.7) and np.all(loc[20:] >= 0)
    assert_allclose(loc[20:], 0.7 * a[20:], rtol=1e-12, atol=0)
    holes = ~np.isfinite(fm.on_camera("incl_dev")) & ~np.isfinite(fm.on_camera("curvedness_s0.5"))
    inner = holes.copy()
    inner[:25] = False
    if inner.any():
        assert np.all(a[inner] > 0.99)


def test_a_card_recorded_before_a_new_spec_field_still_loads(tmp_path):
    import json
    import shutil

    from defectkit.classifiers import default_model_dir, load
    from defectkit.features._extraction import spec_fingerprint

    d = tmp_path / "m"
    shutil.copytree(default_model_dir(), d)
    card = json.loads((d / "model.json").read_text())
    card["feature_spec"].pop("matched_sigmas_mm", None)          # as version 3's first cards wrote it
    card["feature_spec"]["families"] = [f for f in card["feature_spec"]["families"] if f != "matched"]
    card["feature_spec_sha256"] = spec_fingerprint(card["feature_spec"])
    (d / "model.json").write_text(json.dumps(card))
    m = load(d)
    assert "matched" not in m.spec.families and m.spec.matched_sigmas_mm == FeatureSpec().matched_sigmas_mm
    card["feature_spec"]["tile_px"] = 8                           # the spec edited, its hash not
    (d / "model.json").write_text(json.dumps(card))
    with pytest.raises(defectkit.InputError, match="feature_spec_sha256"):
        load(d)


def test_extract_families_and_masked_field(dented_capture):
    cap, dec, nf = dented_capture
    spec = FeatureSpec(tile_px=32, families=("curvature", "glcm"))
    nf2 = type(nf)(**{**nf.__dict__, "valid": nf.valid & (np.arange(nf.valid.shape[1])[None] > 100)})
    tf = extract(dec, nf2, spec=spec)
    assert all(n.startswith(("curv", "glcm")) for n in tf.names)
    assert np.isfinite(tf.X).all()
    empty = tf.valid_fraction == 0
    assert empty.any() and np.all(tf.X[empty][:, [i for i, n in enumerate(tf.names) if n.startswith("curv")]] == 0)
    fm = feature_maps(dec, nf2, spec=spec)
    # On the feature grid and brought back to the camera: nothing left of the masked band.
    assert np.isnan(fm.on_camera("curv_s0")[:, :95]).all() and np.isfinite(fm.on_camera("curv_s0")[:, 110:]).mean() > 0.9
    cam = feature_maps(dec, nf2, spec=spec.model_copy(update={"grid_mm": None}))
    assert np.isnan(cam.maps["curv_s0"][:, :101]).all() and cam.grid is None


@parametrize_with_checks([RobustZScaler(), FamilySelector(), ReferenceDistance(), ReferenceDistance(metric="rbf", trim=0.0)])
def test_sklearn_contract(estimator, check):
    check(estimator)


def test_reference_distance_orders_outliers():
    rng = np.random.default_rng(4)
    good = rng.normal(size=(300, 5))
    est = ReferenceDistance(metric="rbf").fit(good)
    d_good = est.transform(rng.normal(size=(50, 5)))
    d_bad = est.transform(rng.normal(size=(50, 5)) + 6.0)
    assert d_bad.min() > d_good.max()
