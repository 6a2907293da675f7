"""The feature speed-ups keep every feature of FEATURES_VERSION 2, which version 3 computes
unchanged on the camera pixels (``FeatureSpec(grid_mm=None, families=V2_FAMILIES, relative_to_part=())``; version 3's default resamples
onto its canonical grid first, ``tests/test_feature_grid.py``).

``tests/data/features_v2_reference.npz`` holds the tile feature matrices and samples of
every dense map (z-score and raw) computed by the version-2 code as it stood at main
d3f3e66, before any speed-up, on the fixed synthetic fields below (a few hundred kpx each,
non-uniform footprint, holes, NaN slopes, one-axis modulation). Every value must agree to
1e-9 relative (or 1e-9 of the column's robust scale). Regenerate it only together with a
FEATURES_VERSION bump: ``python -P tests/test_speed_equivalence.py --write``.
"""

from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np
import pytest

REF = Path(__file__).parent / "data" / "features_v2_reference.npz"
# (H, W, mm per px, seed): border tiles ragged in the second; the third at a finer
# footprint, so the 1.2 mm scale runs undecimated-adjacent widths.
FIELDS = ((480, 640, 0.08, 1), (357, 449, 0.079, 2), (300, 400, 0.05, 3))
N_SAMPLES = 3000


def _smooth_noise(rng, shape, sigma):
    from scipy.ndimage import gaussian_filter
    return gaussian_filter(rng.standard_normal(shape), sigma)


def make_field(H, W, px_mm, seed):
    """A decoded-like and a normals-like object: orange peel, a dent, a scratch, holes."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    # A mildly perspective, sheared footprint (x, y in mm).
    x = px_mm * (u + 0.02 * u * v / H + 0.3 * np.sin(v / 50.0))
    y = px_mm * (v * (1.0 + 0.05 * u / W) + 0.1 * u)
    z = 0.001 * np.sin(x / 3.0) * np.cos(y / 4.0)
    pos = np.stack([x, y, z], -1)
    h = 2e-4 * _smooth_noise(rng, (H, W), 3.0) + 3e-4 * _smooth_noise(rng, (H, W), 12.0)
    cx, cy = x[H // 2, W // 3], y[H // 2, W // 3]
    h -= 0.004 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * 0.6 ** 2))        # dent
    h -= 0.002 * np.exp(-((u - 0.7 * W) - 0.5 * (v - 0.3 * H)) ** 2 / 2.0) * (np.abs(v - 0.4 * H) < 0.2 * H)
    hy, hx = np.gradient(h, axis=(0, 1))
    slopes = np.stack([hx / px_mm, hy / px_mm], -1) + 1e-5 * rng.standard_normal((H, W, 2))
    valid = np.ones((H, W), bool)
    for _ in range(12):                                   # holes: blocks of invalid pixels
        h0, w0 = rng.integers(3, 40, 2)
        r0, c0 = rng.integers(0, H - h0), rng.integers(0, W - w0)
        valid[r0:r0 + h0, c0:c0 + w0] = False
    valid &= rng.random((H, W)) > 0.003                   # scattered single pixels
    valid[:, :5] = False                                  # an invalid border strip
    bad = rng.random((H, W)) < 0.001                      # valid-flagged but NaN slopes
    slopes[bad] = np.nan
    slopes[~valid] = np.nan
    refl = 0.6 + 0.05 * _smooth_noise(rng, (H, W), 2.0)
    mod = np.stack([0.3 + 0.02 * rng.standard_normal((H, W)), 0.32 + 0.02 * rng.standard_normal((H, W))], -1)
    mod[rng.random((H, W)) < 0.01, 1] = np.nan            # one axis did not decode
    frame = types.SimpleNamespace(to_part=lambda p: np.asarray(p))
    normals = types.SimpleNamespace(valid=valid, slopes=slopes, position=pos, frame=frame)
    decoded = types.SimpleNamespace(reflectance=refl, modulation=mod)
    return decoded, normals


#: Version 2's families (the stored reference's columns); the ``matched`` family came later.
V2_FAMILIES = ("inclination", "curvature", "ar", "lbp", "glcm", "reflectance")


def compute(H, W, px_mm, seed):
    from defectkit.features import FeatureSpec, feature_maps, tile_features
    spec = FeatureSpec(grid_mm=None, families=V2_FAMILIES, relative_to_part=())   # on the camera pixels: version 2's maps, absolute
    dec, nf = make_field(H, W, px_mm, seed)
    fm = feature_maps(dec, nf, spec=spec)
    tf = tile_features(fm, spec=spec)
    idx = np.random.default_rng(100 + seed).choice(H * W, N_SAMPLES, replace=False)
    out = {"X": tf.X, "names": np.array(tf.names), "vf": tf.valid_fraction}
    for k in fm.maps:
        out[f"z:{k}"] = fm.maps[k].ravel()[idx]
        out[f"raw:{k}"] = fm.raw[k].ravel()[idx]
    return out


def _close(a, b, what):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape, what
    assert np.array_equal(np.isnan(a), np.isnan(b)), f"{what}: NaN pattern differs"
    ok = np.isfinite(b)
    if not ok.any():
        return
    a, b = a[ok], b[ok]
    scale = np.median(np.abs(b - np.median(b))) * 1.4826
    tol = 1e-9 * np.maximum(np.abs(b), scale) + 1e-300
    err = np.abs(a - b)
    assert np.all(err <= tol), f"{what}: max abs error {err.max():.3g}, worst relative {np.max(err / tol) * 1e-9:.3g}"


@pytest.mark.parametrize("field", FIELDS, ids=lambda f: f"{f[0]}x{f[1]}")
def test_features_equal_version_2_reference(field):
    ref = np.load(REF)
    key = "f{}x{}_".format(*field[:2])
    new = compute(*field)
    assert tuple(new["names"]) == tuple(ref[key + "names"])
    X, Xr = new["X"], ref[key + "X"]
    assert X.shape == Xr.shape
    for c, name in enumerate(new["names"]):
        _close(X[:, c], Xr[:, c], f"tile feature {name}")
    _close(new["vf"], ref[key + "vf"], "valid_fraction")
    for k in new:
        if k.startswith(("z:", "raw:")):
            _close(new[k], ref[key + k], f"map {k}")


if __name__ == "__main__" and "--write" in sys.argv:
    out = {}
    for f in FIELDS:
        key = "f{}x{}_".format(*f[:2])
        for k, v in compute(*f).items():
            out[key + k] = v
    REF.parent.mkdir(exist_ok=True)
    np.savez_compressed(REF, **out)
    print("wrote", REF, REF.stat().st_size, "bytes")


def test_scatter_regions_equal_whole_field_median_filter():
    """The pockets' footprint fill, filtered per pocket box, equals the whole-field filter."""
    from scipy import ndimage

    from defectkit import measure
    _, nf = make_field(300, 400, 0.05, 3)
    area = measure.pixel_area_map(nf)
    part = np.ones(nf.valid.shape, bool)
    new = measure.scatter_regions(part, nf, area)
    assert len(new) > 5
    fill = ndimage.median_filter(np.nan_to_num(area, nan=np.nanmedian(area)), size=9)    # the old formula
    for r in new:
        assert r["area_mm2"] == float(np.nansum(fill[r["region"]]))


def test_local_depth_dct_on_full_windows_equals_lsq():
    """A fully valid window is integrated by the exact DCT; the depth equals the sparse LSQ one."""
    from defectkit import measure
    from defectkit._integrate import integrate
    dec, nf = make_field(300, 400, 0.05, 3)
    nf.valid = np.ones(nf.valid.shape, bool)
    nf.slopes = np.nan_to_num(nf.slopes)
    region = np.zeros(nf.valid.shape, bool)
    H, W = region.shape
    v, u = np.mgrid[0:H, 0:W]
    x, y = nf.position[..., 0], nf.position[..., 1]
    cx, cy = x[H // 2, W // 3], y[H // 2, W // 3]
    region = (x - cx) ** 2 + (y - cy) ** 2 < 0.5 ** 2                # the dent's core
    new = measure.local_depth_um(nf, region, "dent")
    real = measure.integrate
    try:
        measure.integrate = lambda gu, gv, ok, method: integrate(gu, gv, ok, method="lsq")
        old = measure.local_depth_um(nf, region, "dent")
    finally:
        measure.integrate = real
    assert new > 1.0
    assert abs(new - old) <= 1e-6 * abs(old) + 1e-6, (new, old)


def _whole_frame_defect_regions(threshold, tiles, tile_score, tile_class, fmaps, normals, area_map):
    """measure.defect_regions as it stood before the per-box version: every pass over the frame."""
    from scipy import ndimage
    ny, nx = tiles.grid
    lab, n = ndimage.label((tile_score > threshold).reshape(ny, nx), structure=np.ones((3, 3), bool))
    z = next(fmaps.maps[k] for k in fmaps.maps if k.startswith("curv_s"))
    az_all = np.abs(np.nan_to_num(z))
    xy = normals.frame.to_part(normals.position)[..., :2]
    out = []
    for k in range(1, n + 1):
        in_region = np.flatnonzero(lab.ravel() == k)
        region = np.isin(tiles.index, in_region) & normals.valid
        if not region.any():
            continue
        az = np.where(region, az_all, 0.0)
        core = region & (az > 3.0)
        if not core.any():
            core = region & (az >= np.max(az) * 0.5)
        weight = az * core
        vv, uu = np.nonzero(core)
        ww = weight[vv, uu]
        if not np.sum(ww) > 0:
            ww = np.ones(vv.size)
        ok = core & normals.valid
        w = weight[ok] if np.sum(weight[ok]) > 0 else np.ones(int(ok.sum()))
        best = in_region[np.argmax(tile_score[in_region])]
        out.append({"region": core, "centroid_px": [float(np.sum(uu * ww) / np.sum(ww)), float(np.sum(vv * ww) / np.sum(ww))],
                    "centroid_mm": [float(np.sum(xy[ok][:, k] * w) / np.sum(w)) for k in range(2)],
                    "bbox_px": [int(uu.min()), int(vv.min()), int(uu.max()) + 1, int(vv.max()) + 1],
                    "area_px": int(core.sum()), "area_mm2": float(np.nansum(area_map[core])),
                    "score": float(tile_score[in_region].max()), "class": str(tile_class[best]), "tiles": in_region})
    return out


def test_defect_regions_on_boxes_equal_whole_frame():
    """Regions worked on their tiles' pixel box give the records of the whole-frame passes
    exactly: border tiles (ragged), a region touching a hole, a weak region (the 0.5 max rule)."""
    from defectkit import measure
    from defectkit.features import FeatureSpec, feature_maps, tile_features
    dec, nf = make_field(357, 449, 0.079, 2)
    spec = FeatureSpec(grid_mm=None, families=V2_FAMILIES, relative_to_part=())   # camera-pixel maps: the tile index is the camera's
    fm = feature_maps(dec, nf, spec=spec)
    tf = tile_features(fm, spec=spec)
    ny, nx = tf.grid
    score = np.full(ny * nx, -np.inf)
    g = np.arange(ny * nx).reshape(ny, nx)
    for sel in (g[ny - 2:, nx - 3:], g[:2, :2], g[ny // 2, nx // 3 - 1:nx // 3 + 2], g[5:7, 14:16], g[10, 4]):
        score[np.ravel(sel)] = 2.0 + np.random.default_rng(int(np.sum(sel))).random(np.size(sel))
    cls = np.array(["dent", "bump"] * (ny * nx // 2 + 1), dtype=object)[:ny * nx]
    fm.maps["curv_s0"][tf.index == g[10, 4]] *= 1e-3                    # no pixel above 3: the 0.5 max rule
    area = measure.pixel_area_map(nf)
    new = measure.defect_regions(1.0, tf, score, cls, fm, nf, area)
    old = _whole_frame_defect_regions(1.0, tf, score, cls, fm, nf, area)
    assert len(new) == len(old) >= 4
    for a, b in zip(new, old):
        np.testing.assert_array_equal(a["region"], b["region"])
        np.testing.assert_array_equal(a["tiles"], b["tiles"])
        for k in ("centroid_px", "centroid_mm", "bbox_px", "area_px", "area_mm2", "score", "class"):
            assert a[k] == b[k], k


def test_dilation_equals_scipy():
    from scipy import ndimage

    from defectkit.measure import _dilate
    rng = np.random.default_rng(4)
    m = rng.random((41, 29)) > 0.97
    m[0, 5] = m[-1, -1] = True
    for it in (1, 2, 3, 7, 30):
        np.testing.assert_array_equal(_dilate(m, it), ndimage.binary_dilation(m, iterations=it))
        np.testing.assert_array_equal(_dilate(m[3:30, 2:20], it), ndimage.binary_dilation(m[3:30, 2:20], iterations=it))


def test_part_core_equals_scipy_erosion():
    """checks.part_core (cv2.erode) is scipy's binary_erosion(part, border_value=1)."""
    from scipy import ndimage

    from defectkit.checks import part_core
    rng = np.random.default_rng(6)
    part = ndimage.binary_opening(rng.random((60, 45)) > 0.3)
    part[:, :3] = True                                     # the part runs off the image
    part[20:25, 10:30] = False                             # a hole
    for p in (part, part[5:50, 1:40], np.ones((7, 3), bool), np.zeros((4, 4), bool)):
        np.testing.assert_array_equal(part_core(p), ndimage.binary_erosion(p, border_value=1))


def _frame_points(seed=8, H=120, W=150):
    """Camera-frame points of a tilted, curved surface with NaN holes, and its part frame."""
    from defectkit.geometry import PartFrame
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    pos = np.stack([0.06 * (u - W / 2), 0.06 * (v - H / 2), 500.0 + 0.01 * u + 1e-4 * (u - 70) ** 2], -1)
    pos += 1e-6 * rng.standard_normal(pos.shape)
    pos[rng.random((H, W)) < 0.02] = np.nan
    a = 0.17
    R = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    return pos, PartFrame(origin=np.array([0.3, -0.2, 501.0]), R=R)


def test_part_xy_kernel_equals_numpy_passes_bit_for_bit():
    """measure._part_xy's compiled window read is its numpy sums of products, value for
    value, on the whole frame and on strided windows of it."""
    from defectkit.measure import _part_xy, _part_xy_numpy
    pos, frame = _frame_points()
    for win in ((slice(None), slice(None)), (slice(10, 90), slice(33, 140)), (slice(5, 6), slice(0, 1)),
                (slice(None, None, 3), slice(1, None, 2))):
        got = _part_xy(frame, pos[win])
        want = _part_xy_numpy(frame.R, frame.origin, pos[win])
        np.testing.assert_array_equal(got, want)
        assert got.tobytes() == want.tobytes()          # NaNs included, bit for bit


def test_feature_camera_planes_in_row_threads_equal_one_call():
    """The feature pass's camera planes written by row ranges (in threads) are those of one
    call over every row, bit for bit."""
    from defectkit import _normal_kernels as nk
    from defectkit.geometry import _row_chunks, _run_chunks
    pos, frame = _frame_points(9)
    H, W = pos.shape[:2]
    rng = np.random.default_rng(10)
    valid = rng.random((H, W)) > 0.05
    slopes = 1e-3 * rng.standard_normal((H, W, 2))
    slopes[rng.random((H, W)) < 0.01] = np.nan
    refl = 0.6 + 0.01 * rng.standard_normal((H, W))
    refl[rng.random((H, W)) < 0.01] = np.nan
    mod = 0.3 + 0.02 * rng.standard_normal((H, W, 2))
    mod[rng.random((H, W, 2)) < 0.02] = np.nan
    o, R = np.asarray(frame.origin, float), np.ascontiguousarray(frame.R)
    for want in (True, False):
        outs = []
        for parts in (None, 2, 5):
            mask, ok = np.empty((H, W), bool), np.empty((H, W), bool)
            A, B, C = np.empty((H, W, 4)), np.empty((H, W, 4)), np.empty((H, W))
            if parts is None:
                nk.feature_camera_planes(valid, slopes, pos, o, R, refl, mod, want, mask, ok, A, B, C)
            else:
                _run_chunks(lambda a, b: nk.feature_camera_planes_rows(a, b, valid, slopes, pos, o, R, refl, mod, want,
                                                                       mask, ok, A, B, C), _row_chunks(H, parts))
            outs.append([x.tobytes() for x in (mask, ok, A, B, C)])
        assert outs[0] == outs[1] == outs[2]


def test_footprint_gradients_and_pixel_area_kernels_equal_numpy_passes_bit_for_bit():
    """geometry.footprint_gradients and measure._pixel_area (compiled per-pixel passes)
    are their numpy formulations value for value: holes, NaN points, masks, strided
    windows and the degenerate 1- and 2-pixel shapes included."""
    from defectkit.geometry import _footprint_gradients_numpy, footprint_gradients
    from defectkit.measure import _part_xy, _pixel_area, _pixel_area_numpy
    pos, frame = _frame_points(12)
    H, W = pos.shape[:2]
    rng = np.random.default_rng(13)
    xy_all = _part_xy(frame, pos)
    slopes_all = 1e-3 * rng.standard_normal((H, W, 2))
    slopes_all[rng.random((H, W)) < 0.01] = np.nan
    valid_all = rng.random((H, W)) > 0.04
    valid_all[40:52, 60:75] = False
    for win in ((slice(None), slice(None)), (slice(10, 90), slice(33, 140)), (slice(5, 6), slice(0, 40)),
                (slice(0, 30), slice(7, 8)), (slice(3, 5), slice(3, 5)), (slice(8, 9), slice(8, 9))):
        xy, sl, valid = xy_all[win], slopes_all[win], valid_all[win]
        with np.errstate(invalid="ignore", divide="ignore"):
            want = _footprint_gradients_numpy(sl, xy, valid)
            area_want = _pixel_area_numpy(xy, valid)
        got = footprint_gradients(sl, xy, valid)
        for a, b in zip(got, want):
            assert a.tobytes() == b.tobytes()
        assert _pixel_area(xy, valid).tobytes() == area_want.tobytes()
