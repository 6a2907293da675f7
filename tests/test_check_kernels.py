"""The decode and geometry checks' compiled statistics against their numpy definitions.

``defectkit._check_kernels`` replaces boolean-indexed copies and sorts of the part's pixels
by single passes; each must give numpy's value exactly (medians, counts) and the checks
the decisions of the medians, including at the limits where only the exact median can
decide.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import ndimage

from defectkit import checks
from defectkit._check_kernels import count_below, masked_median, reason_counts
from defectkit._errors import CannotJudge


@pytest.mark.parametrize("seed", range(6))
def test_masked_median_is_numpys(seed):
    rng = np.random.default_rng(seed)
    H, W = 37 + seed, 41
    a = rng.normal(0.4, 0.1, size=(H, W, 2))
    if seed % 2:
        a = np.round(a, 2)                       # ties across the middle ranks
    a[rng.random((H, W)) < 0.05, 0] = np.nan
    a[rng.random((H, W)) < 0.02, 1] = np.inf
    mask = rng.random((H, W)) < (0.3 + 0.1 * seed)
    for c in range(2):
        v = a[..., c][mask]
        fin = v[np.isfinite(v)]
        assert masked_median(a, c, mask, True) == np.median(fin)
        nn = v[~np.isnan(v)]
        assert masked_median(a, c, mask, False) == np.median(nn)
    f32 = a.astype(np.float32)
    v = f32[..., 0][mask].astype(np.float64)
    assert masked_median(f32, 0, mask, True) == np.median(v[np.isfinite(v)])


def test_masked_median_edge_cases():
    a = np.full((4, 5, 1), 0.25)
    m = np.zeros((4, 5), bool)
    assert np.isnan(masked_median(a, 0, m, True))
    m[1, 2] = True
    assert masked_median(a, 0, m, True) == 0.25
    m[:] = True
    assert masked_median(a, 0, m, True) == 0.25
    a[0, 0, 0], a[0, 1, 0] = 1e300, -1e300       # a huge range: the histogram's bins stay finite
    assert masked_median(a, 0, m, True) == 0.25


def test_reason_counts_and_count_below():
    rng = np.random.default_rng(3)
    reason = rng.integers(0, 8, size=(50, 60)).astype(np.uint8)
    valid = reason == 0
    part = rng.random((50, 60)) < 0.7
    n, nv, counts = reason_counts(reason, valid, part)
    assert n == part.sum() and nv == (valid & part).sum()
    assert np.array_equal(counts[:8], np.bincount(reason[part], minlength=8)) and counts[8:].sum() == 0
    a = rng.random((50, 60, 2))
    a[rng.random((50, 60)) < 0.1] = np.nan
    below, nn = count_below(a, part, 0.3)
    v = a[part]
    assert nn == np.count_nonzero(~np.isnan(v)) and below == np.count_nonzero(v < 0.3)


def test_fill_holes_is_scipys():
    rng = np.random.default_rng(1)
    for p in (0.3, 0.5, 0.7, 0.9):
        m = ndimage.binary_opening(rng.random((90, 110)) < p)
        assert np.array_equal(checks._fill_holes(m), ndimage.binary_fill_holes(m))
    ring = np.zeros((9, 9), bool)
    ring[2:7, 2:7] = True
    ring[4, 4] = False
    assert checks._fill_holes(ring)[4, 4] and not checks._fill_holes(ring)[0, 0]


@dataclasses.dataclass
class _Dec:
    reason: np.ndarray
    valid: np.ndarray
    modulation: np.ndarray
    info: dict


def _reference_focus_median(dec, part):
    """check_decoded's focus statistic as the numpy code computed it."""
    reason = dec.reason[part]
    lit = reason != 1
    return np.nanmedian(np.where(lit[:, None], dec.modulation[part], np.nan))


@pytest.mark.parametrize("level", [0.03, 0.0499, 0.05, 0.0501, 0.2])
def test_check_decoded_focus_decision_is_the_medians(level):
    rng = np.random.default_rng(7)
    H, W = 40, 50
    reason = np.where(rng.random((H, W)) < 0.1, 1, 0).astype(np.uint8)
    mod = np.clip(rng.normal(level, 0.004, size=(H, W, 2)), 0, None)
    # An even count whose two middle values straddle the limit, for the ties' path.
    dec = _Dec(reason, reason == 0, mod, {"axes": "xy"})
    part = np.ones((H, W), bool)
    med = _reference_focus_median(dec, part)
    if np.isfinite(med) and med < 0.05:
        with pytest.raises(CannotJudge, match=f"B/A {med:.3f}"):
            checks.check_decoded(dec, part)
    else:
        checks.check_decoded(dec, part)


def test_check_decoded_tie_at_the_middle_ranks():
    # Four values: two below the limit, two above; the median (their mean) decides.
    for hi, refuse in ((0.0501, True), (0.06, False)):
        mod = np.array([0.01, 0.0498, hi, 0.9]).reshape(2, 2, 1)
        dec = _Dec(np.zeros((2, 2), np.uint8), np.ones((2, 2), bool), mod, {"axes": "x"})
        med = np.median(mod)
        assert (med < 0.05) == refuse
        if refuse:
            with pytest.raises(CannotJudge, match="out of focus"):
                checks.check_decoded(dec, np.ones((2, 2), bool))
        else:
            checks.check_decoded(dec, np.ones((2, 2), bool))


def test_decoded_health_is_the_numpy_figures():
    rng = np.random.default_rng(11)
    H, W = 64, 70
    reason = rng.choice([0, 0, 0, 1, 2, 4, 5], size=(H, W)).astype(np.uint8)
    mod = rng.random((H, W, 2))
    mod[reason == 1] = np.nan
    dec = _Dec(reason, reason == 0, mod, {"axes": "xy"})
    part = rng.random((H, W)) < 0.8
    got = checks.decoded_health(dec, part)
    r = reason[part]
    m = mod[part][r != 1]
    med = [round(float(np.median(m[:, c][np.isfinite(m[:, c])])), 4) for c in range(2)]
    counts = np.bincount(r, minlength=8)
    assert got["modulation_median"] == med
    assert got["part_px"] == part.sum()
    assert got["decoded"] == round(float(np.mean(dec.valid[part])), 5)
    assert got["reasons"] == {k: round(float(c / part.sum()), 5) for k, c in enumerate(counts) if c and k}


@pytest.mark.parametrize("deg", [5.0, 19.9, 20.1, 40.0])
def test_check_normals_decision_is_the_medians(deg):
    from defectkit.geometry import PartFrame

    rng = np.random.default_rng(2)
    H, W = 30, 40
    tilt = np.radians(rng.normal(deg, 0.05, size=(H, W)))
    normal = np.stack([np.sin(tilt), np.zeros_like(tilt), np.cos(tilt)], -1)
    valid = rng.random((H, W)) < 0.9
    nf = type("NF", (), {"normal": normal, "valid": valid, "final_change_mm": 1e-6,
                         "frame": PartFrame(origin=np.zeros(3), R=np.eye(3))})()
    dev = np.degrees(np.arccos(np.median(np.clip(normal[valid] @ np.array([0, 0, 1.0]), -1, 1))))
    if dev > 20.0:
        with pytest.raises(CannotJudge, match="deviate"):
            checks.check_normals(nf)
    else:
        checks.check_normals(nf)


def test_predicted_screen_xy_is_the_geometry_chain():
    """The reflection off the prior plane onto the stated screen, against geometry's own
    sight_rays -> intersect_plane -> reflect -> camera_to_screen chain."""
    from defectkit.geometry import camera_to_screen, intersect_plane, part_frame, sight_rays
    from defectkit.synth import Scene, render

    cap = render(Scene.model_validate({
        "camera": {"width": 48, "height": 40, "field_mm": 20.0},
        "part": {"shape": "sphere", "radius_mm": 300.0, "size_mm": [30.0, 30.0]},
        "screen": {"size_px": [2560, 1440], "pitch_mm": [0.2, 0.2]},
        "sequence": {"periods_px": [4096, 64], "steps": 4, "uniform": False}, "seed": 1})).capture
    v, u = np.mgrid[0:40:3, 0:48:5]
    px = np.stack([u.ravel(), v.ravel()], -1).astype(np.float64) + 0.25
    frame = part_frame(cap.prior, cap.camera)
    d = sight_rays(cap.camera, px)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    X = intersect_plane(d, frame.origin, frame.normal)
    r = d - 2 * (d @ frame.normal)[:, None] * frame.normal
    sn = cap.screen.R_array[:, 2]
    s = ((cap.screen.t_array - X) @ sn) / (r @ sn)
    want = camera_to_screen(cap.screen, X + s[:, None] * r)
    got = checks.predicted_screen_xy(cap, px)
    assert np.isfinite(want).all()
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)


def test_median_is_numpys_in_float64():
    rng = np.random.default_rng(5)
    for n in (1, 2, 7, 10, 1001, 1000):
        a = rng.normal(1.0, 0.05, n).astype(np.float32)
        a[rng.random(n) < 0.1] = np.nan
        fin = a[np.isfinite(a)].astype(np.float64)
        want = round(float(np.median(fin)), 4) if fin.size else None
        assert checks._median(a) == want
        assert checks._median(a.astype(np.float64)) == want
    assert checks._median(np.array([np.nan, np.inf])) is None


def _clipped_sphere():
    """A 64 x 48 capture of a sphere with a 10 x 4 block clipped in every frame."""
    from defectkit.synth import Scene, render

    cap = render(Scene.model_validate({
        "camera": {"width": 64, "height": 48, "field_mm": 20.0},
        "part": {"shape": "sphere", "radius_mm": 300.0, "size_mm": [30.0, 30.0]},
        "screen": {"size_px": [2560, 1440], "pitch_mm": [0.2, 0.2]},
        "sequence": {"periods_px": [4096, 64], "steps": 4, "uniform": False}, "seed": 3})).capture
    frames = cap.frames.copy()
    frames[:, 10:14, 20:30] = cap.saturation_dn           # some clipped samples on the part
    return type(cap)(frames=frames, meta=cap.meta, truth=cap.truth, path=None)


def test_frame_health_is_the_whole_stack_formulation():
    """frame_health gathers only the finest period's frames over the part; the figures
    are those of fitting the part's samples of the whole stack (the former formulation)."""
    from defectkit.decoding import fit_phase

    cap = _clipped_sphere()
    yy, xx = np.mgrid[0:48, 0:64]
    part = (yy - 24) ** 2 + (xx - 30) ** 2 < 20 ** 2
    got = checks.frame_health(cap, part)

    rad = cap.meta.camera.radiometry
    black = float(rad.black_dn) if rad is not None else 0.0
    samples = cap.frames[:, part]
    want = []
    for group in checks._finest_groups(cap).values():
        idx, shifts = zip(*group)
        fit = fit_phase(samples[list(idx)], np.array(shifts), clip_hi=cap.saturation_dn, need_rss=False)
        with np.errstate(invalid="ignore", divide="ignore"):
            ba = (fit.amplitude / (fit.offset - black)).astype(np.float64)
        ba = np.where(fit.offset - black > 0, ba, np.nan)
        want.append(round(float(np.median(ba[np.isfinite(ba)])), 4))
    clipped = float(np.mean(samples.max(axis=0) >= cap.saturation_dn))
    assert clipped > 0
    assert got == {"source": "frames", "part_px": int(part.sum()), "sampled_px": int(part.sum()),
                   "modulation_median": want, "over_exposed": round(clipped, 5)}


def test_frame_health_of_a_large_part_from_its_lattice(monkeypatch):
    """Over more than HEALTH_SAMPLES part pixels frame_health measures a regular lattice
    of them: with the cap lowered to 256 of a 2524 px part (every 4th pixel of every 4th
    row, 154 px) B/A reads 0.9776 and 0.9774 for the whole part's 0.9791 (both axes), the
    clipped share 1.95 % for 1.59 % (a 10 x 4 block clipped)."""
    cap = _clipped_sphere()
    yy, xx = np.mgrid[0:48, 0:64]
    part = (yy - 24) ** 2 + (xx - 30) ** 2 < 30 ** 2
    whole = checks.frame_health(cap, part)
    monkeypatch.setattr(checks, "HEALTH_SAMPLES", 256)
    thin = checks.frame_health(cap, part)
    assert whole["sampled_px"] == whole["part_px"] == thin["part_px"] == int(part.sum())
    assert thin["sampled_px"] == int(part[::4, ::4].sum())
    np.testing.assert_allclose(thin["modulation_median"], whole["modulation_median"], rtol=0, atol=0.003)
    assert thin["over_exposed"] == pytest.approx(whole["over_exposed"], abs=0.01)


def test_frames_of_is_fancy_indexing():
    f = np.arange(7 * 3 * 2, dtype=np.uint8).reshape(7, 3, 2)
    for idx in ([2, 3, 4], [0, 2, 3], [5], [1, 2, 3, 4, 5, 6]):
        got = checks._frames_of(f, idx)
        assert np.array_equal(got, f[idx])
        assert np.array_equal(got.mean(axis=0, dtype=np.float32), f[idx].mean(axis=0, dtype=np.float32))
    assert np.shares_memory(checks._frames_of(f, [2, 3, 4]), f)


@pytest.mark.parametrize("shift", [0, 1, 3])
def test_motion_px_is_the_numpy_formulation(shift):
    """The motion check's compiled sums (``shift_normal_sums``, ``shift_residual_sums``,
    in threads by rows) against the numpy expressions they replaced: a part with edges in
    the field, its later frames rolled by 0, 1 and 3 px; the shift within 1e-9 relative and
    the same decision. The clip mask and mean images (one compiled read of the stack) are
    numpy's bit for bit."""
    from defectkit.capture import Capture

    cap = _clipped_sphere()
    frames = cap.frames.copy()
    if shift:
        n = len(frames) // 2
        frames[n:] = np.roll(frames[n:], shift, axis=2)
    moved = Capture(frames=frames, meta=cap.meta)
    got, ref = checks.motion_px(moved), checks._motion_px_numpy(moved)
    assert got == pytest.approx(ref, rel=1e-9, abs=1e-12)
    assert (got > 0.5) == (ref > 0.5) and (ref > 0.5) == (shift > 0)
    peak, means = checks._peak_and_means(moved)
    np.testing.assert_array_equal(peak, moved.frames.max(axis=0) >= moved.saturation_dn)
    for k, idx in enumerate(checks._phase_groups(moved)):
        np.testing.assert_array_equal(means[k], moved.frames[idx].mean(axis=0, dtype=np.float32))
    ref_peak, ref_means = checks._peak_and_means_numpy(moved)
    np.testing.assert_array_equal(peak, ref_peak)
    np.testing.assert_array_equal(means, ref_means)


def test_screen_sample_equals_nonzero_sliced_and_indexed():
    """check_screen_region's subsample (every step-th pixel of the mask and its decoded
    screen point, one compiled pass) is np.nonzero's arrays sliced [::step] and indexed."""
    from defectkit.checks import _screen_sample, _screen_sample_numpy, _spread
    rng = np.random.default_rng(11)
    for H, W, p in ((300, 400, 0.9), (64, 1024, 0.97), (7, 5, 0.3), (50, 50, 0.0005), (9, 9, 0.0)):
        use = rng.random((H, W)) < p
        for dtype in (np.float64, np.float32):
            xy = rng.standard_normal((H, W, 2)).astype(dtype)
            xy[rng.random((H, W)) < 0.01] = np.nan
            n = int(use.sum())
            for step in (1, 2, 3, 15, n + 1):
                got = _screen_sample(use, step, xy, n)
                want = _screen_sample_numpy(use, step, xy)
                for a, b in zip(got, want):
                    assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    g = 50 * rng.standard_normal((65536, 2))
    assert _spread(g).tobytes() == (np.percentile(g, 90, axis=0) - np.percentile(g, 10, axis=0)).tobytes()
