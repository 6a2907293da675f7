"""Inline inspection: found and located defects, zones, fail-safety, CLI, report, demo."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

import defectkit
from defectkit.cli import app
from defectkit.geometry import intersect_plane, part_frame, project_points, sight_rays
from defectkit.zones import ZonesFile, rasterize_zones

runner = CliRunner()


def scene(defects=(), seed=0, **kw):
    from defectkit.synth import Scene

    base = {"camera": {"width": 128, "height": 96, "field_mm": 36.0},
            "part": {"shape": "sphere", "radius_mm": 2000.0, "size_mm": [50.0, 38.0]},
            "textures": [{"type": "orange_peel", "amplitude_um": 0.1, "scale_mm": 1.2, "seed": 4}],
            "sensor": {"bit_depth": 8, "full_well_dn": 200.0, "read_noise_dn": 0.8},
            "defects": list(defects), "seed": seed}
    base.update(kw)
    return Scene.model_validate(base)


def rendered(defects=(), seed=0, **kw):
    from defectkit.synth import render

    return render(scene(defects, seed, **kw)).capture


@pytest.fixture(scope="module")
def good_capture():
    return rendered(seed=21)


def test_good_part_passes(good_capture):
    v = defectkit.inspect(good_capture)
    assert v.verdict == "pass", v.reason
    assert v.defects == [] and v.zones[0]["verdict"] == "pass"
    assert set(v.timing_ms) >= {"read", "decode", "normals", "features", "classify", "zones", "total"}
    doc = v.to_json()
    assert doc["format"] == "defectkit.verdict/1" and doc["model"]["sha256"]
    assert len(doc["provenance"]["capture_sha256"]) == 64


@pytest.mark.parametrize("depth_um, centre", [(2.5, (4.0, 3.0)), (4.0, (-6.0, -2.0)), (8.0, (2.0, -5.0))])
def test_dent_found_located_and_depth_within_20_percent(depth_um, centre):
    radius = 1.2
    cap = rendered([{"type": "dent", "center_mm": list(centre), "radius_mm": radius, "depth_um": depth_um}], seed=3)
    v = defectkit.inspect(cap)
    assert v.verdict == "fail", v.reason
    frame = part_frame(cap.prior, cap.camera)
    true_uv = project_points(cap.camera, frame.to_camera(np.array([centre[0], centre[1], 0.0])))
    px_per_mm = cap.camera.K[0][0] / 500.0          # focal length over distance
    best = min(v.defects, key=lambda d: np.hypot(d["centroid_px"][0] - true_uv[0], d["centroid_px"][1] - true_uv[1]))
    dist_mm = np.hypot(best["centroid_px"][0] - true_uv[0], best["centroid_px"][1] - true_uv[1]) / px_per_mm
    assert dist_mm <= radius
    assert best["depth_um"] == pytest.approx(depth_um, rel=0.2)
    assert best["class"] in ("dent", "crater", "pore")


def test_the_verdicts_threshold_is_the_cards_for_the_parts_tile_count(good_capture):
    """The shipped card's threshold grows with a part's count of judged tiles; the verdict
    applies and reports the one for this part, and a card whose law is steep enough to put
    it above the part's score passes a part the flat threshold would call."""
    import dataclasses

    from defectkit.classifiers import default_model_dir, load

    model = load(default_model_dir())
    assert model.card.threshold_log_slope > 0
    v = defectkit.inspect(good_capture, model=model)
    n = v.provenance["judged_tiles"]
    assert n > 0
    assert v.threshold == pytest.approx(model.card.threshold_at(n), rel=1e-12, abs=0)
    assert v.score <= v.threshold
    # A card whose flat threshold sits just under this part's score calls it; with a law
    # that lifts the threshold at this count (reference count n / 4) it passes.
    low = dataclasses.replace(model, card=model.card.model_copy(
        update={"threshold": 0.9 * v.score, "threshold_log_slope": 0.0}))
    assert defectkit.inspect(good_capture, model=low).verdict == "fail"
    lifted = dataclasses.replace(model, card=model.card.model_copy(
        update={"threshold": 0.9 * v.score, "threshold_tiles": n / 4, "threshold_min_tiles": 1,
                "threshold_log_slope": 3.0}))
    w = defectkit.inspect(good_capture, model=lifted)
    assert w.verdict == "pass" and w.threshold > w.score, (w.reason, w.threshold, w.score)


@pytest.mark.parametrize("radius", [0.3, 0.42])
def test_inspect_counts_tiles_for_its_threshold_as_the_law_was_fitted(good_capture, radius):
    """A round part that does not fill the frame: inspect also judges rim tiles on their
    part pixels, but the count it moves the threshold by is the one training and
    evaluation count (tiles at least min_valid_fraction valid), the count the law was
    fitted on."""
    import dataclasses

    from defectkit.classifiers import default_model_dir, load
    from defectkit.classifiers.training import capture_maps, part_score
    from defectkit.features import tile_features

    model = load(default_model_dir())
    h, w = good_capture.frames.shape[1:]
    v, u = np.mgrid[0:h, 0:w]
    mask = (u - w / 2) ** 2 + (v - h / 2) ** 2 < (radius * w) ** 2
    cap = dataclasses.replace(good_capture, part_mask=mask)
    fm, _, _ = capture_maps(cap, model.spec)
    expected = part_score(model, tile_features(fm, spec=model.spec)).n_tiles
    verdict = defectkit.inspect(cap, model=model)
    assert 0 < expected < 35
    assert verdict.provenance["judged_tiles"] == expected
    assert verdict.threshold == pytest.approx(model.card.threshold_at(expected), rel=1e-12, abs=0)


def test_zone_polygon_lands_within_one_pixel(good_capture):
    cap = good_capture
    poly = [[-9.0, -6.5], [11.0, -7.0], [8.0, 9.0], [-7.5, 6.0]]
    zf = ZonesFile.model_validate({"zones": [{"name": "z", "class": "A", "polygon_mm": poly}]})
    label, _ = rasterize_zones(zf, cap)
    # Truth: each pixel's ray meets the prior plane at a part-frame point; is it inside?
    frame = part_frame(cap.prior, cap.camera)
    pts = frame.to_part(intersect_plane(sight_rays(cap.camera), frame.origin, frame.normal))[..., :2]
    from matplotlib.path import Path as MPath

    inside = MPath(np.array(poly)).contains_points(pts.reshape(-1, 2)).reshape(label.shape)
    wrong = (label == 1) != inside
    # Every disagreement lies within one pixel of the true boundary.
    from scipy import ndimage

    edge = inside ^ ndimage.binary_erosion(inside)
    near = ndimage.binary_dilation(edge | (inside ^ ndimage.binary_dilation(inside)), iterations=1)
    assert inside.sum() > 1000
    assert not (wrong & ~near).any()


def test_zones_judge_where_the_defect_is():
    cap = rendered([{"type": "dent", "center_mm": [4.0, 3.0], "radius_mm": 1.2, "depth_um": 4.0}], seed=3)
    tolerant = {"zones": [{"name": "hidden", "class": "C", "polygon_mm": [[0, 0], [10, 0], [10, 8], [0, 8]],
                           "rules": {"max_area_mm2": 50.0, "max_depth_um": 10.0}}],
                "default": {"name": "visible", "class": "A"}}
    v = defectkit.inspect(cap, zones=ZonesFile.model_validate(tolerant))
    assert v.verdict == "pass", v.reason
    assert v.defects and v.defects[0]["zone"] == "hidden" and v.defects[0]["severity"] == "tolerated"
    strict = {"zones": [{"name": "hidden", "class": "C", "polygon_mm": [[0, 0], [10, 0], [10, 8], [0, 8]],
                         "rules": {"max_area_mm2": 50.0, "max_depth_um": 2.0}}]}
    v = defectkit.inspect(cap, zones=ZonesFile.model_validate(strict))
    assert v.verdict == "fail" and "depth" in v.defects[0]["why"]
    imperceptible = {"zones": [], "default": {"name": "A", "class": "A", "rules": {"perceptibility": 1e6}}}
    assert defectkit.inspect(cap, zones=ZonesFile.model_validate(imperceptible)).verdict == "pass"


# ------------------------------------------------------------------ fail-safety

def _meta(cap, **update):
    return cap.meta.model_copy(update=update)


def test_corrupted_captures_never_pass(good_capture, tmp_path, tile_column_edges):
    """Each corruption gives ``error`` for its own reason, by category: a verdict that is
    ``error`` for another reason (an internal crash, say) does not count."""
    cap = good_capture
    whole = np.ones(cap.shape, bool)
    # Half dark at the camera's black level (a real sensor's dark is its offset, not 0 DN)
    # left of the tile edge nearest column 80, with the whole frame given as the part:
    # the 128 - e columns right of it can be judged.
    cols = tile_column_edges(cap)
    e = int(cols[np.argmin(np.abs(cols - 80))])
    half_dark = np.where(np.arange(128)[None, None] < e, 4, cap.frames).astype(np.uint8)
    bad = {  # name: (capture, part mask, category, words of the reason)
        "black": (defectkit.Capture(frames=np.zeros_like(cap.frames), meta=cap.meta), None, "decode", "decodes"),
        "saturated": (defectkit.Capture(frames=np.full_like(cap.frames, 255), meta=cap.meta), None, "health",
                      "over-exposed"),
        "shuffled": (defectkit.Capture(frames=cap.frames[np.random.default_rng(0).permutation(len(cap.frames))],
                                       meta=cap.meta), None, "health", "motion"),
        "half dark": (defectkit.Capture(frames=half_dark, meta=cap.meta), whole, "coverage",
                      f"judged {100 * (128 - e) / 128:.1f} %"),
        "no prior": (defectkit.Capture(frames=cap.frames, meta=_meta(cap, prior=None)), None, "input", "prior"),
    }
    for name, (c, mask, category, words) in bad.items():
        v = defectkit.inspect(c, part_mask=mask)
        assert (v.verdict, v.category) == ("error", category), (name, v.verdict, v.category, v.reason)
        assert words in v.reason, (name, v.reason)
    v = defectkit.inspect(bad["half dark"][0], part_mask=whole)
    assert v.judged_fraction == pytest.approx((128 - e) / 128, abs=0.01)   # the truth: the lit columns
    # Motion: the y-axis half of the sequence shifted by 1 and 3 px. Motion shows only where
    # the image has structure, here the part's edges inside the field.
    edged = rendered(seed=5, part={"shape": "sphere", "radius_mm": 2000.0, "size_mm": [30.0, 22.0]})
    assert defectkit.inspect(edged).verdict == "pass"
    for shift in (1, 3):
        moved = edged.frames.copy()
        moved[12:] = np.roll(moved[12:], shift, axis=2)
        v = defectkit.inspect(defectkit.Capture(frames=moved, meta=edged.meta))
        assert (v.verdict, v.category) == ("error", "health") and "motion" in v.reason, (shift, v.reason)


def test_internal_error_surfaces_as_internal(good_capture, tmp_path, monkeypatch):
    """A feature kernel that crashes gives ``error`` with category ``internal`` (never
    ``pass``, never dressed as a health or decode problem); the CLI exits 2, one line."""
    import importlib

    fx = importlib.import_module("defectkit.features._extraction")

    def broken(*a, **k):
        raise RuntimeError("kernel exploded")

    # The kernels feature_maps calls by these names: the shape operator of every scale
    # (what ``curvature`` runs), the inclination.
    for name in ("_smoothed_shape_operator", "inclination"):
        monkeypatch.setattr(fx, name, broken)
    v = defectkit.inspect(good_capture)
    assert (v.verdict, v.category) == ("error", "internal"), (v.verdict, v.category, v.reason)
    assert "RuntimeError" in v.reason and "kernel exploded" in v.reason
    assert v.to_json()["category"] == "internal"
    folder = defectkit.write_capture(tmp_path / "good", good_capture)
    res = runner.invoke(app, ["inspect", str(folder)])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert "internal error" in res.stderr and "kernel exploded" in res.stderr


def test_screen_pitch_in_the_wrong_unit_is_a_geometry_error():
    """25 mm written for a 0.25 mm screen pitch on a dented part: every normal is far off
    the prior's, so the verdict is error, category geometry, never pass (nor a fail that
    blames the part for a wrong setup)."""
    dented = rendered([{"type": "dent", "center_mm": [4.0, 3.0], "radius_mm": 1.2, "depth_um": 4.0}], seed=3)
    assert defectkit.inspect(dented).verdict == "fail"
    screen = dented.meta.screen.model_copy(update={"pitch_mm": (25.0, 25.0)})
    v = defectkit.inspect(defectkit.Capture(frames=dented.frames, meta=_meta(dented, screen=screen)))
    assert (v.verdict, v.category) == ("error", "geometry"), (v.verdict, v.category, v.reason)
    assert "pitch" in v.reason


def test_principal_point_off_the_sensor_names_camera_K(good_capture):
    cam = good_capture.meta.camera
    K = tuple(tuple(r) for r in cam.K)
    for cx, cy in ((-500.0, K[1][2]), (K[0][2], 96.0 + 300.0)):
        bad_K = ((K[0][0], 0.0, cx), (0.0, K[1][1], cy), (0.0, 0.0, 1.0))
        meta = _meta(good_capture, camera=cam.model_copy(update={"K": bad_K}))
        v = defectkit.inspect(defectkit.Capture(frames=good_capture.frames, meta=meta))
        assert (v.verdict, v.category) == ("error", "input"), (v.verdict, v.category, v.reason)
        assert "camera.K" in v.reason and "principal point" in v.reason, v.reason


def test_cli_exit_codes_and_files(good_capture, tmp_path):
    good = tmp_path / "good"
    defectkit.write_capture(good, good_capture)
    out = tmp_path / "v.json"
    res = runner.invoke(app, ["inspect", str(good), "--json", str(out), "--score-map", str(tmp_path / "s.npz"),
                              "--report", str(tmp_path / "r.html")])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert doc["verdict"] == "pass" and doc["capture"] == str(good)
    with np.load(tmp_path / "s.npz") as d:
        assert d["score"].shape == (96, 128)
    html = (tmp_path / "r.html").read_text()
    assert html.count("data:image/png;base64,") >= 5
    dented = tmp_path / "dented"
    defectkit.write_capture(dented, rendered([{"type": "dent", "center_mm": [4.0, 3.0], "radius_mm": 1.2,
                                               "depth_um": 4.0}], seed=3))
    res = runner.invoke(app, ["inspect", str(dented)])
    assert res.exit_code == 1
    # Truncated frames: exit 2, one line, no traceback.
    data = (good / "frames.tif").read_bytes()
    (good / "frames.tif").write_bytes(data[: len(data) // 2])
    res = runner.invoke(app, ["inspect", str(good)])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert "error" in res.stderr and "frames.tif" in res.stderr
    res = runner.invoke(app, ["inspect", str(dented), "--zones", str(tmp_path / "nope.json")])
    assert res.exit_code == 2 and "nope.json" in res.stderr


def test_inline_path_computes_only_the_models_families(tmp_path, good_capture, monkeypatch):
    """A model whose spec names inclination and curvature: the inline path never runs
    the AR, LBP or GLCM kernels, and still finds the dent."""
    import importlib

    from defectkit.classifiers import load
    from defectkit.classifiers.training import teach
    from defectkit.features import FeatureSpec

    paths = [defectkit.write_capture(tmp_path / f"good{i}", rendered(seed=30 + i)) for i in range(3)]
    spec = FeatureSpec().model_copy(update={"families": ("inclination", "curvature")})
    model = load(teach(paths, tmp_path / "model", spec=spec))
    assert model.spec.families == ("inclination", "curvature")

    def forbidden(*a, **k):
        raise AssertionError("the inline path computed a family the model does not name")

    fx = importlib.import_module("defectkit.features._extraction")    # the module, not the function
    for name in ("fit_ar", "ar_residual", "local_energy", "lbp_histograms", "glcm_tiles", "glcm_properties"):
        monkeypatch.setattr(fx, name, forbidden)
    good = defectkit.inspect(good_capture, model=model)
    assert good.verdict == "pass", good.reason
    dented = rendered([{"type": "dent", "center_mm": [3.0, -2.0], "radius_mm": 1.5, "depth_um": 6.0}], seed=5)
    bad = defectkit.inspect(dented, model=model)
    assert bad.verdict == "fail", bad.reason


def test_model_refuses_a_foreign_scale(tmp_path):
    """A model fitted at ~0.28 mm per pixel on the 0.3 mm feature grid judges finer cameras
    down to 0.3 / 6.5 mm (averaged onto its grid) and coarser ones up to 1.5 x its range;
    beyond, the verdict is error, naming the scales, never a pass."""
    from defectkit.classifiers import load
    from defectkit.classifiers.training import teach

    # Six good parts: with two, the cross-fitted threshold is the larger of two worst tiles,
    # which a third good part exceeds about one time in three (measured: seeds 50-52 all
    # above it with 2, two of three pass with 4, all with 6).
    paths = [defectkit.write_capture(tmp_path / f"good{i}", rendered(seed=40 + i)) for i in range(6)]
    model = load(teach(paths, tmp_path / "model"))
    lo, hi = model.card.pixel_mm
    np.testing.assert_allclose([lo, hi], 36.0 / 128, rtol=0.03, atol=0)
    np.testing.assert_allclose(model.card.accepts_pixel_mm, [0.3 / 6.5, 1.5 * hi], rtol=1e-9, atol=0)
    for field, shown in ((3.8, "0.0299 mm"), (64.0, "0.5")):     # 0.030 and 0.50 mm per pixel
        far = rendered([{"type": "dent", "center_mm": [0.5, 0.3], "radius_mm": 0.5, "depth_um": 6.0}], seed=3,
                       camera={"width": 128, "height": 96, "field_mm": field})
        v = defectkit.inspect(far, model=model)
        assert (v.verdict, v.category) == ("error", "model"), (v.verdict, v.category, v.reason)
        assert "mm per pixel" in v.reason and shown in v.reason, v.reason
    assert defectkit.inspect(rendered(seed=50), model=model).verdict == "pass"


def test_deadline_gives_timeout(good_capture):
    v = defectkit.inspect(good_capture, deadline_ms=0.001)
    assert (v.verdict, v.category) == ("error", "timeout") and v.reason.startswith("timeout"), v.reason


def test_inline_path_imports_no_heavy_code(tmp_path, good_capture):
    folder = tmp_path / "c"
    defectkit.write_capture(folder, good_capture)
    code = ("import sys, defectkit; v = defectkit.inspect(sys.argv[1]); "
            "bad = [m for m in ('mitsuba', 'drjit', 'matplotlib', 'skl2onnx', 'onnx.helper', "
            "'defectkit.classifiers.training', 'defectkit.synth.mitsuba_render', 'sklearn', 'scipy.stats') "
            "if m in sys.modules]; "
            "print(v.verdict, ','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code, str(folder)], capture_output=True, text=True, check=True,
                         cwd=tmp_path)  # not the repo root: its defectkit/ lacks the mapped subpackages
    verdict, _, bad = out.stdout.strip().partition(" ")
    assert verdict == "pass" and bad == ""


def test_demo_runs(tmp_path):
    res = runner.invoke(app, ["demo", "--out", str(tmp_path / "d")])
    assert res.exit_code == 0, res.output
    assert "good: pass" in res.output and "dented: fail" in res.output
    for f in ("good.report.html", "dented.report.html", "good.verdict.json", "zones.json"):
        assert (tmp_path / "d" / f).exists()
    res = runner.invoke(app, ["demo", "--out", str(tmp_path / "d")])
    assert res.exit_code == 2 and "earlier demo" in res.stderr


@pytest.mark.slow
def test_report_renders_in_headless_chromium(tmp_path, good_capture):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("chromium not installed (Debian package 'chromium'); .ci/run installs it")
    from defectkit.report import write_report

    v = defectkit.inspect(good_capture)
    page = write_report(v, tmp_path / "r.html")
    # Count images that decoded (naturalWidth > 0) by dumping the DOM after a script runs.
    probe = tmp_path / "probe.html"
    probe.write_text(page.read_text().replace("</body>", "<script>document.title = 'loaded:' + "
                     "[...document.images].filter(i => i.complete && i.naturalWidth > 0).length + '/' + "
                     "document.images.length;</script></body>"))
    out = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                          "--disable-component-update", "--disable-sync", "--no-first-run",
                          f"--user-data-dir={tmp_path / 'profile'}", "--dump-dom", probe.as_uri()],
                         capture_output=True, text=True, timeout=120)
    import re

    m = re.search(r"<title>loaded:(\d+)/(\d+)</title>", out.stdout)
    assert m, out.stderr[-500:]
    assert m.group(1) == m.group(2) and int(m.group(2)) >= 5
