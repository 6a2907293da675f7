"""Measurement accuracy against analytic truth (issue 15): depth, area, scratch length.

Captures are traced exactly (``defectkit.synth``, the analytic mirror path) on a sphere of
R 2000 mm with 0.1 µm RMS orange peel, at station scales of 0.1, 0.2 and 0.3 mm per pixel
(``field_mm / width``; the pixel footprint on the part is a little larger, the part being
tilted 10°). The truth, as a customer states it:

- depth: the Gaussian's peak (µm below the nominal surface for a dent, above it for a bump);
- area: the part-frame area where the defect's height exceeds 10 % of its peak (the same
  rule as the capture format's ``defect_mask``): for a Gaussian of sigma s,
  ``2 pi s^2 ln 10`` mm²;
- scratch length: the extent along the groove where its depth exceeds 10 % of its peak,
  the segment plus ``2 s' sqrt(2 ln 10)`` at its ends (``s' = width / 2.3548``).

Bars (issue 15): depth within 20 %, area within 25 %, scratch length within 10 %; one
physical defect is one defect record.

Each capture goes through :func:`defectkit.inspect`. Where the shipped model does not flag
the defect (its scale range is 0.24-0.35 mm/px, x1.5; a shallow broad dent may stay below
its threshold), the measurement runs on the decoded normals directly,
:func:`defectkit.measure.defect_profile` seeded with the pixels within half a sigma of
the defect's true centre: what is tested there is the measurement, not the detection.
"""

from __future__ import annotations

import numpy as np
import pytest

import defectkit
from defectkit import measure
from defectkit.geometry import normals_from_decoded, part_frame, project_points

DEPTH_RTOL, AREA_RTOL, LENGTH_RTOL = 0.20, 0.25, 0.10
K10 = np.sqrt(2 * np.log(10))          # a Gaussian is at 10 % of its peak at K10 sigma


def _scene(defects, mm_per_px, width, height, seed=3):
    from defectkit.synth import Scene

    field = width * mm_per_px
    return Scene.model_validate({
        "camera": {"width": width, "height": height, "field_mm": field},
        "part": {"shape": "sphere", "radius_mm": 2000.0, "size_mm": [1.5 * field, 1.5 * field * height / width]},
        "textures": [{"type": "orange_peel", "amplitude_um": 0.1, "scale_mm": 1.2, "seed": 4}],
        "sensor": {"bit_depth": 8, "full_well_dn": 200.0, "read_noise_dn": 0.8},
        "defects": list(defects), "seed": seed})


def _render(defects, mm_per_px, width=128, height=96):
    from defectkit.synth import render

    return render(_scene(defects, mm_per_px, width, height)).capture


def _uv(cap, xy_mm):
    frame = part_frame(cap.prior, cap.camera)
    return project_points(cap.camera, frame.to_camera(np.array([xy_mm[0], xy_mm[1], 0.0])))


def _measure_at(cap, centre_mm, sigma_mm, cls, seed_sigmas=0.5):
    """The profile measured on the decoded normals, seeded within ``seed_sigmas`` sigma
    of the true centre."""
    nf = normals_from_decoded(cap, defectkit.decode(cap))
    xy = nf.frame.to_part(nf.position)[..., :2]
    seed = np.hypot(xy[..., 0] - centre_mm[0], xy[..., 1] - centre_mm[1]) <= seed_sigmas * sigma_mm
    seed &= nf.valid
    if not seed.any():                 # the seed's size is below a pixel: the nearest one
        d = np.hypot(xy[..., 0] - centre_mm[0], xy[..., 1] - centre_mm[1])
        seed = d == np.nanmin(np.where(nf.valid, d, np.nan))
    prof = measure.defect_profile(nf, seed, cls, measure.pixel_area_map(nf))
    return {"depth_um": prof["depth_um"], "area_mm2": prof["area_mm2"], "centroid_mm": prof["centroid_mm"],
            "path": "measured on normals"}


def _measured_dent(kind, sigma, depth, mm_per_px, width=128, height=96):
    centre = (1.0, 0.5)
    cap = _render([{"type": kind, "center_mm": list(centre), "radius_mm": sigma, "depth_um": depth}],
                  mm_per_px, width, height)
    v = defectkit.inspect(cap)
    if v.verdict == "fail":
        uv = _uv(cap, centre)
        near = [d for d in v.defects
                if d["centroid_mm"] is not None and np.hypot(*np.subtract(d["centroid_mm"], centre)) < sigma]
        # One physical defect is one record: nothing else flagged within 3 sigma of it.
        assert len([d for d in v.defects
                    if np.hypot(*np.subtract(d["centroid_px"], uv)) * mm_per_px < 3 * sigma]) == 1, v.defects
        assert len(near) == 1, (centre, v.defects)
        return dict(near[0], path="inspect")
    # Not flagged, or refused for a scale outside the model's range: measured directly.
    assert v.verdict == "pass" or (v.verdict, v.category) == ("error", "model"), (v.verdict, v.category, v.reason)
    return _measure_at(cap, centre, sigma, kind)


def _check_dent(kind, sigma, depth, mm_per_px, **kw):
    got = _measured_dent(kind, sigma, depth, mm_per_px, **kw)
    true_depth = depth if kind == "dent" else -depth
    true_area = 2 * np.pi * sigma ** 2 * np.log(10)
    msg = (f"{kind} sigma {sigma} mm, {depth} µm at {mm_per_px} mm/px ({got['path']}): depth {got['depth_um']:.3f} "
           f"(truth {true_depth}), area {got['area_mm2']:.3f} mm² (truth {true_area:.3f})")
    assert got["depth_um"] == pytest.approx(true_depth, rel=DEPTH_RTOL, abs=0.1), msg
    assert got["area_mm2"] == pytest.approx(true_area, rel=AREA_RTOL), msg
    assert np.hypot(*np.subtract(got["centroid_mm"], (1.0, 0.5))) < max(0.25 * sigma, mm_per_px), msg


# The dents (sigma 1.6-2 mm, reported 40-62 % shallow) and a small one, shallow to
# deep, at the two scales the shipped model judges. Each case takes about a second.
@pytest.mark.parametrize("mm_per_px", [0.2, 0.3])
@pytest.mark.parametrize("sigma, depth", [(0.8, 2.0), (0.8, 20.0), (1.6, 4.0), (1.6, 12.0), (2.0, 2.0), (2.0, 12.0)])
def test_dent_depth_and_area(sigma, depth, mm_per_px):
    _check_dent("dent", sigma, depth, mm_per_px)


@pytest.mark.parametrize("sigma, depth, mm_per_px", [(0.8, 6.0, 0.3), (1.6, 8.0, 0.2), (2.0, 3.0, 0.3)])
def test_bump_height_and_area(sigma, depth, mm_per_px):
    _check_dent("bump", sigma, depth, mm_per_px)


@pytest.mark.parametrize("sigma", [1.6, 2.0])
def test_depth_does_not_depend_on_the_seed_region(sigma):
    """The issue's shallow depths: the old window grew by the seed region's own size, so a
    dent seen only by a small curvature core had its nominal quadratic fitted on its own
    flanks (measured before this fix, 8 µm at 0.2 mm/px: 0.9-1.2 µm from a seed of half a
    sigma, 5.5-5.7 µm from one sigma). The depth is now the same from any seed."""
    cap = _render([{"type": "dent", "center_mm": [1.0, 0.5], "radius_mm": sigma, "depth_um": 8.0}], 0.2)
    for k in (0.3, 0.5, 1.0, 1.5):
        got = _measure_at(cap, (1.0, 0.5), sigma, "dent", seed_sigmas=k)
        assert got["depth_um"] == pytest.approx(8.0, rel=DEPTH_RTOL), (k, got)
        assert got["area_mm2"] == pytest.approx(2 * np.pi * sigma ** 2 * np.log(10), rel=AREA_RTOL), (k, got)


def test_dent_at_the_field_edge():
    """A dent whose nominal ring is cut by the field's edge (centre 2 mm inside it)."""
    cap = _render([{"type": "dent", "center_mm": [10.8, 0.5], "radius_mm": 1.2, "depth_um": 6.0}], 0.2)
    got = _measure_at(cap, (10.8, 0.5), 1.2, "dent")
    assert got["depth_um"] == pytest.approx(6.0, rel=DEPTH_RTOL), got


def test_area_does_not_grow_with_depth():
    """The issue's first report: an area counted from thresholded pixels grows with depth.
    The same dent 2 and 20 µm deep has one area within 10 %."""
    a = [_measured_dent("dent", 1.2, d, 0.25)["area_mm2"] for d in (2.0, 20.0)]
    assert a[1] == pytest.approx(a[0], rel=0.10), a


@pytest.mark.parametrize("sigma, depth", [(0.8, 4.0), (1.6, 4.0), (2.0, 12.0)])
def test_dent_depth_and_area_fine_scale(sigma, depth):
    """0.1 mm/px, outside the shipped model's range: measured on the decoded normals
    (256 x 192 px, so the window holds the dent and its ring)."""
    _check_dent("dent", sigma, depth, 0.1, width=256, height=192)


@pytest.mark.parametrize("mm_per_px", [0.2, 0.3])
def test_two_dents_in_one_region_of_tiles_are_two_defects(mm_per_px):
    """Two dents 8 mm apart (sigma 0.8 mm 6 µm, sigma 1.6 mm 4 µm): their tiles touch and
    form one region; measured, they are two defects, each at its depth and area."""
    dents = [((-4.0, 0.5), 0.8, 6.0), ((4.0, 0.5), 1.6, 4.0)]
    cap = _render([{"type": "dent", "center_mm": list(c), "radius_mm": s, "depth_um": d} for c, s, d in dents],
                  mm_per_px)
    v = defectkit.inspect(cap)
    assert v.verdict == "fail" and len(v.defects) == 2, v.defects
    for c, s, depth in dents:
        got = min(v.defects, key=lambda d: np.hypot(*np.subtract(d["centroid_mm"], c)))
        assert np.hypot(*np.subtract(got["centroid_mm"], c)) < 0.25 * s, (c, v.defects)
        assert got["depth_um"] == pytest.approx(depth, rel=DEPTH_RTOL), (c, got)
        assert got["area_mm2"] == pytest.approx(2 * np.pi * s ** 2 * np.log(10), rel=AREA_RTOL), (c, got)


# ------------------------------------------------------------------ scratches

def _check_scratch(width_mm, depth_um, length_mm, mm_per_px, angle_deg, cam=(256, 192)):
    e = 0.5 * length_mm * np.array([np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))])
    cap = _render([{"type": "scratch", "start_mm": list(-e), "end_mm": list(e), "width_mm": width_mm,
                    "depth_um": depth_um}], mm_per_px, *cam)
    v = defectkit.inspect(cap)
    assert v.verdict == "fail", (v.verdict, v.category, v.reason)
    true_len = length_mm + 2 * K10 * width_mm / 2.3548
    msg = f"scratch {width_mm} mm wide, {length_mm} mm long at {mm_per_px} mm/px: {v.defects}"
    assert len(v.defects) == 1, msg                     # one physical defect, one record
    d = v.defects[0]
    assert d["class"] == "scratch", msg
    assert d["length_mm"] == pytest.approx(true_len, rel=LENGTH_RTOL), msg
    return d


@pytest.mark.parametrize("angle_deg", [0.0, 30.0, 75.0])
def test_scratch_is_one_defect_with_its_length(angle_deg):
    """The issue's scratch at 0.195 mm/px (reported as 4 defects of 3 classes): 0.3 mm wide,
    0.6 µm deep, 20 mm long; its tiles and any undecodable pockets along it join into one
    record of class scratch, its length within 10 %."""
    _check_scratch(0.3, 0.6, 20.0, 0.195, angle_deg)


@pytest.mark.parametrize("angle_deg", [0.0, 30.0])
def test_scratch_with_pockets_is_one_defect(angle_deg):
    """A 0.1 mm wide, 2 µm deep, 20 mm long scratch at 0.195 mm/px scatters: dozens of its
    pixels do not decode. Before this fix it was reported as 8 defects (a dent and 7
    scatter pockets) along the x axis, 3 (a crater, 2 pockets) at 30 degrees; it is one
    scratch, its length within 10 % (measured 20.7 and 21.1 mm of 20.2)."""
    _check_scratch(0.1, 2.0, 20.0, 0.195, angle_deg)


def test_scratch_at_coarse_scale():
    _check_scratch(0.4, 2.0, 14.0, 0.3, 20.0, cam=(128, 96))


@pytest.mark.xfail(strict=True, reason="a groove narrower than a pixel (0.15 mm at 0.195 mm/px) averages out in "
                                       "the slopes: along the x axis its extent breaks into beads and pockets; measured "
                                       "13.6 mm of 20.3 mm (at 30 and 75 degrees 20.5 mm)")
def test_subpixel_scratch_length():
    _check_scratch(0.15, 0.8, 20.0, 0.195, 0.0)
