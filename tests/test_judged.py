"""The whole part is judged: ``judged_fraction`` over the part only, undecodable pockets
inside it judged as evidence, ragged tile borders judged, too thin a zone an error."""

from __future__ import annotations

import numpy as np
import pytest

import defectkit
from defectkit.geometry import part_frame, project_points
from defectkit.zones import ZonesFile

SMALL_PART = {"shape": "sphere", "radius_mm": 2000.0, "size_mm": [20.0, 15.0]}   # about 30 % of the frame
POCKET = {"center_mm": [2.0, 1.0], "radius_mm": 0.8, "albedo": 0.0}                # a black disc: no signal


def rendered(seed=7, **kw):
    from defectkit.synth import Scene, render

    base = {"camera": {"width": 128, "height": 96, "field_mm": 36.0},
            "part": {"shape": "sphere", "radius_mm": 2000.0, "size_mm": [50.0, 38.0]},
            "textures": [{"type": "orange_peel", "amplitude_um": 0.1, "scale_mm": 1.2, "seed": 4}],
            "sensor": {"bit_depth": 8, "full_well_dn": 200.0, "read_noise_dn": 0.8}, "seed": seed}
    base.update(kw)
    return render(Scene.model_validate(base)).capture


@pytest.fixture(scope="module")
def pocketed():
    return rendered(part=SMALL_PART, material={"regions": [POCKET]})


@pytest.mark.parametrize("given", [False, True])
def test_part_in_the_middle_is_judged_whole_and_its_pocket_fails_it(pocketed, given):
    """The part covers the middle 30 % of the frame, background around it; a black pocket
    (26 px, no signal) lies inside it. Truth: the part is where rays hit it; every part
    pixel is judged (the pocket as evidence), so judged_fraction is 1 over the part, not
    0.30 over the frame; the pocket is a defect at its true place and size and the part
    fails. Measured (seeds 7, 8): judged 1.0, the automatic part mask equal to the truth,
    one scatter defect of 2.09 mm² (truth 2.01) at (70.5, 44.0) px."""
    cap = pocketed
    truth_part = np.isfinite(cap.truth.position[..., 0])
    assert 0.25 < truth_part.mean() < 0.35
    v = defectkit.inspect(cap, part_mask=truth_part if given else None)
    assert v.verdict == "fail", (v.verdict, v.category, v.reason)
    assert v.judged_fraction == pytest.approx(1.0, abs=0.005)
    part = v.extras["part"]
    assert (part ^ truth_part).sum() <= 0.005 * truth_part.sum()
    frame = part_frame(cap.prior, cap.camera)
    true_uv = project_points(cap.camera, frame.to_camera(np.array([*POCKET["center_mm"], 0.0])))
    hits = [d for d in v.defects if np.hypot(d["centroid_px"][0] - true_uv[0], d["centroid_px"][1] - true_uv[1]) < 2.0]
    assert len(hits) == 1 and hits[0]["severity"] == "reject", (true_uv, v.defects)
    assert hits[0]["area_mm2"] == pytest.approx(np.pi * POCKET["radius_mm"] ** 2, rel=0.15)
    assert np.isfinite(v.score_map[truth_part]).all() and np.isnan(v.score_map[~truth_part]).all()


def test_same_part_without_pocket_passes_judged_whole():
    v = defectkit.inspect(rendered(part=SMALL_PART))
    assert v.verdict == "pass", v.reason
    assert v.judged_fraction == pytest.approx(1.0, abs=0.005)


def test_ragged_borders_are_judged():
    """100 x 75 px with 16 px tiles: 4 columns and 11 rows of remainder join the border
    tiles; every pixel, those included, has a finite score."""
    cap = rendered(camera={"width": 100, "height": 75, "field_mm": 28.0})
    v = defectkit.inspect(cap)
    assert v.verdict == "pass", (v.verdict, v.category, v.reason)
    assert v.extras["features"] is not None
    assert np.isfinite(v.score_map[64:, :]).all() and np.isfinite(v.score_map[:, 96:]).all()
    assert np.isfinite(v.score_map).all() and v.judged_fraction == 1.0


@pytest.fixture(scope="module")
def half_dark(tile_column_edges):
    """The columns left of the tile edge nearest column 80 at the black level (tile-aligned:
    the edge of the default model's 4.8 mm tiles on this camera), the whole frame given as
    the part. Returns the capture, the part and that edge."""
    cap = rendered()
    cols = tile_column_edges(cap)
    e = int(cols[np.argmin(np.abs(cols - 80))])
    frames = np.where(np.arange(128)[None, None] < e, 4, cap.frames).astype(np.uint8)
    return defectkit.Capture(frames=frames, meta=cap.meta), np.ones(cap.shape, bool), e


@pytest.mark.parametrize("need, verdict", [(1.0, "error"), (0.8, "pass")])
def test_zone_judged_too_thinly_is_a_coverage_error(half_dark, need, verdict):
    """A zone over the 8 columns left of the lit edge and every column right of it: all
    but those 8 can be judged (truth (128 - e) / (136 - e), 84 % here). With
    min_judged_fraction 1.0 it cannot pass (error, category coverage, naming the zone and
    the share); with 0.8 it passes. The dark default zone asks for nothing."""
    cap, whole, e = half_dark
    lit_cols, zone_cols = 128 - e, 136 - e
    zones = ZonesFile.model_validate({
        "zones": [{"name": "lit", "class": "A",
                   "polygon_px": [[e - 8.5, -0.5], [127.5, -0.5], [127.5, 95.5], [e - 8.5, 95.5]],
                   "min_judged_fraction": need}],
        "default": {"name": "dark", "class": "C", "min_judged_fraction": 0.0}})
    v = defectkit.inspect(cap, zones=zones, part_mask=whole)
    assert v.verdict == verdict, (v.verdict, v.category, v.reason)
    if verdict == "error":
        assert v.category == "coverage" and f"zone lit judged {100 * lit_cols / zone_cols:.1f} %" in v.reason, v.reason
    else:
        lit = next(z for z in v.zones if z["name"] == "lit")
        assert lit["judged_fraction"] == pytest.approx(lit_cols / zone_cols, abs=0.005)
    assert v.judged_fraction == pytest.approx(lit_cols / 128, abs=0.005)
