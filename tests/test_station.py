"""A real station: part masks and traceability in capture.json (capture-format.md), carried
into the verdict; setup plausibility checks that refuse a wrong setup on a dented part;
the SOFAST facet with its part mask."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
from numpy.testing import assert_array_equal
from typer.testing import CliRunner

import defectkit
from defectkit.cli import app

runner = CliRunner()

TRACE = {"part": {"id": "SN-0042", "mask": "part_mask.png"},
         "captured_at": "2026-12-15T10:00:00+01:00",
         "station": "line 3, cell 2",
         "user": {"order": "4711", "colour": "black metallic", "checks": [1, 2.5, None]},
         "description": "second shift, after the lamp change"}


# ------------------------------------------------------------------ capture.json fields

@pytest.fixture
def small(make_capture):
    cap, _ = make_capture(periods=(1024, 32), steps=4, noise=False)
    return cap


def _with_mask(cap, **meta):
    h, w = cap.shape
    mask = np.zeros((h, w), bool)
    mask[8:40, 10:50] = True
    mask[20:24, 30:34] = False             # a hole: kept as given
    fields = {k: v for k, v in TRACE.items() if k not in meta} | meta
    m = cap.meta.model_validate(cap.meta.model_dump(mode="json", exclude_none=True) | fields)
    return defectkit.Capture(frames=cap.frames, meta=m, part_mask=mask), mask


def test_traceability_fields_and_part_mask_round_trip(small, tmp_path):
    cap, mask = _with_mask(small, reference={"pixel": [3.0, 40.5], "screen_xy": [512.0, 0.0]})
    folder = defectkit.write_capture(tmp_path / "cap", cap)
    png = cv2.imread(str(folder / "part_mask.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint8 and png.shape == cap.shape and set(np.unique(png)) == {0, 255}
    back = defectkit.read_capture(folder)
    assert_array_equal(back.part_mask, mask)
    assert back.part_mask.dtype == bool and not back.part_mask.flags.writeable
    assert back.meta == cap.meta
    doc = json.loads((folder / "capture.json").read_text())
    for key, value in TRACE.items():
        assert doc[key] == value, key
    assert doc["reference"] == {"pixel": [3.0, 40.5], "screen_xy": [512.0, 0.0]}
    # Written again from what was read: the same files.
    again = defectkit.write_capture(tmp_path / "again", back)
    assert (again / "capture.json").read_text() == (folder / "capture.json").read_text()
    assert_array_equal(cv2.imread(str(again / "part_mask.png"), cv2.IMREAD_UNCHANGED), png)


def test_in_memory_mask_without_a_name_is_written_as_part_mask_png(small, tmp_path):
    h, w = small.shape
    mask = np.zeros((h, w), np.uint8)
    mask[5:30, 5:30] = 7                     # any nonzero value is the part
    cap = defectkit.Capture(frames=small.frames, meta=small.meta, part_mask=mask)
    folder = defectkit.write_capture(tmp_path / "cap", cap)
    assert json.loads((folder / "capture.json").read_text())["part"] == {"mask": "part_mask.png"}
    assert_array_equal(defectkit.read_capture(folder).part_mask, mask > 0)


def test_a_named_mask_without_its_array_is_not_written(small, tmp_path):
    cap, _ = _with_mask(small)
    bare = defectkit.Capture(frames=cap.frames, meta=cap.meta)
    with pytest.raises(defectkit.CaptureError, match="part.mask"):
        defectkit.write_capture(tmp_path / "cap", bare)
    assert not (tmp_path / "cap").exists()


def _edit_json(folder, **fields):
    doc = json.loads((folder / "capture.json").read_text())
    doc.update(fields)
    (folder / "capture.json").write_text(json.dumps(doc))


@pytest.fixture
def masked_dir(small, tmp_path):
    cap, _ = _with_mask(small)
    return defectkit.write_capture(tmp_path / "cap", cap)


@pytest.mark.parametrize("case, words", [
    ("missing", "part_mask.png: no such file"),
    ("size", "is 10 x 8 px but the camera is 64 x 48"),
    ("16-bit", "8-bit grey PNG, got 16-bit"),
    ("colour", "8-bit grey PNG, got 3 channels"),
    ("empty", "marks no pixel"),
])
def test_bad_part_mask_names_file_and_field(masked_dir, case, words):
    png = masked_dir / "part_mask.png"
    h, w = 48, 64
    if case == "missing":
        png.unlink()
    elif case == "size":
        cv2.imwrite(str(png), np.full((8, 10), 255, np.uint8))
    elif case == "16-bit":
        cv2.imwrite(str(png), np.full((h, w), 65535, np.uint16))
    elif case == "colour":
        cv2.imwrite(str(png), np.full((h, w, 3), 255, np.uint8))
    else:
        cv2.imwrite(str(png), np.zeros((h, w), np.uint8))
    with pytest.raises(defectkit.CaptureError) as err:
        defectkit.read_capture(masked_dir)
    msg = str(err.value)
    assert "capture.json: part.mask: " in msg and words in msg, msg
    res = runner.invoke(app, ["decode", str(masked_dir), "--out", str(masked_dir / "d.npz")])
    assert res.exit_code == 2 and "Traceback" not in res.output


@pytest.mark.parametrize("fields, where", [
    ({"captured_at": "15.12.2026 10:00"}, "captured_at"),
    ({"captured_at": 20261215}, "captured_at"),
    ({"user": ["not", "an", "object"]}, "user"),
    ({"part": {"id": "SN-1", "serial": "x"}}, "part.serial"),
    ({"part": {"mask": "/etc/mask.png"}}, "part.mask"),
    ({"part": {"mask": "../other/mask.png"}}, "part.mask"),
    ({"part": {"mask": "mask.tif"}}, "part.mask"),
    ({"reference": {"pixel": [64.0, 10.0], "screen_xy": [10.0, 10.0]}}, "reference.pixel"),
    ({"reference": {"pixel": [10.0, 10.0], "screen_xy": [10.0, 768.0]}}, "reference.screen_xy"),
    ({"reference": {"pixel": [10.0, 10.0]}}, "reference.screen_xy"),
])
def test_bad_traceability_fields_name_the_field(masked_dir, fields, where):
    _edit_json(masked_dir, **fields)
    with pytest.raises(defectkit.CaptureError) as err:
        defectkit.read_capture(masked_dir)
    assert f"capture.json: {where}" in str(err.value), str(err.value)


@pytest.mark.parametrize("stamp", ["2026-12-15T10:00:00+01:00", "2026-12-15T09:00:00Z", "2026-12-15T10:00:00.250",
                                   "2026-12-15"])
def test_iso_8601_times_are_kept_as_written(masked_dir, stamp):
    _edit_json(masked_dir, captured_at=stamp)
    assert defectkit.read_capture(masked_dir).meta.captured_at == stamp


def test_in_memory_mask_of_another_size_is_refused(small):
    with pytest.raises(defectkit.CaptureError, match="part.mask: a 10 x 8 mask for a 64 x 48 camera"):
        defectkit.Capture(frames=small.frames, meta=small.meta, part_mask=np.ones((8, 10), bool))


# ------------------------------------------------------------------ rendered parts

def _render(defects=(), seed=3, **kw):
    from defectkit.synth import Scene, render

    base = {"camera": {"width": 128, "height": 96, "field_mm": 36.0},
            "part": {"shape": "sphere", "radius_mm": 2000.0, "size_mm": [50.0, 38.0]},
            "textures": [{"type": "orange_peel", "amplitude_um": 0.1, "scale_mm": 1.2, "seed": 4}],
            "sensor": {"bit_depth": 8, "full_well_dn": 200.0, "read_noise_dn": 0.8},
            "defects": list(defects), "seed": seed}
    base.update(kw)
    return render(Scene.model_validate(base)).capture


DENT = {"type": "dent", "center_mm": [4.0, 3.0], "radius_mm": 1.2, "depth_um": 4.0}


@pytest.fixture(scope="module")
def dented():
    return _render([DENT])


def _traced(cap, mask, **fields):
    meta = cap.meta.model_validate(cap.meta.model_dump(mode="json", exclude_none=True) | TRACE | fields)
    return defectkit.Capture(frames=cap.frames, meta=meta, truth=cap.truth, part_mask=mask)


def test_verdict_carries_traceability_mask_source_and_zones_hash(dented, tmp_path):
    """Truth: the fields written into capture.json, the zones file's own bytes."""
    import hashlib

    whole = np.zeros(dented.shape, bool)
    whole[4:92, 4:124] = True
    folder = defectkit.write_capture(tmp_path / "cap", _traced(dented, whole))
    zones = tmp_path / "zones.json"
    zones.write_text(json.dumps({"zones": [{"name": "top", "class": "B", "polygon_px": [[10, 10], [60, 10], [60, 40]]}]}))
    res = runner.invoke(app, ["inspect", str(folder), "--zones", str(zones), "--json", str(tmp_path / "v.json")])
    assert res.exit_code == 1, res.output                # the dent fails it
    prov = json.loads((tmp_path / "v.json").read_text())["provenance"]
    assert prov["part_id"] == "SN-0042" and prov["captured_at"] == TRACE["captured_at"]
    assert prov["station"] == TRACE["station"] and prov["user"] == TRACE["user"]
    assert prov["description"] == TRACE["description"]
    assert prov["part_mask"] == "capture"
    assert prov["zones_sha256"] == hashlib.sha256(zones.read_bytes()).hexdigest()
    assert prov["health"]["source"] == "decode" and prov["health"]["part_px"] == int(whole.sum())
    # --part-mask wins over the capture's; without either the part is found automatically.
    cv2.imwrite(str(tmp_path / "opt.png"), np.where(whole, 255, 0).astype(np.uint8))
    v = defectkit.inspect(folder, part_mask=tmp_path / "opt.png")
    assert v.provenance["part_mask"] == "option"
    v = defectkit.inspect(dented)
    assert v.provenance["part_mask"] == "automatic"
    assert v.provenance["zones"] == "default" and v.provenance["zones_sha256"] is None
    assert "part_id" not in v.provenance
    # An in-memory zones document: the sha256 of its canonical JSON, the same for equal documents.
    from defectkit.zones import ZonesFile, zones_sha256

    zf = ZonesFile.model_validate(json.loads(zones.read_text()))
    v = defectkit.inspect(dented, zones=zf)
    assert v.provenance["zones"] == "in memory"
    assert v.provenance["zones_sha256"] == zones_sha256(ZonesFile.model_validate(json.loads(zones.read_text())))
    # The capture's hash covers its part mask.
    from defectkit.inspection import capture_sha256

    other = whole.copy()
    other[50, 50] = False
    assert capture_sha256(_traced(dented, other)) != capture_sha256(_traced(dented, whole))


def test_error_verdicts_carry_the_traceability_too(dented):
    cap = _traced(dented, None, part={"id": "SN-7"})
    screen = cap.meta.screen.model_copy(update={"size_px": (960, 540)})
    v = defectkit.inspect(defectkit.Capture(frames=cap.frames, meta=cap.meta.model_copy(update={"screen": screen})))
    assert v.verdict == "error"
    assert v.provenance["part_id"] == "SN-7" and v.provenance["user"] == TRACE["user"]


def test_over_exposure_is_counted_over_the_part(dented):
    """52 % of the frame (columns 0-65) clipped, the part given as columns 68-127, the dent
    at u = 77.7 px in it: over the frame it would be refused (more than half clips); over
    the part nothing clips, it is judged and the dent fails it."""
    frames = dented.frames.copy()
    frames[:, :, :66] = 255
    part = np.zeros(dented.shape, bool)
    part[:, 68:] = True
    v = defectkit.inspect(defectkit.Capture(frames=frames, meta=dented.meta), part_mask=part)
    assert v.verdict == "fail", (v.verdict, v.category, v.reason)
    assert v.provenance["health"]["part_px"] == int(part.sum())
    v = defectkit.inspect(defectkit.Capture(frames=frames, meta=dented.meta))
    assert (v.verdict, v.category) == ("error", "health") and "over-exposed: 52 % of pixels" in v.reason, v.reason


# ------------------------------------------------------------------ setup mistakes on a dented part

def _with_screen(cap, **update):
    screen = cap.meta.screen.model_copy(update=update)
    return defectkit.Capture(frames=cap.frames, meta=cap.meta.model_copy(update={"screen": screen}))


def test_the_dented_part_fails_as_given(dented, tmp_path):
    res = runner.invoke(app, ["inspect", str(defectkit.write_capture(tmp_path / "d", dented))])
    assert res.exit_code == 1, res.output


@pytest.mark.parametrize("size, words", [((960, 540), "beyond the stated 960 x 540 px screen: check screen.size_px"),
                                         ((1000, 700), "beyond the stated 1000 x 700 px screen: check screen.size_px")])
def test_screen_size_too_small_is_a_geometry_error(dented, tmp_path, size, words):
    """The screen stated at half its size (1920 x 1080 real): 75 % of the pixels decode
    beyond it. Without the check they went undecoded, the automatic part shrank to the
    corner that did decode, and the dented part passed."""
    folder = defectkit.write_capture(tmp_path / "d", _with_screen(dented, size_px=size))
    res = runner.invoke(app, ["inspect", str(folder), "--json", str(tmp_path / "v.json")])
    doc = json.loads((tmp_path / "v.json").read_text())
    assert res.exit_code == 2 and (doc["verdict"], doc["category"]) == ("error", "geometry"), doc["reason"]
    assert words in doc["reason"], doc["reason"]


@pytest.mark.parametrize("pitch", [2.5, 25.0, 0.25 / 25.4])
def test_screen_pitch_in_another_unit_names_the_pitch(dented, pitch):
    """0.25 mm written in cm, as 25 (the issue's mistake), in inches: the decoded spread
    and the one the stated pitch predicts differ by 10, 100 and 25.4 times."""
    v = defectkit.inspect(_with_screen(dented, pitch_mm=(pitch, pitch)))
    assert (v.verdict, v.category) == ("error", "geometry"), (v.verdict, v.category, v.reason)
    assert "check screen.pitch_mm" in v.reason, v.reason


def test_the_screen_region_check_passes_real_setups(shared_data, dented):
    from defectkit import checks

    folder = shared_data / "sofast-facet"
    cap = defectkit.read_capture(folder)
    mask = np.load(folder / "expected.npz")["mask"].astype(bool)
    dec = defectkit.decode(cap)
    checks.check_screen_region(cap, dec, mask)
    checks.check_screen_region(cap, dec)
    checks.check_screen_region(dented, defectkit.decode(dented))
    curved = _render(seed=4, part={"shape": "sphere", "radius_mm": 300.0, "size_mm": [50.0, 38.0]})
    checks.check_screen_region(curved, defectkit.decode(curved))     # spread x2.7 of the plane's


LENIENT = {"name": "rest", "class": "C", "rules": {"max_area_mm2": 1e6, "max_depth_um": 1e6},
           "min_judged_fraction": 0.0}


@pytest.mark.parametrize("polygon, words", [
    ([[100.0, 0.0], [120.0, 0.0], [120.0, 15.0], [100.0, 15.0]], "lies wholly outside the 128 x 96 px image"),
    ([[0.0, -2.0], [30.0, -2.0], [30.0, 10.0], [0.0, 10.0]], "% outside the 128 x 96 px image"),
])
def test_zone_outside_the_image_never_lets_a_lenient_default_judge(dented, tmp_path, polygon, words):
    """A strict zone meant for the dent, drawn (partly) off the part, with a lenient
    default: without the check the default tolerated the dent and the part passed."""
    folder = defectkit.write_capture(tmp_path / "d", dented)
    zones = tmp_path / "zones.json"
    zones.write_text(json.dumps({"zones": [{"name": "visible", "class": "A", "polygon_mm": polygon}],
                                 "default": LENIENT}))
    res = runner.invoke(app, ["inspect", str(folder), "--zones", str(zones)])
    assert res.exit_code == 2, res.output
    assert f"{zones}: zones[0].polygon_mm: zone 'visible'" in res.stderr and words in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_partly_outside_says_how_much(dented):
    from defectkit.zones import ZonesFile, rasterize_zones

    H, W = dented.shape      # 128 x 96: the polygon spans u -64.5..63.5, half of it outside
    zf = ZonesFile.model_validate({"zones": [{"name": "half", "polygon_px": [[-64.5, 10], [63.5, 10], [63.5, 50],
                                                                             [-64.5, 50]]}]})
    with pytest.raises(defectkit.InputError, match=r"zones\[0\].polygon_px: zone 'half' lies 50.0 % outside"):
        rasterize_zones(zf, dented)
    # Along the image's border (pixel edges at -0.5 and W - 0.5) is inside.
    border = ZonesFile.model_validate({"zones": [{"name": "all", "polygon_px": [[-0.5, -0.5], [W - 0.5, -0.5],
                                                                              [W - 0.5, H - 0.5], [-0.5, H - 0.5]]}]})
    label, _ = rasterize_zones(border, dented)
    assert (label == 1).all()


@pytest.mark.parametrize("doc, field, words", [
    ({"zones": [{"name": "bow", "polygon_mm": [[0, 0], [10, 10], [10, 0], [0, 10]]}]}, "zones[0].polygon_mm",
     "intersects itself"),
    ({"zones": [{"name": "a", "polygon_px": [[0, 0], [9, 0], [9, 9], [0, 9]]},
                {"name": "a", "polygon_px": [[20, 0], [29, 0], [29, 9]]}]}, "zones[1].name", "'a' is also the name"),
    ({"zones": [{"name": "default", "polygon_px": [[0, 0], [9, 0], [9, 9]]}]}, "zones[0].name", "default.name"),
])
def test_bad_zone_shapes_are_refused_at_load(dented, tmp_path, doc, field, words):
    from defectkit.zones import ZonesFile, load_zones, rasterize_zones

    path = tmp_path / "zones.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(defectkit.InputError) as err:
        load_zones(path)
    assert str(err.value).startswith(f"{path}: {field}: ") and words in str(err.value), str(err.value)
    with pytest.raises(defectkit.InputError, match=words):          # in memory: at rasterising
        rasterize_zones(ZonesFile.model_validate(doc), dented)
    v = defectkit.inspect(dented, zones=path)
    assert (v.verdict, v.category) == ("error", "input") and field in v.reason


def test_a_simple_concave_polygon_is_not_self_intersecting():
    from defectkit.zones import _segments_cross

    L = np.array([[0, 0], [10, 0], [10, 2], [2, 2], [2, 10], [0, 10]], float)
    assert _segments_cross(L) is None
    assert _segments_cross(np.array([[0, 0], [4, 0], [4, 4]], float)) is None


def test_focal_length_in_mm_names_camera_K(dented):
    """fx = fy = 16 (a 16 mm lens, written in mm instead of pixels): a 152° field of view
    on 128 px. The verdict names camera.K, not a pixel footprint."""
    cam = dented.meta.camera
    K = ((16.0, 0.0, 63.5), (0.0, 16.0, 47.5), (0.0, 0.0, 1.0))
    meta = dented.meta.model_copy(update={"camera": cam.model_copy(update={"K": K})})
    v = defectkit.inspect(defectkit.Capture(frames=dented.frames, meta=meta))
    assert (v.verdict, v.category) == ("error", "input"), v.reason
    assert "camera.K" in v.reason and "field of view" in v.reason and "nan" not in v.reason, v.reason


def test_footprint_that_cannot_be_measured_names_camera_K(dented, monkeypatch):
    """Sight rays that miss the prior give no footprint: the cause named is K (and the
    prior), never 'footprint nan'."""
    from defectkit import checks

    monkeypatch.setattr(checks, "intersect_plane", lambda rays, p, n: np.full((len(rays), 3), np.nan))
    v = defectkit.inspect(dented)
    assert (v.verdict, v.category) == ("error", "input") and "camera.K" in v.reason and "nan" not in v.reason


# ------------------------------------------------------------------ SOFAST with its part mask

@pytest.fixture(scope="module")
def sofast_masked(shared_data, tmp_path_factory):
    """A copy of the SOFAST facet capture with OpenCSP's processed pixels as part.mask."""
    src = shared_data / "sofast-facet"
    folder = tmp_path_factory.mktemp("sofast") / "facet"
    shutil.copytree(src, folder, ignore=shutil.ignore_patterns("expected.npz"))
    mask = np.load(src / "expected.npz")["mask"].astype(bool)
    cv2.imwrite(str(folder / "part_mask.png"), np.where(mask, 255, 0).astype(np.uint8))
    doc = json.loads((folder / "capture.json").read_text())
    doc["part"] = {"id": "NSTTF facet", "mask": "part_mask.png"}
    doc["captured_at"] = "2023-01-13T12:00:00-07:00"
    (folder / "capture.json").write_text(json.dumps(doc, indent=1))
    return folder, mask


def test_sofast_with_its_part_mask_is_refused_for_scale_with_the_parts_health(sofast_masked, tmp_path):
    """The facet's pixels are 14.3 mm wide (the shipped model: 0.24-0.35 mm): the answer
    is that scale, category model, never 'out of focus'. The health over the part (7105
    px) reads B/A 0.702 (x) and 0.408 (y), measured before decoding from the finest
    period's frames; the decode's own modulation over the same pixels gives the same
    figures (0.702, 0.408; the issue: 0.70 / 0.41); over the whole frame it was 0.034."""
    folder, mask = sofast_masked
    assert defectkit.read_capture(folder).part_mask.sum() == mask.sum() == 7105
    res = runner.invoke(app, ["inspect", str(folder), "--json", str(tmp_path / "v.json")])
    doc = json.loads((tmp_path / "v.json").read_text())
    assert res.exit_code == 2
    assert (doc["verdict"], doc["category"]) == ("error", "model"), doc["reason"]
    assert "pixel footprint is 14.3 mm" in doc["reason"] and "focus" not in doc["reason"], doc["reason"]
    prov = doc["provenance"]
    assert prov["part_mask"] == "capture" and prov["part_id"] == "NSTTF facet"
    health = prov["health"]
    assert health["source"] == "frames" and health["part_px"] == 7105 and health["over_exposed"] == 0.0
    np.testing.assert_allclose(health["modulation_median"], [0.70, 0.41], rtol=0, atol=0.01)
    from defectkit import checks

    cap = defectkit.read_capture(folder)
    decoded = checks.decoded_health(defectkit.decode(cap), mask)
    np.testing.assert_allclose(decoded["modulation_median"], health["modulation_median"], rtol=0, atol=0.002)
    assert decoded["decoded"] > 0.99


# ------------------------------------------------------------------ judged_fraction

def test_judged_fraction_over_the_captures_part_mask_with_a_scratch(tmp_path):
    """A 20 x 15 mm part in the middle of a 36 mm field (30 % of the frame; background
    around it), a 0.3 mm wide, 3 µm deep scratch across it, the part's true pixels as the
    capture's own part.mask. Truth: every part pixel is judged (judged_fraction 1.0, not
    0.30), the scratch (which scatters: no pixel on it decodes) fails the part where it
    is. Measured: judged 1.0; a scratch and a scatter defect over it."""
    scratch = {"type": "scratch", "start_mm": [-5.0, -2.0], "end_mm": [4.0, 3.0], "width_mm": 0.3, "depth_um": 3.0}
    cap = _render([scratch], seed=7, part={"shape": "sphere", "radius_mm": 2000.0, "size_mm": [20.0, 15.0]})
    truth_part = np.isfinite(cap.truth.position[..., 0])
    assert 0.25 < truth_part.mean() < 0.35
    folder = defectkit.write_capture(tmp_path / "scratched", _traced(cap, truth_part))
    res = runner.invoke(app, ["inspect", str(folder), "--json", str(tmp_path / "v.json"),
                              "--score-map", str(tmp_path / "s.npz")])
    doc = json.loads((tmp_path / "v.json").read_text())
    assert res.exit_code == 1 and doc["verdict"] == "fail", doc["reason"]
    assert doc["provenance"]["part_mask"] == "capture"
    assert doc["judged_fraction"] == pytest.approx(1.0, abs=0.005)
    score = np.load(tmp_path / "s.npz")["score"]
    # Judged everywhere on the part (+inf: a tile beyond the model's fitted range, a defect).
    assert not np.isnan(score[truth_part]).any() and np.isnan(score[~truth_part]).all()
    on_scratch = cap.truth.defect_mask > 0
    hit = [d for d in doc["defects"] if d["severity"] == "reject"
           and on_scratch[d["bbox_px"][1]:d["bbox_px"][3] + 1, d["bbox_px"][0]:d["bbox_px"][2] + 1].any()]
    assert hit, doc["defects"]
