"""The coarse normal refinement of inline inspection against the full-resolution one.

The refinement corrects the surface points for the part's smooth departure from the prior
(seed eq. 5 / 9); a defect's µm-scale height moves the points, and so the normals, far
below their noise. Refining on a coarse grid must therefore give the same normals and
the same curvature features, on curved parts whose field is cut by the part's edge.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

import defectkit
from defectkit.features import curvature
from defectkit.geometry import normals_from_decoded
from defectkit.synth import Scene, render


@pytest.fixture(scope="module", params=[("sphere", 22.0), ("cylinder", 22.0), ("sphere", 80.0)],
                ids=["sphere-in-field", "cylinder-in-field", "sphere-beyond-field"])
def curved(request):
    n = 192       # ~0.14 mm per pixel: 3 px blocks of 0.5 mm, as inline inspection refines
    scene = {"camera": {"width": n, "height": n, "field_mm": 24.0},
             "part": {"shape": request.param[0], "radius_mm": 300.0, "size_mm": [request.param[1], 18.0 * request.param[1] / 22.0]},
             "screen": {"size_px": [2560, 1440], "pitch_mm": [0.2, 0.2]},
             "textures": [{"type": "orange_peel", "amplitude_um": 0.1, "scale_mm": 1.2, "seed": 1}],
             "defects": [{"type": "dent", "center_mm": [5.0, 4.0], "radius_mm": 1.5, "depth_um": 4.0}],
             "sequence": {"periods_px": [4096, 512, 64], "steps": 8, "uniform": False}, "seed": 2}
    cap = render(Scene.model_validate(scene)).capture
    dec = defectkit.decode(cap)
    return cap, dec, normals_from_decoded(cap, dec), normals_from_decoded(cap, dec, coarse_block_mm=0.5)


def _angle(a, b):
    return np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0))


def test_coarse_refinement_gives_the_full_normals(curved):
    cap, dec, full, coarse = curved
    # The part's edge cuts the field, or the part reaches the image border.
    assert 0.3 < full.valid.mean() < 0.9 or full.valid[[0, -1]].all()
    assert coarse.block_px >= 3 and coarse.iterations >= 2 and coarse.final_change_mm < 1e-5
    ok = full.valid & coarse.valid
    assert ok.sum() >= 0.999 * full.valid.sum()
    flat = normals_from_decoded(cap, dec, refine=False)
    # Without refinement the normals are off by ~1e-4 rad; 0.5 mm blocks stay within
    # 1e-6 rad of the full refinement everywhere, edges included.
    off = np.max(_angle(coarse.normal[ok], full.normal[ok]))
    assert off < 1e-6
    assert off < 0.01 * np.max(_angle(flat.normal[ok], full.normal[ok]))
    truth = cap.truth.normal
    tv = ok & np.isfinite(truth).all(axis=-1)
    assert np.max(_angle(coarse.normal[tv], truth[tv])) < 1.5 * np.max(_angle(full.normal[tv], truth[tv])) + 1e-6


def test_coarse_refinement_keeps_the_curvature_features(curved):
    _, _, full, coarse = curved

    def mean_curvature(nf):
        return curvature(nf.slopes, xy=nf.frame.to_part(nf.position)[..., :2], mask=nf.valid).mean

    c_full, c_coarse = mean_curvature(full), mean_curvature(coarse)
    ok = np.isfinite(c_full) & np.isfinite(c_coarse)
    texture_rms = float(np.std(c_full[ok]))
    # The features are robust z-scores against the texture: a change of 2 % of its RMS is
    # far inside any threshold margin.
    assert_allclose(c_coarse[ok], c_full[ok], rtol=0, atol=0.02 * texture_rms)


def test_a_small_field_is_refined_at_full_resolution(curved):
    cap, dec, full, _ = curved
    same = normals_from_decoded(cap, dec, coarse_block_mm=0.2)      # under two pixels: no blocks
    assert same.block_px == 1
    assert_allclose(same.normal[full.valid], full.normal[full.valid], rtol=0, atol=1e-15)


def test_compiled_block_refinement_is_the_numpy_loop(curved, monkeypatch):
    """The compiled passes (defectkit._normal_kernels) compute the numpy loop's iteration:
    the same iterations, validity and, to rounding, the same normals, points and slopes."""
    import defectkit.geometry as geometry

    cap, dec, _, coarse = curved
    monkeypatch.setattr(geometry, "_COMPILED_BLOCKS", False)
    ref = normals_from_decoded(cap, dec, coarse_block_mm=0.5)
    assert ref.block_px == coarse.block_px >= 3
    assert ref.iterations == coarse.iterations
    assert_allclose(coarse.final_change_mm, ref.final_change_mm, rtol=1e-6, atol=1e-12)
    assert np.array_equal(coarse.valid, ref.valid)
    v = ref.valid
    for name, atol in (("normal", 1e-12), ("position", 1e-9), ("slopes", 1e-12), ("height", 1e-9)):
        a, b = getattr(coarse, name), getattr(ref, name)
        assert np.isnan(a[~v]).all() and np.isfinite(a[v]).all()
        assert_allclose(a[v], b[v], rtol=1e-12, atol=atol, err_msg=name)


def test_vectorizing_passes_are_surface_rows_bit_for_bit(curved, monkeypatch):
    """The block refinement's vectorizing passes (``surface_iter_rows``,
    ``surface_store_rows``, ``block_gradient_rows_vec``) against ``surface_rows`` and
    ``block_gradient_rows`` they replace (for cameras without distortion): the same
    iterations, change, validity and every output array equal, NaN pattern included."""
    import defectkit.geometry as geometry

    cap, dec, _, coarse = curved
    monkeypatch.setattr(geometry, "_VECTOR_PASSES", False)
    ref = normals_from_decoded(cap, dec, coarse_block_mm=0.5)
    assert ref.iterations == coarse.iterations and ref.final_change_mm == coarse.final_change_mm
    for name in ("valid", "normal", "position", "slopes", "height"):
        assert np.array_equal(getattr(coarse, name), getattr(ref, name), equal_nan=name != "valid"), name


def test_compiled_block_refinement_with_lens_distortion(curved, monkeypatch):
    """With distortion the compiled passes read the undistorted sight rays (cv2) instead of
    forming them from K: the same field as the numpy loop, which reads the same rays."""
    import defectkit.geometry as geometry

    cap, dec, _, _ = curved
    cam = cap.meta.camera.model_copy(update={"dist": [-0.05, 0.01, 0.0005, -0.0005, 0.0]})
    dcap = type(cap)(frames=cap.frames, meta=cap.meta.model_copy(update={"camera": cam}), truth=cap.truth,
                     path=None)
    fast = normals_from_decoded(dcap, dec, coarse_block_mm=0.5)
    monkeypatch.setattr(geometry, "_COMPILED_BLOCKS", False)
    ref = normals_from_decoded(dcap, dec, coarse_block_mm=0.5)
    assert fast.iterations == ref.iterations and np.array_equal(fast.valid, ref.valid)
    v = ref.valid
    # The distortion moves the normals (by ~3e-6 rad) far beyond the tolerance: the rays are read.
    undistorted = normals_from_decoded(cap, dec, coarse_block_mm=0.5)
    assert np.max(_angle(undistorted.normal[v & undistorted.valid], fast.normal[v & undistorted.valid])) > 1e-6
    assert_allclose(fast.normal[v], ref.normal[v], rtol=1e-12, atol=1e-12)
    assert_allclose(fast.position[v], ref.position[v], rtol=1e-12, atol=1e-9)


def test_compiled_block_refinement_on_a_field_blocks_do_not_tile(curved, monkeypatch):
    """A field whose sides are not whole blocks (a 131 x 127 px window of the fixture, 3 px
    blocks, the principal point moved with it): the last block row and column are
    partial and on the part, in the compiled passes as in the numpy loop."""
    import defectkit.geometry as geometry
    from defectkit.decoding import Decoded

    cap, dec, _, _ = curved
    v0, u0, H, W = 30, 32, 131, 127
    K = np.array(cap.meta.camera.K, dtype=np.float64)
    K[0, 2] -= u0
    K[1, 2] -= v0
    cam = cap.meta.camera.model_copy(update={"size": (W, H), "K": K.tolist()})
    ccap = type(cap)(frames=np.ascontiguousarray(cap.frames[:, v0:v0 + H, u0:u0 + W]),
                     meta=cap.meta.model_copy(update={"camera": cam}), truth=None, path=None)
    win = (slice(v0, v0 + H), slice(u0, u0 + W))
    fields = {k: (np.ascontiguousarray(v[win]) if isinstance(v, np.ndarray) and v.shape[:2] == dec.valid.shape
                  else v) for k, v in dec.__dict__.items()}
    cdec = Decoded(**fields)
    fast = normals_from_decoded(ccap, cdec, coarse_block_mm=0.5)
    monkeypatch.setattr(geometry, "_COMPILED_BLOCKS", False)
    ref = normals_from_decoded(ccap, cdec, coarse_block_mm=0.5)
    assert fast.block_px == ref.block_px == 3 and H % 3 and W % 3
    assert fast.iterations == ref.iterations and np.array_equal(fast.valid, ref.valid)
    v = ref.valid
    assert v[-1].any() and v[:, -1].any()
    assert_allclose(fast.normal[v], ref.normal[v], rtol=1e-12, atol=1e-12)
    assert_allclose(fast.height[v], ref.height[v], rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("f, shape", [(2, (101, 64)), (4, (96, 130)), (8, (1024, 1000)), (16, (200, 333))])
def test_block_upscale_is_the_remap(f, shape):
    """The coarse heights brought back to the pixels by an upscale and a crop (block
    sizes a power of two) against ``cv2.remap`` at the block maps (the former way):
    equal to rounding, the ragged last blocks included."""
    import cv2

    from defectkit import geometry

    H, W = shape
    hc, wc = -(-H // f), -(-W // f)
    rng = np.random.default_rng(f)
    su, sv = rng.standard_normal((hc, wc)) * 1e-3, rng.standard_normal((hc, wc)) * 1e-3
    cnt = np.full((hc, wc), float(f * f))
    cnt[rng.random((hc, wc)) < 0.05] = 0.0                  # blocks without a valid pixel
    got = geometry._coarse_heights(su, sv, cnt, f, (H, W), "dct")
    # The same solve, brought back by the remap.
    with np.errstate(invalid="ignore", divide="ignore"):
        cu, cv = su / cnt * f, sv / cnt * f
    cm = (cnt > 0) & np.isfinite(cu) & np.isfinite(cv)
    hcoarse = geometry.integrate(np.where(cm, cu, np.nan), np.where(cm, cv, np.nan), cm, method="dct",
                                 spacing=(1.0, 1.0))
    from scipy import ndimage
    _, (iy, ix) = ndimage.distance_transform_edt(~cm, return_indices=True)
    jy, jx = np.mgrid[0:hc, 0:wc]
    hcoarse = hcoarse[iy, ix] + cu[iy, ix] * (jx - ix) + cv[iy, ix] * (jy - iy)
    hp = np.pad(hcoarse, 1, mode="reflect", reflect_type="odd")
    mx, my = geometry._block_maps(H, W, f)
    want = cv2.remap(hp, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    assert got.shape == (H, W)
    assert_allclose(got, want, rtol=0, atol=1e-12 * float(np.abs(want).max()))
