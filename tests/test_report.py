"""HTML reports: numbers for people, pictures for errors, and every report in headless Chromium."""

from __future__ import annotations

import re
import shutil
import subprocess

import numpy as np
import pytest

import defectkit
from defectkit._figures import area_text, length_text, sig
from defectkit.report import write_report


@pytest.mark.parametrize("x, text", [(23712.4, "23\u202f700"), (0.000412, "0.000412"), (0.0, "0"), (4.071, "4.07"),
                                     (9.996, "10.0"), (-0.5, "-0.500"), (None, "–"), (float("nan"), "–")])
def test_significant_digits(x, text):
    assert sig(x) == text


def test_units_for_people():
    assert area_text(23712.4) == "237 cm²" and area_text(13.31) == "13.3 mm²"
    assert length_text(0.0042) == "4.20 µm" and length_text(500.0) == "500 mm"


def _chromium():
    c = shutil.which("chromium") or shutil.which("chromium-browser")
    if c is None:
        pytest.skip("chromium not installed (Debian package 'chromium'); .ci/run installs it")
    return c


def _look(page, tmp_path, name):
    """Screenshot ``page`` in headless Chromium; return the PNG and the page's text."""
    chromium = _chromium()
    png = tmp_path / f"{name}.png"
    common = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
              "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars",
              f"--user-data-dir={tmp_path / 'profile'}"]
    subprocess.run(common + ["--window-size=1400,1800", f"--screenshot={png}", page.as_uri()],
                   capture_output=True, text=True, timeout=120)
    probe = tmp_path / f"{name}.probe.html"
    probe.write_text(page.read_text(encoding="utf-8").replace(
        "</body>", "<script>document.title = 'loaded:' + [...document.images].filter(i => i.complete && "
        "i.naturalWidth > 0).length + '/' + document.images.length;</script></body>"), encoding="utf-8")
    dom = subprocess.run(common + ["--dump-dom", probe.as_uri()], capture_output=True, text=True, timeout=120)
    m = re.search(r"<title>loaded:(\d+)/(\d+)</title>", dom.stdout)
    assert m, dom.stderr[-500:]
    assert m.group(1) == m.group(2), "an image did not decode"
    from matplotlib.image import imread

    img = imread(str(png))[..., :3]
    assert img.shape[0] >= 1000 and img.std() > 0.05, "blank screenshot"
    return img, int(m.group(2)), re.sub(r"<[^>]+>", " ", dom.stdout)


@pytest.fixture(scope="module")
def demo_reports(tmp_path_factory):
    from defectkit.demo import run_demo

    out = tmp_path_factory.mktemp("demo")
    res = run_demo(out)
    return out, res


@pytest.mark.slow
def test_demo_reports_in_chromium(demo_reports, tmp_path):
    out, res = demo_reports
    img, n, text = _look(out / "dented.report.html", tmp_path, "dented")
    assert n >= 6
    assert "FAIL" in text and "dent" in text and "visible centre" in text and "µm deep" in text
    d = res["dented"].defects[0]
    assert f"{sig(d['area_mm2'])} mm²" in text and f"x {sig(d['centroid_mm'][0])} mm" in text
    assert "Provenance" in text and res["dented"].model["sha256"] in text
    assert "e+0" not in text and "0.000 " not in text
    # the banner is red
    top = img[60:120, 100:600].reshape(-1, 3).mean(axis=0)
    assert top[0] > 0.6 and top[1] < 0.3
    img, n, text = _look(out / "good.report.html", tmp_path, "good")
    assert "PASS" in text and "No defect rejected" in text and n >= 6
    top = img[60:120, 100:600].reshape(-1, 3).mean(axis=0)
    assert top[1] > 0.4 and top[0] < 0.3


@pytest.mark.slow
def test_error_report_carries_pictures(shared_data, tmp_path):
    """SOFAST's facet is outside the shipped model's scale: error, with its decode and heights."""
    cap = defectkit.read_capture(shared_data / "sofast-facet")
    v = defectkit.inspect(cap)
    assert v.verdict == "error" and v.extras == {}
    bare = write_report(v, tmp_path / "bare.html")          # without the capture: words only
    assert "<img" not in bare.read_text(encoding="utf-8")
    page = write_report(v, tmp_path / "err.html", capture=cap)
    img, n, text = _look(page, tmp_path, "err")
    # the part, reason codes, B/A, heights less the plane, screen x and y
    assert n == 6
    assert "ERROR" in text and "14.3 mm" in text and "(model)" in text
    assert v.provenance["capture_sha256"] in text


def test_report_number_formats_from_a_verdict(tmp_path):
    from defectkit.inspection import Verdict

    d = {"id": 1, "class": "scatter", "score": 2.37e4, "centroid_px": [3.0, 4.0], "bbox_px": [1, 2, 5, 6],
         "area_px": 10, "area_mm2": 23712.4, "zone": "A", "severity": "reject", "centroid_mm": [0.0001, -12.3456],
         "depth_um": 0.0, "why": "area above 0 mm²"}
    v = Verdict("fail", "defect 1", 2.37e4, 0.75, [d], [{"name": "A", "class": "A", "verdict": "fail",
                                                          "defects": [1]}], {"total": 1.234}, {"name": "m"},
                {"part_id": "P-17", "defectkit": "0.1.0"}, "cap", np.full((8, 8), 0.1))
    text = write_report(v, tmp_path / "r.html").read_text(encoding="utf-8")
    assert "237 cm²" in text and "23\u202f700" in text and "P-17" in text
    assert "e+0" not in text and "0.000<" not in text
