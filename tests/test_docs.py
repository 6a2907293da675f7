"""Every format page in docs/ carries a complete example that the library's own loader
reads; the CLI's --out, progress, synth --scene and the train/teach class messages."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import defectkit
from defectkit.cli import app

DOCS = Path(__file__).resolve().parents[1] / "docs"
PAGES = ("capture", "zones", "scene", "distribution", "station", "plan", "board")


def examples(page: str) -> list[dict]:
    text = (DOCS / f"{page}.md").read_text(encoding="utf-8")
    blocks = re.findall(r"^```json example\n(.*?)^```$", text, flags=re.S | re.M)
    assert blocks, f"docs/{page}.md has no ```json example block"
    return [json.loads(b) for b in blocks]


def _write(tmp_path, doc, name="example.json") -> Path:
    p = tmp_path / name
    p.write_text(json.dumps(doc), encoding="utf-8")
    return p


@pytest.fixture(scope="module")
def capture_folder(tmp_path_factory):
    from defectkit.synth import Scene, render

    folder = tmp_path_factory.mktemp("cap") / "part"
    scene = Scene.model_validate(examples("scene")[0])
    defectkit.write_capture(folder, render(scene).capture)
    return folder


def test_every_format_has_a_page():
    for page in PAGES + ("tutorial",):
        assert (DOCS / f"{page}.md").is_file(), page


def test_capture_example(tmp_path):
    from defectkit.capture import CaptureMeta
    from defectkit.io import read_capture_meta

    (doc,) = examples("capture")
    # part, captured_at, user and reference are being added to capture.json by the
    # traceability work (capture-format.md); until that lands the schema lacks them.
    pending = {"part", "captured_at", "user", "reference"} - set(CaptureMeta.model_fields)
    meta = read_capture_meta(_write(tmp_path, {k: v for k, v in doc.items() if k not in pending}, "capture.json"))
    assert len(meta.sequence) == 26 and meta.camera.size == (128, 96)
    assert meta.station == "line 3, cell 2"
    for key in set(doc) - pending:
        assert key in CaptureMeta.model_fields, key


def test_zones_example(tmp_path, capture_folder):
    from defectkit.zones import load_zones, rasterize_zones

    z = load_zones(_write(tmp_path, examples("zones")[0], "zones.json"))
    assert [x.name for x in z.zones] == ["visible centre", "label window"] and z.default.cls == "C"
    label, order = rasterize_zones(z, defectkit.read_capture(capture_folder))
    assert label[30, 35] == 2           # later zones win: the window over the centre
    assert (label == 1).any() and (label == 0).any()


def test_scene_example(tmp_path, capture_folder):
    from defectkit.synth import load_scene

    s = load_scene(_write(tmp_path, examples("scene")[0], "scene.json"))
    assert [d.type for d in s.defects] == ["dent", "scratch"]
    truth = defectkit.read_capture(capture_folder).truth
    assert truth is not None and int(truth.defect_mask.max()) == 2


def test_distribution_example(tmp_path):
    from defectkit.synth import load_distribution

    d = load_distribution(_write(tmp_path, examples("distribution")[0], "distribution.json"))
    assert [c.type for c in d.defects] == ["dent", "scratch"] and d.width == 96


def test_station_example(tmp_path, capture_folder):
    from defectkit._validation import load_document
    from defectkit.calibrate import StationFile, apply_station

    p = _write(tmp_path, examples("station")[0], "station.json")
    st = load_document(p, StationFile)
    assert st.station == "line 3, cell 2"
    out = apply_station(p, capture_folder, tmp_path / "applied")
    cap = defectkit.read_capture(out)
    assert cap.meta.station == "line 3, cell 2" and cap.camera.K[0][0] == 1777.8


def test_plan_example(tmp_path):
    from defectkit.plan import load_station, plan

    st = load_station(_write(tmp_path, examples("plan")[0], "plan.json"))
    p = plan(st)
    assert np.isfinite(p.sigma_slope_urad) and p.smallest_dent_um > 0


def test_board_examples(tmp_path):
    from defectkit.calibrate import load_board

    boards = [load_board(_write(tmp_path, doc, f"board{k}.json")) for k, doc in enumerate(examples("board"))]
    assert [b.type for b in boards] == ["charuco", "checkerboard"]


def test_board_page_lists_the_dictionaries_opencv_accepts():
    import cv2

    text = (DOCS / "board.md").read_text(encoding="utf-8")
    names = set(re.findall(r"`(DICT_\w+)`", text)) - {"DICT_5x5_100"}      # the page's refused example
    assert len(names) >= 20
    for name in names:
        assert hasattr(cv2.aruco, name), name


def test_bad_charuco_dictionary_is_one_line_naming_the_field(tmp_path):
    from defectkit.calibrate import load_board

    doc = dict(examples("board")[0], dictionary="DICT_5x5_100")
    p = _write(tmp_path, doc, "board.json")
    with pytest.raises(defectkit.InputError, match="dictionary") as e:
        load_board(p)
    assert "\n" not in str(e.value) and "DICT_5X5_100" in str(e.value)
    res = CliRunner().invoke(app, ["calibrate", "camera", str(p), "--board", str(p), "--out",
                                   str(tmp_path / "st.json")])
    assert res.exit_code == 2 and "dictionary" in res.stderr and "internal" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


# ----------------------------------------------------------------------------- the CLI
def test_synth_scene_renders_one_capture(tmp_path):
    scene = _write(tmp_path, examples("scene")[0], "scene.json")
    res = CliRunner().invoke(app, ["synth", "--scene", str(scene), "--out", str(tmp_path / "one")])
    assert res.exit_code == 0, res.output
    cap = defectkit.read_capture(tmp_path / "one")
    assert cap.shape == (96, 128) and len(cap.truth.defects) == 2
    again = CliRunner().invoke(app, ["synth", "--scene", str(scene), "--out", str(tmp_path / "one")])
    assert again.exit_code == 2 and "exists already" in again.stderr
    both = CliRunner().invoke(app, ["synth", "--scene", str(scene), "--n", "3", "--out", str(tmp_path / "two")])
    assert both.exit_code == 2 and "--n" in both.stderr
    none = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "three")])
    assert none.exit_code == 2 and "--n" in none.stderr


def test_out_says_file_or_folder_and_is_checked_first(tmp_path, capture_folder):
    r = CliRunner()
    helps = {cmd: r.invoke(app, [*cmd.split(), "--help"], terminal_width=200).output
             for cmd in ("decode", "normals", "reconstruct", "synth", "train", "teach", "evaluate", "demo",
                         "bench", "calibrate camera", "calibrate screen", "calibrate prior",
                         "calibrate response", "station apply")}
    for cmd, text in helps.items():
        line = " ".join(text.split())
        assert re.search(r"--out\s+\S+\s+(\S+\s+)?[^│]*?(FILE|FOLDER)", line), (cmd, text)
    # A file --out with the wrong suffix, before any work.
    res = r.invoke(app, ["decode", str(capture_folder), "--out", str(tmp_path / "x.png")])
    assert res.exit_code == 2 and "must end in .npz" in res.stderr
    res = r.invoke(app, ["calibrate", "prior", str(capture_folder), "--out", str(tmp_path / "st.txt")])
    assert res.exit_code == 2 and "must end in .json" in res.stderr
    # A folder --out that is a file.
    f = tmp_path / "afile"
    f.write_text("")
    res = r.invoke(app, ["teach", str(capture_folder), str(capture_folder), "--out", str(f),
                         "--false-call-rate", "0.2"])
    assert res.exit_code == 2 and "is a file" in res.stderr


def test_progress_lines_when_not_a_terminal():
    import io

    from defectkit._progress import progress

    buf = io.StringIO()
    for _ in progress(range(40), desc="features", stream=buf, every=10):
        pass
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("features 10/40") and lines[-1].startswith("features 40/40") and len(lines) == 4
    buf = io.StringIO()
    for _ in progress(range(5), desc="x", stream=buf, enable=False):
        pass
    assert buf.getvalue() == ""


def test_teach_says_how_many_captures_are_missing(tmp_path, capture_folder):
    res = CliRunner().invoke(app, ["teach", str(capture_folder), "--out", str(tmp_path / "m"),
                                   "--false-call-rate", "0.1"])
    assert res.exit_code == 2
    assert "at least 2 good captures, got 1: add 1 more" in res.stderr and "9 in all" in res.stderr
    assert "Traceback" not in res.output and len(res.stderr.strip().splitlines()) == 1


def test_train_names_the_missing_classes(tmp_path):
    from defectkit.synth.dataset import Distribution, generate

    dist = Distribution(width=64, height=48, good_fraction=1.0, materials=({"type": "mirror"},),
                        shapes=("plane",), defects=({"type": "dent"}, {"type": "scratch"}))
    ds = generate(tmp_path / "ds", 3, seed=0, dist=dist, workers=1, progress=False)
    res = CliRunner().invoke(app, ["train", str(ds), "--out", str(tmp_path / "m")])
    assert res.exit_code == 2, res.output
    err = res.stderr
    assert "no capture shows a defect (3 good only)" in err and "dent, scratch" in err and "at least 4" in err
    assert "features 3/3" in err               # progress lines in a log
    assert "sklearn" not in err and "n_splits" not in err and "Traceback" not in res.output


def test_screen_target_example(tmp_path):
    from defectkit.calibrate import load_screen_target

    t = load_screen_target(_write(tmp_path, examples("screen-target")[0], "target.json"))
    assert t.board.type == "charuco" and t.board.squares == (12, 8) and t.screen.pitch_mm == (0.25, 0.25)
