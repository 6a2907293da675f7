"""Teach-in's input rules: N different good parts that inspection could judge, and a card
that says what N parts cannot resolve (issue 15, item 6)."""

from __future__ import annotations

import shutil

import pytest
from typer.testing import CliRunner

import defectkit
from defectkit.cli import app


def _capture(seed, **kw):
    from defectkit.synth import Scene, render

    base = {"camera": {"width": 96, "height": 72}, "seed": seed,
            "textures": [{"type": "orange_peel", "amplitude_um": 0.1, "scale_mm": 1.0, "seed": seed}]}
    base.update(kw)
    return render(Scene.model_validate(base)).capture


@pytest.fixture(scope="module")
def good_folders(tmp_path_factory):
    d = tmp_path_factory.mktemp("teach")
    return [defectkit.write_capture(d / f"good{i}", _capture(60 + i)) for i in range(3)]


def test_teach_refuses_the_same_frames_twice(tmp_path, good_folders):
    """A copied folder (a new description, the same frames) is one part, not two."""
    import json

    copy = tmp_path / "copy"
    shutil.copytree(good_folders[0], copy)
    meta = json.loads((copy / "capture.json").read_text())
    meta["description"] = "the same part, copied"
    (copy / "capture.json").write_text(json.dumps(meta))
    res = CliRunner().invoke(app, ["teach", *map(str, good_folders), str(copy), "--out", str(tmp_path / "m"),
                                   "--false-call-rate", "0.2"])
    assert res.exit_code == 2, res.output
    assert str(copy) in res.stderr and "frames.tif" in res.stderr and str(good_folders[0]) in res.stderr
    # Progress lines, then the one-line error.
    errors = [x for x in res.stderr.splitlines() if x.startswith("defectkit:")]
    assert "Traceback" not in res.output and len(errors) == 1 and res.stderr.strip().endswith(errors[0])
    assert not (tmp_path / "m").exists()


def test_teach_refuses_a_capture_inspect_would_refuse(tmp_path, good_folders):
    """An over-exposed capture: inspect answers error (health); teach names the capture."""
    bright = _capture(70, sensor={"bit_depth": 8, "full_well_dn": 2000.0, "read_noise_dn": 0.8})
    v = defectkit.inspect(bright)
    assert (v.verdict, v.category) == ("error", "health"), (v.verdict, v.reason)
    f = defectkit.write_capture(tmp_path / "bright", bright)
    res = CliRunner().invoke(app, ["teach", *map(str, good_folders), str(f), "--out", str(tmp_path / "m"),
                                   "--false-call-rate", "0.2"])
    assert res.exit_code == 2, res.output
    assert str(f) in res.stderr and "inspect would refuse" in res.stderr and "over-exposed" in res.stderr
    assert not (tmp_path / "m").exists()


def test_the_card_records_what_n_parts_cannot_resolve(tmp_path, good_folders):
    from defectkit.classifiers import load
    from defectkit.classifiers.training import teach, teach_warnings

    model = load(teach(good_folders, tmp_path / "m", false_call_rate=0.05))
    m = model.card.metrics
    assert m["resolvable_false_call_rate"] == pytest.approx(0.25, rel=1e-12, abs=0)
    assert m["warnings"] == ["3 captures resolve a part-level false-call rate of 0.25 at best; for 0.05 teach "
                             "at least 19 good parts"]
    # 19 parts resolve 1/20 = 0.05: nothing to warn of; 48 do not resolve 2 %, 49 do.
    assert teach_warnings(19, 0.05) == [] and teach_warnings(49, 0.02) == []
    assert teach_warnings(48, 0.02) and "at least 49" in teach_warnings(48, 0.02)[0]
    # train's threshold rests on the dataset's good captures: the same bound, its own words
    # (bench_transfer's rows have 45: 1/46 does not resolve 2 %).
    w = teach_warnings(45, 0.02, training=True)
    assert len(w) == 1 and "45 good captures" in w[0] and "0.022 at best" in w[0] and "at least 49" in w[0]
    assert teach_warnings(94, 0.02, training=True) == []
