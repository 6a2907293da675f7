"""Capture folders: round trips, every frame layout, and bad input naming file and field."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import tifffile
from numpy.testing import assert_array_equal
from typer.testing import CliRunner

import defectkit
from defectkit.capture import Truth
from defectkit.cli import app

runner = CliRunner()


@pytest.fixture
def capture_dir(tmp_path, make_capture):
    cap, xy = make_capture(periods=(1024, 32), steps=4, noise=False)
    h, w = cap.shape
    truth = Truth(screen_xy=xy, normal=np.tile([0.0, 0.0, -1.0], (h, w, 1)),
                  position=np.tile([0.0, 0.0, 500.0], (h, w, 1)), defect_mask=np.zeros((h, w), np.uint8),
                  defects=({"type": "dent", "center_mm": [0.0, 0.0], "radius_mm": 1.0, "depth_um": 3.0},))
    cap = defectkit.Capture(frames=cap.frames, meta=cap.meta, truth=truth)
    folder = tmp_path / "cap"
    defectkit.write_capture(folder, cap)
    return folder, cap


def test_round_trip(capture_dir):
    folder, cap = capture_dir
    back = defectkit.read_capture(folder)
    assert_array_equal(back.frames, cap.frames)
    assert back.meta == cap.meta.model_copy(update={"frames": "frames.tif"})
    assert back.truth is not None
    assert_array_equal(back.truth.screen_xy, cap.truth.screen_xy)
    assert back.truth.defects[0]["depth_um"] == 3.0
    # capture.json itself may be passed as well as the folder.
    assert_array_equal(defectkit.read_capture(folder / "capture.json").frames, cap.frames)


def test_write_refuses_to_overwrite(capture_dir):
    folder, cap = capture_dir
    before = (folder / "frames.tif").read_bytes()
    with pytest.raises(defectkit.CaptureError, match="refusing to overwrite"):
        defectkit.write_capture(folder, cap)
    assert (folder / "frames.tif").read_bytes() == before


@pytest.mark.parametrize("suffix", [".png", ".tif"])
def test_list_of_frame_files(capture_dir, suffix):
    import cv2

    folder, cap = capture_dir
    meta = json.loads((folder / "capture.json").read_text())
    names = []
    for i, f in enumerate(cap.frames):
        name = f"frame_{i:03d}{suffix}"
        if suffix == ".png":
            cv2.imwrite(str(folder / name), f)
        else:
            tifffile.imwrite(folder / name, f)
        names.append(name)
    meta["frames"] = names
    (folder / "capture.json").write_text(json.dumps(meta))
    (folder / "frames.tif").unlink()
    back = defectkit.read_capture(folder)
    assert_array_equal(back.frames, cap.frames)


def test_sixteen_bit_png_list(tmp_path, make_capture):
    import cv2

    from defectkit.sensor import Sensor

    cap, _ = make_capture(periods=(1024, 32), steps=4, noise=False,
                          sensor=Sensor(bit_depth=12, full_well_dn=3000, black_dn=50, e_per_dn=None, read_noise_dn=0))
    folder = tmp_path / "c12"
    folder.mkdir()
    names = []
    for i, f in enumerate(cap.frames):
        cv2.imwrite(str(folder / f"{i}.png"), f)
        names.append(f"{i}.png")
    doc = cap.meta.model_dump(mode="json", exclude_none=True)
    doc["frames"] = names
    (folder / "capture.json").write_text(json.dumps(doc))
    back = defectkit.read_capture(folder)
    assert back.frames.dtype == np.uint16 and back.meta.bit_depth == 12
    assert_array_equal(back.frames, cap.frames)


def test_decode_cli_writes_interface_arrays(capture_dir, tmp_path):
    folder, _ = capture_dir
    out = tmp_path / "dec.npz"
    res = runner.invoke(app, ["decode", str(folder), "--out", str(out)])
    assert res.exit_code == 0, res.output
    with np.load(out) as d:
        assert set(d.files) >= {"screen_xy", "valid", "reason", "modulation", "reflectance", "sigma_xy"}
        assert d["screen_xy"].shape == (48, 64, 2) and d["reason"].dtype == np.uint8
        assert d["valid"].all()


# ------------------------------------------------------------------------ bad input

def _edit_json(folder: Path, edit):
    doc = json.loads((folder / "capture.json").read_text())
    edit(doc)
    (folder / "capture.json").write_text(json.dumps(doc))


def _nan_k(doc):
    doc["camera"]["K"][0][0] = float("nan")


def _bad_period(doc):
    doc["sequence"][0]["period_px"] = 0.0


def _unknown_type(doc):
    doc["sequence"][3]["type"] = "checkerboard"


def _size(doc):
    doc["camera"]["size"] = [65, 48]


def _drop_entry(doc):
    doc["sequence"].pop()


def _missing_frames(doc):
    doc["frames"] = "nowhere.tif"


CASES = {
    "frame count differs from the sequence": (_drop_entry, "sequence"),
    "unknown pattern type": (_unknown_type, "sequence[3]"),
    "frame size differs from camera.size": (_size, "camera.size"),
    "NaN in K": (_nan_k, "camera.K"),
    "non-positive period": (_bad_period, "sequence[0].period_px"),
    "missing frames file": (_missing_frames, "nowhere.tif"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_json_fields_exit_2_with_one_line(capture_dir, tmp_path, case):
    folder, _ = capture_dir
    edit, field = CASES[case]
    _edit_json(folder, edit)
    res = runner.invoke(app, ["decode", str(folder), "--out", str(tmp_path / "o.npz")])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert field in lines[0]
    assert "Traceback" not in res.output
    assert not (tmp_path / "o.npz").exists()


def test_invalid_json(capture_dir, tmp_path):
    folder, _ = capture_dir
    (folder / "capture.json").write_text('{"format": "defectkit.capture/1", "camera": ')
    res = runner.invoke(app, ["decode", str(folder), "--out", str(tmp_path / "o.npz")])
    assert res.exit_code == 2
    assert "capture.json" in res.stderr and "invalid JSON" in res.stderr


def test_truncated_tiff(capture_dir, tmp_path):
    folder, _ = capture_dir
    data = (folder / "frames.tif").read_bytes()
    (folder / "frames.tif").write_bytes(data[: len(data) // 3])
    res = runner.invoke(app, ["decode", str(folder), "--out", str(tmp_path / "o.npz")])
    assert res.exit_code == 2
    assert "frames.tif" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_missing_capture_json(tmp_path):
    (tmp_path / "empty").mkdir()
    res = runner.invoke(app, ["decode", str(tmp_path / "empty"), "--out", str(tmp_path / "o.npz")])
    assert res.exit_code == 2
    assert "capture.json" in res.stderr and "no such file" in res.stderr


def test_wrong_format_tag(capture_dir):
    folder, _ = capture_dir
    _edit_json(folder, lambda d: d.__setitem__("format", "other/2"))
    with pytest.raises(defectkit.CaptureError, match="format"):
        defectkit.read_capture(folder)


def test_unknown_field_is_refused(capture_dir):
    folder, _ = capture_dir
    _edit_json(folder, lambda d: d["screen"].__setitem__("gama", 2.2))
    with pytest.raises(defectkit.CaptureError, match=r"screen\.gama"):
        defectkit.read_capture(folder)


def test_bit_depth_mismatch(capture_dir):
    folder, _ = capture_dir
    _edit_json(folder, lambda d: d.__setitem__("bit_depth", 12))
    with pytest.raises(defectkit.CaptureError, match="bit_depth"):
        defectkit.read_capture(folder)


def test_prior_behind_camera(capture_dir):
    folder, _ = capture_dir
    _edit_json(folder, lambda d: d.__setitem__("prior", {"type": "plane", "point": [0, 0, -5], "normal": [0, 0, -1]}))
    with pytest.raises(defectkit.CaptureError, match="prior"):
        defectkit.read_capture(folder)


def test_in_memory_capture_checks_shapes(make_capture):
    cap, _ = make_capture(periods=(1024, 32), steps=4, noise=False)
    with pytest.raises(defectkit.CaptureError, match="sequence"):
        defectkit.Capture(frames=cap.frames[:-1], meta=cap.meta)
    with pytest.raises(defectkit.CaptureError, match="dtype"):
        defectkit.Capture(frames=cap.frames.astype(np.float32), meta=cap.meta)
