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
