"""Normals from screen coordinates against analytic surfaces traced exactly."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

import defectkit
from defectkit.capture import Camera, PlanePrior, Pose, Screen
from defectkit.decoding import Decoded
from defectkit.geometry import (
    intersect_plane,
    measured_normals,
    normals_from_decoded,
    part_frame,
    project_points,
    reflection_normals,
    screen_to_camera,
    sight_rays,
    two_view_surface,
)
from defectkit.patterns import phase_sequence
from defectkit.sensor import Sensor
from defectkit.synth.analytic import render_mirror
from defectkit.synth.mirror import trace_mirror
from defectkit.synth.station import mirror_station
from defectkit.synth.surfaces import Cylinder, GaussianDent, Paraboloid, Plane, Saddle, Sphere

SURFACES = {
    "plane": Plane(),
    "sphere": Sphere(1000.0),
    "concave sphere": Sphere(800.0, concave=True),
    "cylinder": Cylinder(900.0),
    "paraboloid": Paraboloid(1000.0, 2500.0),
    "saddle": Saddle(1500.0),
    "gaussian dent": Plane() + GaussianDent((8.0, -5.0), 1.5, 5.0),  # prior point stays on the surface
}


def exact_decoded(truth) -> Decoded:
    valid = np.isfinite(truth.screen_xy).all(axis=-1)
    h, w = valid.shape
    nan2 = np.full((h, w, 2), np.nan)
    return Decoded(screen_xy=truth.screen_xy, valid=valid, reason=np.where(valid, 0, 5).astype(np.uint8),
                   modulation=nan2, reflectance=np.zeros((h, w)), sigma_xy=nan2, offset=np.zeros((h, w)),
                   noise_dn=np.zeros((h, w)), info={})


@pytest.fixture(scope="module")
def station():
    st = mirror_station(96, 72)
    cam, scr = Camera(**st["camera"]), Screen(**st["screen"])
    frame = part_frame(PlanePrior(**st["prior"]), cam)
    return st, cam, scr, frame


@pytest.mark.parametrize("name", sorted(SURFACES))
def test_normals_from_exact_screen_points(station, name):
    """Law of reflection at the true points reproduces the true normals to 1e-9."""
    st, cam, scr, frame = station
    t = trace_mirror(cam, scr, frame, SURFACES[name])
    assert np.isfinite(t.screen_xy).all()
    n = reflection_normals(t.position, screen_to_camera(scr, t.screen_xy))
    assert np.max(np.linalg.norm(n - t.normal, axis=-1)) <= 1e-9
    # Unit length, toward the camera.
    assert_allclose(np.linalg.norm(n, axis=-1), 1.0, rtol=0, atol=1e-12)
    assert np.all(np.sum(n * t.position, axis=-1) < 0)


def test_measured_normal_field_in_the_volume(station):
    """n_m(x) off the surface is the normal a mirror there would need (eq. 2)."""
    st, cam, scr, frame = station
    t = trace_mirror(cam, scr, frame, Plane())
    x = t.position[10:20, 10:20] * 1.01           # 1 % farther along each sight ray
    nm = measured_normals(x, t.screen_xy, cam, scr)
    # Reflecting the sight ray at x about n_m must hit the screen point the pixel saw.
    s = x / np.linalg.norm(x, axis=-1, keepdims=True)
    r = s - 2 * np.sum(s * nm, axis=-1, keepdims=True) * nm
    l = screen_to_camera(scr, t.screen_xy[10:20, 10:20])
    to_l = (l - x) / np.linalg.norm(l - x, axis=-1, keepdims=True)
    assert_allclose(r, to_l, rtol=0, atol=1e-9)
    # and it differs from the true normal there (a one-parameter family, not one surface).
    assert np.min(np.linalg.norm(nm - t.normal[10:20, 10:20], axis=-1)) > 1e-5


def test_rays_round_trip_with_distortion():
    st = mirror_station(80, 60, dist=[-0.2, 0.05, 0.001, -0.002, 0.0])
    cam = Camera(**st["camera"])
    rays = sight_rays(cam)
    uv = project_points(cam, rays * 500.0)
    v, u = np.mgrid[0:60, 0:80]
    assert_allclose(uv, np.stack([u, v], -1), rtol=0, atol=1e-6)


@pytest.mark.parametrize("name", ["sphere", "concave sphere", "cylinder", "paraboloid", "gaussian dent"])
def test_refinement_from_plane_prior(station, name):
    st, cam, scr, frame = station
    cap = render_mirror(st, SURFACES[name], phase_sequence((2048, 64), steps=4), sensor=Sensor(), noise=False,
                        supersample=1)
    dec = exact_decoded(cap.truth)
    flat = normals_from_decoded(cap, dec, refine=False)
    ref = normals_from_decoded(cap, dec, refine=True)
    e_flat = np.nanmedian(np.linalg.norm(flat.normal - cap.truth.normal, axis=-1))
    e_ref = np.nanmedian(np.linalg.norm(ref.normal - cap.truth.normal, axis=-1))
    assert e_ref < 20e-6
    assert ref.iterations >= 1 and ref.final_change_mm < 1e-5
    if name != "gaussian dent":      # a plane prior is already right for a 5 µm dent
        assert e_flat > 5 * e_ref
    # Surface points and heights follow.
    assert np.nanmedian(np.linalg.norm(ref.position - cap.truth.position, axis=-1)) < 1e-3
    h_true = frame.to_part(cap.truth.position)[..., 2]
    assert np.nanmax(np.abs(ref.height - h_true)) < 2e-3


@pytest.mark.parametrize("name, limit", [("plane", 20e-6), ("sphere", 50e-6), ("concave sphere", 50e-6),
                                         ("cylinder", 50e-6)])
def test_normals_of_decoded_noisy_captures(station, tmp_path, name, limit):
    """8-bit, ~1 DN noise: `defectkit normals` reaches the issue's normal accuracy."""
    from typer.testing import CliRunner

    from defectkit.cli import app

    st, cam, scr, frame = station
    sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=None, read_noise_dn=1.0)
    cap = render_mirror(st, SURFACES[name], phase_sequence((2048, 256, 32), steps=8), sensor=sensor, rng=5)
    folder = tmp_path / "cap"
    defectkit.write_capture(folder, cap)
    out = tmp_path / "n.npz"
    res = CliRunner().invoke(app, ["normals", str(folder), "--out", str(out)])
    assert res.exit_code == 0, res.output
    with np.load(out) as d:
        n = d["normal"]
        valid = d["valid"]
        assert d["position"].shape == n.shape
    assert valid.mean() > 0.99
    err = np.linalg.norm(n - cap.truth.normal, axis=-1)[valid]
    assert np.median(err) <= limit
    assert np.isfinite(n[valid]).all() and np.isnan(n[~valid]).all()


def test_point_prior(station):
    st, cam, scr, frame = station
    st2 = dict(st)
    # The surface point on the ray of pixel (47.5, 35.5) at the plane's depth there.
    ray = sight_rays(cam, np.array([47.5, 35.5]))
    p = intersect_plane(ray, frame.origin, frame.normal)
    st2["prior"] = {"type": "point", "pixel": [47.5, 35.5], "z_mm": float(p[2]), "normal": st["prior"]["normal"]}
    cap = render_mirror(st2, Sphere(1000.0), phase_sequence((2048, 64), steps=4), sensor=Sensor(), noise=False,
                        supersample=1)
    nf = normals_from_decoded(cap, exact_decoded(cap.truth))
    assert np.nanmedian(np.linalg.norm(nf.normal - cap.truth.normal, axis=-1)) < 20e-6


def test_no_valid_pixel_is_refused(station):
    st, cam, scr, frame = station
    cap = render_mirror(st, Plane(), phase_sequence((2048, 64), steps=4), sensor=Sensor(), noise=False,
                        supersample=1)
    dec = exact_decoded(cap.truth)
    dead = Decoded(**{**dec.__dict__, "valid": np.zeros_like(dec.valid)})
    with pytest.raises(defectkit.InputError, match="no valid pixel"):
        normals_from_decoded(cap, dead)


def test_two_view_disparity_finds_the_surface():
    """Two posed views of one mirror: minimal normal disparity lies on the surface (§4.7)."""
    surface = Sphere(300.0)
    views = []
    for angle in (-6.0, 6.0):
        st = mirror_station(64, 48, field_mm=30.0)
        cam, scr = Camera(**st["camera"]), Screen(**st["screen"])
        # Camera pose in the world (part) frame: rotated about the world y axis.
        a = np.deg2rad(angle)
        Rw = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        frame_cam = part_frame(PlanePrior(**st["prior"]), cam)
        # The part sits at the world origin; in this camera it is at frame_cam.origin.
        R_pw = frame_cam.R @ Rw.T                # world -> camera rotation of part axes
        origin = frame_cam.origin
        frame = type(frame_cam)(origin=origin, R=R_pw)
        # x_world = Rc @ x_cam + tc, with the part frame as world frame.
        Rc = R_pw.T
        tc = -Rc @ origin
        t = trace_mirror(cam, scr, frame, surface)
        from defectkit.capture import CaptureMeta

        meta = CaptureMeta.model_validate({"format": "defectkit.capture/1", "camera": st["camera"],
                                           "screen": st["screen"], "prior": st["prior"],
                                           "sequence": [{"type": "uniform", "level": 1.0}],
                                           "pose": Pose(R=Rc.tolist(), t=tc.tolist()).model_dump()})
        cap = defectkit.Capture(frames=np.zeros((1, 48, 64), np.uint8), meta=meta)
        views.append((cap, exact_decoded(t), t, frame))
    (c1, d1, t1, _), v2 = views[0], views[1]
    pix = np.array([[32.0, 24.0], [20.0, 30.0], [44.0, 18.0]])
    true_world = []
    for u, v in pix:
        p = t1.position[int(v), int(u)]
        true_world.append(np.array(c1.meta.pose.R) @ p + np.array(c1.meta.pose.t))
    depths = np.linspace(480.0, 520.0, 81)
    pts, disp = two_view_surface((c1, d1), (v2[0], v2[1]), pix, depths)
    assert np.all(np.nanmin(disp, axis=1) < 1e-3)
    assert_allclose(pts, np.array(true_world), rtol=0, atol=0.1)


def test_pixel_footprint_of_an_affine_grid():
    """Points u a + v b: every pixel's footprint is sqrt(|a x b|), holes or not."""
    from defectkit.geometry import NormalField, PartFrame, pixel_footprint_mm

    a, b = np.array([0.3, 0.05, 0.02]), np.array([-0.04, 0.25, 0.1])
    v, u = np.mgrid[0:40, 0:50].astype(float)
    P = u[..., None] * a + v[..., None] * b + np.array([1.0, 2.0, 500.0])
    valid = np.ones((40, 50), bool)
    valid[10:20, 5:30] = False
    nf = NormalField(normal=np.zeros_like(P), position=P, valid=valid, slopes=np.zeros((40, 50, 2)),
                     height=np.zeros((40, 50)), frame=PartFrame(origin=np.zeros(3), R=np.eye(3)), iterations=0,
                     final_change_mm=0.0)
    assert_allclose(pixel_footprint_mm(nf), np.sqrt(np.linalg.norm(np.cross(a, b))), rtol=1e-12, atol=0)
    none = NormalField(**{**nf.__dict__, "valid": np.zeros((40, 50), bool)})
    assert np.isnan(pixel_footprint_mm(none))


def test_pixel_footprint_of_a_rendered_capture():
    """A 128 px camera over a 36 mm field of a flat part: 36 / 128 mm per pixel."""
    from defectkit.geometry import normals_from_decoded, pixel_footprint_mm
    from defectkit.synth import Scene, render

    cap = render(Scene.model_validate({"camera": {"width": 128, "height": 96, "field_mm": 36.0},
                                       "part": {"shape": "plane", "size_mm": [50.0, 40.0]}})).capture
    nf = normals_from_decoded(cap, defectkit.decode(cap))
    assert_allclose(pixel_footprint_mm(nf), 36.0 / 128, rtol=0.02, atol=0)


# ----------------------------------------------------------------------------- bilinear sampling

def test_bilinear_matches_map_coordinates():
    """``_grid.bilinear`` (geometry, the FEM solvers, the implicit surface) is SciPy's order-1
    spline: inside the grid exactly, clamped like mode='nearest', NaN off it by default."""
    from scipy.ndimage import map_coordinates

    from defectkit._grid import bilinear

    rng = np.random.default_rng(0)
    f = rng.normal(size=(7, 9, 2))
    u = rng.uniform(0, 8, 500)
    v = rng.uniform(0, 6, 500)
    u[:4], v[:4] = [0, 8, 8, 0], [0, 0, 6, 6]                 # the corners themselves
    for c in range(2):
        ref = map_coordinates(f[..., c], [v, u], order=1)
        assert_allclose(bilinear(f, u, v)[:, c], ref, rtol=1e-12, atol=1e-12)
        assert_allclose(bilinear(f[..., c], u, v), ref, rtol=1e-12, atol=1e-12)
    uo = rng.uniform(-3, 11, 500)
    vo = rng.uniform(-3, 9, 500)
    ref = map_coordinates(f[..., 0], [vo, uo], order=1, mode="nearest")
    assert_allclose(bilinear(f[..., 0], uo, vo, outside="clamp"), ref, rtol=1e-12, atol=1e-12)
    off = (uo < 0) | (uo > 8) | (vo < 0) | (vo > 6)
    got = bilinear(f[..., 0], uo, vo)
    assert off.any() and np.isnan(got[off]).all() and np.isfinite(got[~off]).all()
    assert np.isnan(bilinear(f[..., 0], np.array([np.nan, 1.0]), np.array([1.0, np.inf]))).all()


def test_implicit_height_at_is_the_regular_grid_interpolant():
    from scipy.interpolate import RegularGridInterpolator

    from defectkit._implicit import ImplicitSurface

    x, y = np.linspace(-4, 4, 9), np.linspace(-3, 3, 7)
    h = np.random.default_rng(1).normal(size=(9, 7))
    s = ImplicitSurface(x=x, y=y, z=np.linspace(-1, 1, 3), phi=np.zeros((9, 7, 3)), level=0.0, height=h)
    xq = np.r_[np.random.default_rng(2).uniform(-4, 4, 200), -4.0, 4.0, 4.5]
    yq = np.r_[np.random.default_rng(3).uniform(-3, 3, 200), 3.0, -3.0, 0.0]
    ref = RegularGridInterpolator((x, y), h, bounds_error=False, fill_value=np.nan)(np.stack([xq, yq], -1))
    assert_allclose(s.height_at(xq, yq), ref, rtol=1e-12, atol=1e-12, equal_nan=True)
    assert np.isnan(s.height_at(4.5, 0.0))
