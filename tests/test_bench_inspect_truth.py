"""bench_inspect's per-defect tally: regions on the dent, on the scratch, and off both."""

from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_inspect import _on_truth, _truth_line, bench_scene  # noqa: E402


def _fake(centroids):
    labels = np.zeros((64, 64), np.uint8)
    labels[10:20, 10:20] = 1                        # the dent
    labels[40, 5:60] = 2                            # a one-pixel scratch
    truth = types.SimpleNamespace(defect_mask=labels, defects=({"type": "dent"}, {"type": "scratch"}))
    cap = types.SimpleNamespace(truth=truth)
    verdict = types.SimpleNamespace(defects=[{"centroid_px": list(c)} for c in centroids])
    return verdict, cap


def test_counts_per_defect_and_false_calls():
    # (u, v): on the dent, 2 px beside the scratch's line (within the 3 px reach), far off both, off the frame
    verdict, cap = _fake([(15.0, 15.0), (30.2, 42.0), (50.0, 10.0), (-5.0, 80.0)])
    counts = _on_truth(verdict, cap)
    assert counts == {"dent": 1, "scratch": 1, "off": 2}
    assert _truth_line(counts) == "1 on the dent, 1 on the scratch, 2 false call(s) (off both)"


def test_bench_scene_holds_a_dent_and_a_scratch_at_every_size():
    for n in (256, 1024, 2236):
        scene = bench_scene(n)
        assert [d["type"] for d in scene["defects"]] == ["dent", "scratch"]
        # the 1 MP capture's footprint at every size: the shipped model judges each
        assert scene["camera"]["field_mm"] / n == 60.0 / 1024
    assert bench_scene(1024)["screen"]["size_px"] == [2560, 1440]


def test_trace_in_row_blocks_equals_the_whole_frame_trace():
    """The 5 MP bench render's mirror trace by blocks of rows is the whole frame's."""
    from bench_inspect import _trace_in_row_blocks

    from defectkit.geometry import Camera, PlanePrior, Screen, part_frame
    from defectkit.synth import Scene
    from defectkit.synth.mirror import trace_mirror
    scene = Scene.model_validate(bench_scene(256))
    st = scene.station()
    cam, scr = Camera(**st["camera"]), Screen(**st["screen"])
    frame = part_frame(PlanePrior(**st["prior"]), cam)
    surface = scene.surface()
    ext = (scene.part.size_mm[0] / 2, scene.part.size_mm[1] / 2)
    whole = trace_mirror(cam, scr, frame, surface, extent_mm=ext)
    blocks = _trace_in_row_blocks(cam, scr, frame, surface, extent_mm=ext, rows=37)
    for k in ("screen_xy", "normal", "position"):
        assert getattr(whole, k).tobytes() == getattr(blocks, k).tobytes()
