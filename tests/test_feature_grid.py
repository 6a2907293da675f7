"""The canonical feature grid (features._canonical, FEATURES_VERSION 3): one part seen at four
camera scales gives the same features.

Truth is analytic: a part's height (a Gaussian dent on a gentle saddle) sampled at the
pixel centres of cameras of 0.05, 0.1, 0.2 and 0.4 mm per pixel over the same 40 x 30 mm.
"""

from __future__ import annotations

import types

import numpy as np
import pytest

from defectkit.features import FeatureSpec, feature_maps, tile_features
from defectkit.features._canonical import grid_map, tile_layout, to_camera, to_grid

FIELD_MM = (40.0, 30.0)
SCALES = (0.05, 0.1, 0.2, 0.4)
DENT = dict(cx=3.0, cy=-2.0, sigma=1.5, depth=0.005)      # mm; 5 µm deep


# Orange peel: 60 plane waves of 0.8-3 mm wavelength, 0.1 µm RMS, fixed in the part frame,
# so every station sees the same texture (as far as its pixels resolve it).
_rng = np.random.default_rng(5)
_K = 60
_lam, _ang, _PH = _rng.uniform(0.8, 3.0, _K), _rng.uniform(0, np.pi, _K), _rng.uniform(0, 2 * np.pi, _K)
_KX, _KY = 2 * np.pi / _lam * np.cos(_ang), 2 * np.pi / _lam * np.sin(_ang)
_AMP = 1e-4 / np.sqrt(_K / 2)


def _height_slopes(x, y):
    """Height (mm) and its exact slopes: a saddle of 2000 mm radii, a Gaussian dent, peel."""
    r2 = (x - DENT["cx"]) ** 2 + (y - DENT["cy"]) ** 2
    g = -DENT["depth"] * np.exp(-r2 / (2 * DENT["sigma"] ** 2))
    h = (x * x - y * y) / (2 * 2000.0) + g
    hx = x / 2000.0 - g * (x - DENT["cx"]) / DENT["sigma"] ** 2
    hy = -y / 2000.0 - g * (y - DENT["cy"]) / DENT["sigma"] ** 2
    for kx, ky, ph in zip(_KX, _KY, _PH):
        a = kx * x + ky * y + ph
        h = h + _AMP * np.cos(a)
        s = -_AMP * np.sin(a)
        hx, hy = hx + s * kx, hy + s * ky
    return h, hx, hy


def station(px_mm, *, holes=False, seed=0):
    """Decoded-like and normals-like objects of the part seen at ``px_mm`` per pixel."""
    W, H = int(round(FIELD_MM[0] / px_mm)), int(round(FIELD_MM[1] / px_mm))
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    x = (u + 0.5) * px_mm - FIELD_MM[0] / 2
    y = (v + 0.5) * px_mm - FIELD_MM[1] / 2
    h, hx, hy = _height_slopes(x, y)
    valid = np.ones((H, W), bool)
    if holes:
        valid[(np.abs(x + 10) < 2.0) & (np.abs(y - 5) < 1.5)] = False      # a 4 x 3 mm hole
    slopes = np.stack([hx, hy], -1)
    slopes[~valid] = np.nan
    refl = 0.6 + 0.0 * x
    refl[(np.abs(x - 12) < 1.0) & (np.abs(y + 6) < 1.0)] = 0.3              # a 2 x 2 mm matte spot
    mod = np.stack([refl * 0.5, refl * 0.5], -1)
    frame = types.SimpleNamespace(to_part=lambda p: np.asarray(p))
    nf = types.SimpleNamespace(valid=valid, slopes=slopes, position=np.stack([x, y, h], -1), frame=frame)
    return types.SimpleNamespace(reflectance=refl, modulation=mod), nf


def test_to_grid_averages_a_linear_field_exactly():
    H, W, fp = 300, 400, 0.05
    gm = grid_map((H, W), 1.0 / fp, 0.3)
    assert gm.grid_shape == (50, 67) and not gm.identity
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    f = 2.0 + 0.01 * u - 0.03 * v
    mask = np.ones((H, W), bool)
    mask[100:140, 200:260] = False
    f_bad = np.where(mask, f, 1e9)                          # what is masked never leaks in
    (g,), gmask = to_grid(gm, (f_bad,), mask)
    sy, sx = gm.scale
    gv, gu = np.mgrid[0:50, 0:67].astype(np.float64)
    expect = 2.0 + 0.01 * ((gu + 0.5) * sx - 0.5) - 0.03 * ((gv + 0.5) * sy - 0.5)
    full = gmask.copy()
    full[15:25, 31:45] = False                              # cells touching the hole average fewer pixels
    # cv2's area weights are single precision: cell centres are exact to ~0.003 px.
    np.testing.assert_allclose(g[full], expect[full], rtol=1e-6, atol=1e-4)
    assert not gmask[18:22, 35:42].any() and gmask.mean() > 0.95
    assert np.isnan(g[~gmask]).all()
    back = to_camera(gm, g)
    inner = np.zeros((H, W), bool)
    inner[10:-10, 10:-10] = True
    inner[80:160, 180:280] = False
    np.testing.assert_allclose(back[inner], f[inner], rtol=1e-6, atol=1e-4)


def test_identity_grid_and_camera_tiles_partition_the_frame():
    gm = grid_map((96, 128), 1 / 0.3, 0.3)
    assert gm.identity
    gm = grid_map((357, 449), 1 / 0.07, 0.3)
    gidx, cidx, grid, boxes = tile_layout(gm, 16)
    assert gidx.shape == gm.grid_shape and cidx.shape == (357, 449)
    ny, nx = grid
    assert np.bincount(cidx.ravel(), minlength=ny * nx).min() > 0
    for t in (0, nx - 1, ny * nx - 1, (ny // 2) * nx + nx // 2):
        u0, v0, u1, v1 = boxes[t]
        assert (cidx[v0:v1, u0:u1] == t).all() and (cidx == t).sum() == (u1 - u0) * (v1 - v0)


@pytest.fixture(scope="module")
def four_stations():
    spec = FeatureSpec()
    out = {}
    for s in SCALES:
        dec, nf = station(s, holes=True)
        fm = feature_maps(dec, nf, spec=spec)
        out[s] = (fm, tile_features(fm, spec=spec), nf)
    return out


def test_four_scales_share_one_grid(four_stations):
    shapes = {s: fm.mask.shape for s, (fm, _, _) in four_stations.items()}
    assert len(set(shapes.values())) == 1, shapes
    for s, (fm, tf, nf) in four_stations.items():
        assert fm.grid.footprint_mm == pytest.approx(s, rel=1e-9)
        assert tf.index.shape == nf.valid.shape and tf.tile_area_px == pytest.approx((16 * 0.3 / s) ** 2, rel=0.02)


# (map, tolerance, stations): the finest station is the reference. The 0.4 mm camera
# resolves neither the 0.8 mm peel (its Nyquist wavelength is 0.8 mm) nor therefore the
# unsmoothed curvature and the inclination's peel; the smoothed scales it does.
@pytest.mark.parametrize("key, tol, scales", [
    ("curv_s0", 0.06, (0.1, 0.2)), ("curv_s0.5", 0.03, SCALES[1:]), ("curv_s1.2", 0.04, SCALES[1:]),
    ("incl_dev", 0.06, (0.1, 0.2)), ("reflectance", 0.02, SCALES[1:])])
def test_physical_maps_agree_across_scales(four_stations, key, tol, scales):
    """The raw maps (1/mm, rad, fraction) on the grid agree with the finest station's to
    ``tol`` of the map's peak deviation from its median (99th percentile), away from the
    hole and the border."""
    ref = four_stations[0.05][0].raw[key]
    core = np.isfinite(ref)
    core[:8], core[-8:], core[:, :8], core[:, -8:] = False, False, False, False
    med = np.nanmedian(ref[core])
    peak = np.nanmax(np.abs(ref[core] - med))
    assert peak > 0
    for s in scales:
        m = four_stations[s][0].raw[key]
        ok = core & np.isfinite(m)
        assert ok.sum() >= 0.97 * core.sum()
        err = np.abs(m[ok] - ref[ok])
        assert np.percentile(err, 99) <= tol * peak + 1e-12, (s, float(np.percentile(err, 99) / peak))


def test_tile_features_follow_the_surface_not_the_camera(four_stations):
    """Every tile feature that varies over the part (texture families included) correlates
    with the finest station's over the full tiles at 0.1 and 0.2 mm per pixel."""
    tf0 = four_stations[0.05][1]
    ok = tf0.valid_fraction > 0.9
    for s in (0.1, 0.2):
        X = four_stations[s][1].X
        for i, name in enumerate(tf0.names):
            a, b = tf0.X[ok, i], X[ok, i]
            if np.std(a) > 1e-9:
                r = np.corrcoef(a, b)[0, 1]
                assert r >= 0.6, (s, name, r)


def test_the_dent_tile_stands_out_at_every_scale(four_stations):
    """The tile holding the dent scores the largest curvature at every scale: same tile, and
    its ``curv_s0.5_min`` z-score agrees within 15 % of the finest station's."""
    vals = {}
    for s, (fm, tf, nf) in four_stations.items():
        j = tf.names.index("curv_s0.5_min")
        xy = nf.position[..., :2]
        d = np.hypot(xy[..., 0] - DENT["cx"], xy[..., 1] - DENT["cy"])
        t_dent = tf.index.ravel()[np.argmin(d)]
        col = np.abs(tf.X[:, j])
        assert np.argmax(col) == t_dent, s
        vals[s] = tf.X[t_dent, j]
    ref = vals[0.05]
    for s, v in vals.items():
        assert v == pytest.approx(ref, rel=0.15, abs=0.5), vals


def test_accepted_footprints_of_a_grid_model():
    """A canonical-grid model judges finer cameras down to grid / 6.5; a camera-pixel model
    only the fitted range x 1.5 either side."""
    from defectkit.checks import MAX_GRID_DOWNSAMPLE, SCALE_MARGIN, accepted_pixel_mm

    lo, hi = accepted_pixel_mm((0.1, 0.6), 0.3)
    assert lo == pytest.approx(0.3 / MAX_GRID_DOWNSAMPLE, rel=1e-12) and lo < 0.05
    assert hi == pytest.approx(0.6 * SCALE_MARGIN, rel=1e-12)
    assert accepted_pixel_mm((0.24, 0.35), None) == pytest.approx((0.24 / 1.5, 0.35 * 1.5), rel=1e-12)
    # A grid model fitted finer than grid / 6.5 keeps its own lower bound.
    assert accepted_pixel_mm((0.03, 0.1), 0.3)[0] == pytest.approx(0.02, rel=1e-12)


def test_check_scale_refuses_outside_and_names_both_ranges():
    from defectkit._errors import CannotJudge
    from defectkit.checks import check_scale

    card = types.SimpleNamespace(name="m", pixel_mm=(0.1, 0.6), feature_spec={"grid_mm": 0.3})
    check_scale(card, 0.05)
    check_scale(card, 0.85)
    for fp in (0.04, 0.95):
        with pytest.raises(CannotJudge, match=r"fitted at 0.1-0.6 mm per pixel and judges 0.0462-0.9 mm"):
            check_scale(card, fp)


def test_distribution_draws_footprints_log_uniformly():
    from defectkit.synth.dataset import Distribution, sample_scene

    d = Distribution()
    fields = np.array([sample_scene(d, 7, i).camera.field_mm for i in range(400)])
    fp = fields / d.width
    assert fp.min() >= 0.1 and fp.max() <= 0.6
    # log-uniform: the median footprint is the geometric mean of the ends
    assert np.median(fp) == pytest.approx(np.sqrt(0.1 * 0.6), rel=0.08)
    # A file that states field_mm alone keeps it.
    d2 = Distribution.model_validate({"field_mm": [30.0, 32.0]})
    assert d2.pixel_mm is None and 30.0 <= sample_scene(d2, 7, 0).camera.field_mm <= 32.0
    with pytest.raises(Exception, match="pixel_mm"):
        Distribution.model_validate({"pixel_mm": [0.0, 0.2]})


@pytest.mark.parametrize("part_frame", [False, True])
def test_fused_camera_pass_is_the_numpy_path(part_frame, monkeypatch):
    """``feature_maps`` on the canonical grid through its compiled camera pass against the
    numpy path it replaced (masks, ``to_part``, ``np.fmin.reduce`` of the modulation,
    ``to_grid``): fields with holes, NaN slopes and one-axis modulation, seen at 0.05 and
    0.08 mm per pixel; a rotated ``PartFrame`` (the kernel's own transform) and a frame
    with only ``to_part``. Every map's NaN pattern is equal, the values within 1e-9 of
    the map's scale (rounding of the part-frame transform), and so are the tile features."""
    import sys
    from pathlib import Path

    from defectkit.features import _extraction
    from defectkit.geometry import PartFrame

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from test_speed_equivalence import make_field

    spec = FeatureSpec()
    for H, W, px_mm, seed in ((300, 400, 0.05, 3), (357, 449, 0.08, 2)):
        dec, nf = make_field(H, W, px_mm, seed)
        if part_frame:
            c, s = np.cos(0.3), np.sin(0.3)
            R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            o = np.array([1.5, -2.0, 300.0])
            cam = nf.position @ R.T + o                  # camera-frame points of the same part
            nf = types.SimpleNamespace(valid=nf.valid, slopes=nf.slopes, position=cam, frame=PartFrame(o, R))
        new = feature_maps(dec, nf, spec=spec)
        assert new.grid is not None and not new.grid.identity
        with monkeypatch.context() as m:
            m.setattr(_extraction, "_on_grid_fused", lambda *a: None)
            old = feature_maps(dec, nf, spec=spec)
        np.testing.assert_array_equal(new.mask, old.mask)
        assert new.maps.keys() == old.maps.keys() and new.raw.keys() == old.raw.keys()
        for d in ("maps", "raw"):
            for k, b in getattr(old, d).items():
                a = getattr(new, d)[k]
                np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
                scale = float(np.nanmedian(np.abs(b))) or 1.0
                np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * scale, err_msg=f"{d}[{k}]")
        tn, to = tile_features(new, spec=spec), tile_features(old, spec=spec)
        np.testing.assert_allclose(tn.X, to.X, rtol=1e-9, atol=1e-9)
