"""Form removal against analytic truth; ``defectkit show`` on every npz the tool writes."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from typer.testing import CliRunner

from defectkit.cli import app
from defectkit.reconstruct import remove_form

runner = CliRunner()


@pytest.fixture(scope="module")
def xy():
    v, u = np.mgrid[0:80, 0:100].astype(np.float64)
    # a slightly sheared, perspective-like grid, offset from the origin
    x = (u - 50) * 0.5 + 3 + 0.002 * u * v
    y = (40 - v) * 0.45 - 2 + 0.01 * u
    return np.stack([x, y], axis=-1)


def sphere_height(xy, R, apex):
    ax, ay, az = apex
    return az + R - np.sign(R) * np.sqrt(R**2 - (xy[..., 0] - ax) ** 2 - (xy[..., 1] - ay) ** 2)


def test_plane_removed_exactly(xy):
    h = 5.0 + 0.01 * xy[..., 0] - 0.3 * xy[..., 1]       # a 16 mm-like tilt
    fit = remove_form(h, None, xy, "plane")
    assert np.nanmax(np.abs(fit.residual)) <= 1e-9 * np.ptp(h)
    assert_allclose([fit.params["z0"], fit.params["slope_x"], fit.params["slope_y"]], [5.0, 0.01, -0.3],
                    rtol=1e-9, atol=1e-12)
    assert_allclose(fit.form, h, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("R", [2000.0, -350.0])
def test_tilted_sphere_removed_exactly(xy, R):
    # a sphere whose apex lies off the field: a tilted sphere (tilt + power)
    h = sphere_height(xy, R, (30.0, -20.0, 0.7))
    mask = np.ones(h.shape, bool)
    mask[10:20, 30:40] = False
    fit = remove_form(h, mask, xy, "sphere")
    assert np.nanmax(np.abs(fit.residual)) <= 1e-9 * np.ptp(h)
    assert np.isnan(fit.residual[15, 35]) and np.isfinite(fit.form[15, 35])
    assert_allclose(fit.params["radius_mm"], R, rtol=1e-9)
    assert_allclose(fit.params["apex_mm"], [30.0, -20.0, 0.7], rtol=1e-9, atol=1e-9)


def test_sphere_on_a_plane_falls_back_to_the_plane(xy):
    h = 1.0 + 0.2 * xy[..., 0]
    fit = remove_form(h, None, xy, "sphere")
    assert np.nanmax(np.abs(fit.residual)) <= 1e-9 * np.ptp(h)
    assert "flat" in fit.params["note"]


def test_poly2_removed_exactly_and_plane_leaves_the_bowl(xy):
    c = [1.0, 0.1, 0.02, 1e-3, -2e-4, 3e-4]
    x, y = xy[..., 0], xy[..., 1]
    h = c[0] + c[1] * x + c[2] * y + c[3] * x * x + c[4] * x * y + c[5] * y * y
    fit = remove_form(h, None, xy, "poly2")
    assert np.nanmax(np.abs(fit.residual)) <= 1e-9 * np.ptp(h)
    assert_allclose(fit.params["coefficients"], c, rtol=1e-8, atol=1e-12)
    plane = remove_form(h, None, xy, "plane")
    assert plane.rms_mm > 1e-3     # the quadratic part is left


def test_unknown_form_and_too_few_pixels(xy):
    from defectkit._errors import InputError

    with pytest.raises(InputError, match="unknown form"):
        remove_form(np.zeros(xy.shape[:2]), None, xy, "cone")
    m = np.zeros(xy.shape[:2], bool)
    m[0, :2] = True
    with pytest.raises(InputError, match="cannot fix a plane"):
        remove_form(np.zeros(xy.shape[:2]), m, xy, "plane")


# ----------------------------------------------------------------------------- SOFAST, CLI


@pytest.fixture(scope="module")
def sofast_npz(shared_data, tmp_path_factory):
    folder = shared_data / "sofast-facet"
    out = tmp_path_factory.mktemp("sofast")
    for cmd in ("decode", "normals", "reconstruct"):
        res = runner.invoke(app, [cmd, str(folder), "--out", str(out / f"{cmd}.npz")])
        assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["reconstruct", str(folder), "--out", str(out / "plane.npz"), "--remove", "plane"])
    assert res.exit_code == 0, res.output
    assert "plane removed" in res.output
    return folder, out


def test_sofast_reconstruct_remove_plane(sofast_npz):
    _, out = sofast_npz
    raw, flat = np.load(out / "reconstruct.npz"), np.load(out / "plane.npz")
    v = raw["valid"]
    assert str(flat["remove"]) == "plane"
    assert_allclose(flat["height"][v] + flat["form"][v], raw["height"][v], rtol=0, atol=1e-9)
    # the facet's heights are mostly a 16 mm tilt: with the plane gone, no tilt is left and
    # the range (the facet's own sag) is under half
    origin, R = flat["frame"][0], flat["frame"][1:].T
    xy = ((raw["position"] - origin) @ R)[..., :2]
    again = remove_form(flat["height"], v, xy, "plane")
    assert abs(again.params["slope_x"]) < 1e-12 and abs(again.params["slope_y"]) < 1e-12
    assert np.ptp(raw["height"][v]) > 15.0
    assert np.ptp(flat["height"][v]) < 0.5 * np.ptp(raw["height"][v])
    # poly2 takes the sag too: below 1.2 mm over a 1.2 m facet
    q = remove_form(raw["height"], v, xy, "poly2")
    assert np.ptp(q.residual[v]) < 1.2


def _png_size(path):
    import struct

    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def _nonblank(path):
    from matplotlib.image import imread

    img = imread(str(path))
    return float(img[..., :3].std()) > 0.05


@pytest.mark.parametrize("name", ["decode", "normals", "reconstruct", "plane"])
def test_show_renders_every_kind(sofast_npz, name):
    folder, out = sofast_npz
    res = runner.invoke(app, ["show", str(out / f"{name}.npz"), "--capture", str(folder)])
    assert res.exit_code == 0, res.output
    png = out / f"{name}.png"
    w, h = _png_size(png)
    assert w > 800 and h > 300 and _nonblank(png)
    # a second run replaces its own PNG without --force
    assert runner.invoke(app, ["show", str(out / f"{name}.npz"), "--capture", str(folder)]).exit_code == 0


def test_show_mm_axes(sofast_npz):
    from defectkit import _figures as F
    from defectkit.show import _part_xy

    _, out = sofast_npz
    a = dict(np.load(out / "plane.npz"))
    xy, note = _part_xy(a, None, a["valid"])
    g = F.grid_for(a["valid"].shape, xy, a["valid"])
    assert g.mm and note == "part frame"
    # the facet is about 1.2 m wide at 14 mm per pixel
    assert_allclose(abs(g.extent[1] - g.extent[0]) / a["valid"].shape[1], 14.3, rtol=0.05)


def test_show_score_map_and_refusals(tmp_path):
    np.savez(tmp_path / "s.npz", score=np.random.default_rng(0).random((30, 40)))
    res = runner.invoke(app, ["show", str(tmp_path / "s.npz"), "--threshold", "0.5"])
    assert res.exit_code == 0, res.output
    assert _nonblank(tmp_path / "s.png")
    # not one of ours: exit 2, one line
    np.savez(tmp_path / "other.npz", foo=np.zeros(3))
    res = runner.invoke(app, ["show", str(tmp_path / "other.npz")])
    assert res.exit_code == 2 and "not an npz this tool writes" in res.stderr and res.stderr.count("\n") == 1
    (tmp_path / "text.npz").write_text("hello")
    res = runner.invoke(app, ["show", str(tmp_path / "text.npz")])
    assert res.exit_code == 2 and "cannot be read as an npz" in res.stderr
    # a PNG we did not write is not replaced without --force; the input never
    (tmp_path / "photo.png").write_bytes(b"\x89PNG\r\n\x1a\nnot ours")
    res = runner.invoke(app, ["show", str(tmp_path / "s.npz"), "--out", str(tmp_path / "photo.png")])
    assert res.exit_code == 2 and "--force" in res.stderr
    assert (tmp_path / "photo.png").read_bytes().endswith(b"not ours")
    res = runner.invoke(app, ["show", str(tmp_path / "s.npz"), "--out", str(tmp_path / "photo.png"), "--force"])
    assert res.exit_code == 0 and _nonblank(tmp_path / "photo.png")
    res = runner.invoke(app, ["show", str(tmp_path / "s.npz"), "--out", str(tmp_path / "s.txt")])
    assert res.exit_code == 2 and ".png" in res.stderr
    res = runner.invoke(app, ["reconstruct", str(tmp_path), "--out", str(tmp_path / "r.npz"), "--remove", "cone"])
    assert res.exit_code == 2 and "unknown form" in res.stderr


def test_show_leaves_pyplot_alone(tmp_path):
    import matplotlib

    before = matplotlib.get_backend()
    np.savez(tmp_path / "s.npz", score=np.ones((10, 12)))
    from defectkit.show import show

    show(tmp_path / "s.npz")
    assert matplotlib.get_backend() == before
