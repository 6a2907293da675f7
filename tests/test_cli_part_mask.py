"""``defectkit --version`` and ``inspect --part-mask``: the part a verdict judges."""

from __future__ import annotations

import json

import cv2
import numpy as np
from typer.testing import CliRunner

import defectkit
from defectkit.cli import app

runner = CliRunner()


def _good(tmp_path):
    from defectkit.synth import Scene, render

    scene = {"camera": {"width": 128, "height": 96, "field_mm": 36.0},
             "part": {"shape": "sphere", "radius_mm": 2000.0, "size_mm": [50.0, 38.0]},
             "textures": [{"type": "orange_peel", "amplitude_um": 0.1, "scale_mm": 1.2, "seed": 4}],
             "sensor": {"bit_depth": 8, "full_well_dn": 200.0, "read_noise_dn": 0.8}, "seed": 21}
    return defectkit.write_capture(tmp_path / "good", render(Scene.model_validate(scene)).capture)


def test_version():
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.strip() == f"defectkit {defectkit.__version__}"


def test_part_mask_option_sets_the_judged_part(tmp_path):
    path = _good(tmp_path)
    mask = np.zeros((96, 128), np.uint8)
    mask[16:80, 24:104] = 255
    cv2.imwrite(str(tmp_path / "part.png"), mask)
    res = runner.invoke(app, ["inspect", str(path), "--part-mask", str(tmp_path / "part.png"),
                              "--json", str(tmp_path / "v.json")])
    doc = json.loads((tmp_path / "v.json").read_text())
    assert res.exit_code == 0, res.output
    assert doc["verdict"] == "pass" and doc["provenance"]["part_mask"] == "option"
    assert doc["judged_fraction"] == 1.0
    # The score map covers the part only.
    v = defectkit.inspect(path, part_mask=mask > 0)
    assert np.isfinite(v.score_map[mask > 0]).all() and np.isnan(v.score_map[mask == 0]).all()


def test_part_mask_of_another_size_is_an_input_error(tmp_path):
    path = _good(tmp_path)
    cv2.imwrite(str(tmp_path / "small.png"), np.full((10, 10), 255, np.uint8))
    res = runner.invoke(app, ["inspect", str(path), "--part-mask", str(tmp_path / "small.png")])
    assert res.exit_code == 2
    doc = json.loads(res.stdout)
    assert doc["verdict"] == "error" and doc["category"] == "input" and "small.png" in doc["reason"]
