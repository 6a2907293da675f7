"""Undecodable holes inside the part (issue 17): dark blocks that return no light (dust, a
dead area of the sensor) on a capture without stated radiometry, as
``benchmarks/bench_inspect.py`` makes them, at 384 px (0.156 mm per pixel, 9 px blocks of
1.4 mm, as the benchmark's 24 px at 1 MP).

A hole is never a defect and never silently passed: it is unjudged area
(``judged_fraction``, ``provenance.unjudged``, the reason), within the zones' coverage
rules. Before the fix each of 12 holes was a ``scatter`` defect and the rims of some
raised the tile scores of good texture from 0.04 to 0.37 (over the 0.358 threshold): 13
regions, 1 on the dent, at 512 px.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

import defectkit

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_inspect import _without_radiometry_with_holes  # noqa: E402

N = 384
BLOCK = 9                          # px: 1.4 mm, the benchmark's 24 px blocks at 1 MP
DENT = {"type": "dent", "center_mm": [5.0, 4.0], "radius_mm": 1.5, "depth_um": 4.0}


def _render(defects):
    from defectkit.synth import Scene, render

    return render(Scene.model_validate({
        "camera": {"width": N, "height": N, "field_mm": 60.0},
        "part": {"shape": "sphere", "radius_mm": 2500.0, "size_mm": [80.0, 80.0]},
        "screen": {"size_px": [2560, 1440], "pitch_mm": [0.2, 0.2]},
        "textures": [{"type": "orange_peel", "amplitude_um": 0.1, "scale_mm": 1.2, "seed": 1}],
        "defects": defects, "sequence": {"periods_px": [4096, 512, 64], "steps": 8, "uniform": False},
        "supersample": 1, "seed": 2})).capture


@pytest.fixture(scope="module")
def good():
    return _render([])


@pytest.fixture(scope="module")
def dented():
    cap = _render([DENT])
    v = defectkit.inspect(cap)                       # the reference: radiometry, no hole
    assert v.verdict == "fail" and len(v.defects) == 1, v.defects
    return cap, v.defects[0]


def _dark(cap, blocks):
    """The capture without radiometry and with each (v0, u0) block of BLOCK px black."""
    hard = _without_radiometry_with_holes(cap, n_blocks=0)
    for v0, u0 in blocks:
        hard.frames[:, v0:v0 + BLOCK, u0:u0 + BLOCK] = 0
    return hard


def _on_dent(cap, d):
    mask = ndimage.binary_dilation(cap.truth.defect_mask > 0, iterations=3)
    u, v = (int(round(c)) for c in d["centroid_px"])
    return bool(mask[v, u])


@pytest.mark.parametrize("seed", [7, 8, 9])
def test_holes_without_defect_pass_unjudged(good, seed):
    """12 black 9 px blocks, no defect: pass with no defect region (before: 12 scatter
    defects), judged_fraction 1 - 12 x 81 / 384^2 = 0.99341 (every hole an unjudged area,
    none in a tile judged away), the holes named in the reason and provenance.unjudged."""
    hard = _without_radiometry_with_holes(good, block=BLOCK, seed=seed)
    holes = (hard.frames == 0).all(axis=0)
    n_areas = ndimage.label(holes, structure=np.ones((3, 3), bool))[1]
    v = defectkit.inspect(hard)
    assert v.verdict == "pass", (v.verdict, v.category, v.reason)
    assert v.defects == []
    assert v.judged_fraction == pytest.approx(1 - holes.sum() / N ** 2, rel=0, abs=1e-9)
    assert v.judged_fraction == pytest.approx(0.99341, rel=0, abs=1e-4)
    u = v.provenance["unjudged"]
    assert u["no_signal_areas"] == n_areas and u["no_signal_share"] == pytest.approx(holes.mean(), abs=1e-6)
    assert f"unjudged ({n_areas} area(s) without signal" in v.reason, v.reason
    assert np.isnan(v.score_map[holes]).all() and np.isfinite(v.score_map[~holes]).all()


def test_holes_beyond_the_coverage_rule_are_an_error(good):
    """60 blocks (3.3 % of the part, class A needs 98 % judged): error, category coverage,
    never a pass and never a defect at a hole."""
    hard = _without_radiometry_with_holes(good, n_blocks=60, block=BLOCK, seed=7)
    v = defectkit.inspect(hard)
    assert (v.verdict, v.category) == ("error", "coverage"), v.reason
    share = 1 - (hard.frames == 0).all(axis=0).mean()
    assert f"zone A judged {100 * share:.1f} % of its part (needs 98 %)" in v.reason, v.reason
    assert v.judged_fraction == pytest.approx(share, abs=1e-9)


@pytest.mark.parametrize("seed", [7, 8, 9])
def test_holes_with_a_dent_give_one_region_on_it(dented, seed):
    """The same holes on the dented capture: exactly one region, on the dent, measured as
    without holes (depth 4.04 µm, area 34.8 mm²: within 2 %)."""
    cap, ref = dented
    v = defectkit.inspect(_without_radiometry_with_holes(cap, block=BLOCK, seed=seed))
    assert v.verdict == "fail" and len(v.defects) == 1, v.defects
    d = v.defects[0]
    assert _on_dent(cap, d), d
    assert d["depth_um"] == pytest.approx(ref["depth_um"], rel=0.02)
    assert d["area_mm2"] == pytest.approx(ref["area_mm2"], rel=0.02)


@pytest.mark.parametrize("offset_px", [(-4, -4), (6, 6), (12, -14)])
def test_dent_partly_inside_or_beside_a_hole_is_found(dented, offset_px):
    """A 9 px hole over the dent's centre (its corner 4 px up-left of it: the deepest
    point unseen), 6 px down-right (its rim through the dent's flank), and 2.9 mm away
    beside it: one region, on the dent, its centre within 2 px of the reference and its
    depth within 20 % of the true 4 µm (the accuracy rule), area within 25 %. Measured:
    depth 3.65, 4.07, 4.05 µm; area 36.7, 33.0, 32.5 mm² (34.8 without the hole); centre
    within 0.7 px."""
    cap, ref = dented
    cu, cv = (int(round(c)) for c in ref["centroid_px"])
    v = defectkit.inspect(_dark(cap, [(cv + offset_px[1], cu + offset_px[0])]))
    assert v.verdict == "fail" and len(v.defects) == 1, v.defects
    d = v.defects[0]
    assert _on_dent(cap, d), d
    np.testing.assert_allclose(d["centroid_px"], ref["centroid_px"], rtol=0, atol=2.0)
    assert d["depth_um"] == pytest.approx(DENT["depth_um"], rel=0.2)
    assert d["area_mm2"] == pytest.approx(ref["area_mm2"], rel=0.25)
    assert v.provenance["unjudged"]["no_signal_areas"] == 1
