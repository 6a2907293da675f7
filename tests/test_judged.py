"""The whole part is judged: ``judged_fraction`` over the part only, pockets without any
signal inside it unjudged (never a defect, never silently passed), ragged tile borders
judged, too thin a zone an error."""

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
def test_black_pocket_is_unjudged_area_not_a_defect(pocketed, given):
    """The part covers the middle 30 % of the frame, background around it; a black pocket
    (26 px, albedo 0: no light comes back, as from dust or a dead area) lies inside it.
    Truth: the part is where rays hit it; the pocket holds nothing of the surface, so it
    is neither a defect nor judged: judged_fraction is 1 - 26 / part over the part (not
    0.30 over the frame), provenance.unjudged counts one area without signal, the reason
    says so, and the part passes (class A needs 98 %). Measured (seeds 7, 8): 3722 part
    px, judged 0.99301, the automatic part mask equal to the truth."""
    cap = pocketed
    truth_part = np.isfinite(cap.truth.position[..., 0])
    assert 0.25 < truth_part.mean() < 0.35
    v = defectkit.inspect(cap, part_mask=truth_part if given else None)
    assert v.verdict == "pass", (v.verdict, v.category, v.reason)
    assert v.defects == []
    part = v.extras["part"]
    assert (part ^ truth_part).sum() <= 0.005 * truth_part.sum()
    frame = part_frame(cap.prior, cap.camera)
    true_uv = project_points(cap.camera, frame.to_camera(np.array([*POCKET["center_mm"], 0.0])))
    dark = np.isnan(v.score_map) & truth_part
    assert 20 <= dark.sum() <= 32
    vv, uu = np.nonzero(dark)
    np.testing.assert_allclose([uu.mean(), vv.mean()], true_uv, rtol=0, atol=1.0)
    assert v.judged_fraction == pytest.approx(1 - dark.sum() / part.sum(), rel=0, abs=1e-9)
    assert v.judged_fraction == pytest.approx(0.993, abs=0.002)
    u = v.provenance["unjudged"]
    assert u["no_signal_areas"] == 1 and u["share"] == pytest.approx(1 - v.judged_fraction, abs=1e-6)
    assert "unjudged (1 area(s) without signal" in v.reason, v.reason
    assert np.isfinite(v.score_map[truth_part & ~dark]).all() and np.isnan(v.score_map[~truth_part]).all()


def test_black_pocket_below_a_zones_coverage_is_an_error(pocketed):
    """The same pocket where the zone asks for 99.9 % of its part: the 0.7 % it leaves
    unjudged cannot pass (error, category coverage, the zone and its share named)."""
    truth_part = np.isfinite(pocketed.truth.position[..., 0])
    zones = ZonesFile.model_validate({"zones": [], "default": {"name": "all", "class": "A",
                                                              "min_judged_fraction": 0.999}})
    v = defectkit.inspect(pocketed, zones=zones, part_mask=truth_part)
    assert (v.verdict, v.category) == ("error", "coverage"), v.reason
    assert "zone all judged 99.3 % of its part (needs 99.9 %)" in v.reason, v.reason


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
