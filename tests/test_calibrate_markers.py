"""Screen pose from a marker target seen via a flat mirror (issue 16, item 7)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.spatial.transform import Rotation
from scipy.stats import chi2
from typer.testing import CliRunner

import defectkit
from defectkit.calibrate import _MirrorProblem, calibrate_screen_markers, screen_pose_from_corners
from defectkit.capture import Camera
from defectkit.cli import app
from defectkit.synth.station import mirror_station
from defectkit.synth.targets import mirror_target_corners, render_mirror_target

# The station of the fringe mirror method's tests (mirror 500 mm away, screen 500 mm from
# it, 1920 x 1080 px at 0.25 mm), with a camera that sees the whole screen in the mirror.
ST = mirror_station(1280, 960, field_mm=300.0)
CAM = Camera.model_validate(ST["camera"])
R_TRUE, T_TRUE = np.array(ST["screen"]["R"]), np.array(ST["screen"]["t"])
TARGET = {"screen": {"size_px": [1920, 1080], "pitch_mm": [0.25, 0.25]},
          "board": {"type": "charuco", "squares": [22, 12], "square_px": 80, "marker_px": 60,
                    "dictionary": "DICT_5X5_250", "origin_px": [80, 60]}}
POSES = [(0, 0, 0), (6, 0, -40), (0, 6, 40), (-5, -5, 20), (5, -4, -20)]       # tilt x, y (deg), shift z (mm)


def mirrors(poses, st=ST):
    n0, p0 = np.array(st["prior"]["normal"]), np.array(st["prior"]["point"])
    return [{"normal": Rotation.from_euler("xy", [ax, ay], degrees=True).as_matrix() @ n0,
             "point": p0 + np.array([0.0, 0.0, dz])} for ax, ay, dz in poses]


def corner_views(noise_px=0.0, seed=0, poses=POSES):
    return [mirror_target_corners(CAM, ST["screen"], m, TARGET, rng=(seed, k), noise_px=noise_px)
            for k, m in enumerate(mirrors(poses))]


def pose_error(sc):
    """(rotation vector of R_true R^T (rad), t_true - t (mm)): the covariance's parameters."""
    return np.concatenate([Rotation.from_matrix(R_TRUE @ sc.R.T).as_rotvec(), T_TRUE - sc.t])


def test_noise_free_round_trip():
    sc = screen_pose_from_corners(corner_views(), CAM, (0.25, 0.25))
    assert Rotation.from_matrix(R_TRUE @ sc.R.T).magnitude() < 1e-5
    assert_allclose(sc.t, T_TRUE, rtol=0, atol=0.01)
    # The screen's points (its corners and the board's), camera frame, within 0.01 mm.
    xy = np.array([[0, 0], [1919, 0], [0, 1079], [1919, 1079], [960, 540]], float) * 0.25
    pts = lambda R, t: xy @ R[:, :2].T + t
    assert_allclose(pts(sc.R, sc.t), pts(R_TRUE, T_TRUE), rtol=0, atol=0.01)
    for m, got in zip(mirrors(POSES), sc.mirrors):
        n = m["normal"] / np.linalg.norm(m["normal"])
        assert_allclose(got["normal"], n, rtol=0, atol=1e-6)
        assert_allclose(np.dot(got["point"], n), np.dot(m["point"], n), rtol=0, atol=1e-3)
    assert sc.rms_px < 1e-6 and len(sc.used) == 5 and sc.n_points > 1000


def test_analytic_jacobian_matches_finite_differences():
    views = corner_views(0.1, seed=3)
    Q = np.column_stack([np.concatenate([v[0] for v in views]) * 0.25, np.zeros(sum(len(v[0]) for v in views))])
    view = np.concatenate([np.full(len(v[0]), k) for k, v in enumerate(views)])
    prob = _MirrorProblem(Q, view, np.concatenate([v[1] for v in views]), CAM.K_array,
                          Rotation.from_euler("x", 80, degrees=True).as_matrix())
    ms = [m["point"] @ m["normal"] * m["normal"] for m in mirrors(POSES)]
    x = np.concatenate([[0.1, -0.2, 0.3], T_TRUE, np.ravel(ms)]) + 0.01
    J = prob.jacobian(x)
    Jn = np.empty_like(J)
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = 1e-6
        Jn[:, i] = (prob.residuals(x + e) - prob.residuals(x - e)) / 2e-6
    assert np.abs(J - Jn).max() < 1e-7 * np.abs(J).max()


def _coverage(trials):
    z, d2 = [], []
    for k in range(trials):
        sc = screen_pose_from_corners(corner_views(0.1, seed=100 + k), CAM, (0.25, 0.25))
        e = pose_error(sc)
        z.append(e / np.sqrt(np.diag(sc.cov)))
        d2.append(e @ np.linalg.solve(sc.cov, e))
        assert 0.08 < sc.sigma_px < 0.12          # the residual scale estimates the corner noise
    return np.abs(np.array(z)), np.array(d2)


def test_covariance_coverage_10_trials():
    """0.1 px corner noise: pose errors within 2 sigma of the solver's own covariance."""
    z, d2 = _coverage(10)
    assert (z < 2).mean() >= 0.9                   # of the 60 (trial, component) errors
    assert (d2 < chi2.ppf(0.9545, 6)).sum() >= 8


@pytest.mark.slow
def test_covariance_coverage_50_trials():
    z, d2 = _coverage(50)
    # 2 sigma holds 95.4 %: 50 trials give 47.7 on average, 44 (88 %) at -2.5 sd of the binomial.
    assert ((z < 2).mean(0) >= 0.86).all(), (z < 2).mean(0)
    assert (z < 2).mean() >= 0.93
    assert (d2 < chi2.ppf(0.9545, 6)).mean() >= 0.9


def test_degenerate_pose_sets_are_refused():
    with pytest.raises(defectkit.InputError, match="parallel"):
        screen_pose_from_corners(corner_views(poses=[(0, 0, 0), (0, 0, 20), (0, 0, -30)]), CAM, (0.25, 0.25))
    with pytest.raises(defectkit.InputError, match="one axis"):
        screen_pose_from_corners(corner_views(poses=[(0, 0, 0), (5, 0, 20), (-5, 0, -30), (8, 0, 5)]), CAM,
                                 (0.25, 0.25))
    with pytest.raises(defectkit.InputError, match="at least 3"):
        screen_pose_from_corners(corner_views(poses=POSES[:2]), CAM, (0.25, 0.25))


# ------------------------------------------------------------ images: detection, CLI, errors

SMALL = mirror_station(800, 600, field_mm=300.0)
SMALL_CAM = Camera.model_validate(SMALL["camera"])
SMALL_TARGET = {"screen": {"size_px": [1920, 1080], "pitch_mm": [0.25, 0.25]},
                "board": {"type": "charuco", "squares": [15, 8], "square_px": 120, "marker_px": 90,
                          "dictionary": "DICT_5X5_100", "origin_px": [60, 60]}}


@pytest.fixture(scope="module")
def mirror_images(tmp_path_factory):
    import cv2

    d = tmp_path_factory.mktemp("mirror")
    paths = []
    for k, m in enumerate(mirrors(POSES[:4], SMALL)):
        img = render_mirror_target(SMALL_CAM, SMALL["screen"], m, SMALL_TARGET, rng=k, supersample=2)
        paths.append(str(d / f"mirror{k}.png"))
        cv2.imwrite(paths[-1], img)
    (d / "target.json").write_text(json.dumps(SMALL_TARGET))
    (d / "camera.json").write_text(json.dumps({"format": "defectkit.station/1", "camera": SMALL["camera"]}))
    return d, paths


def test_images_detected_and_solved(mirror_images, tmp_path):
    d, paths = mirror_images
    sc = calibrate_screen_markers(paths, d / "target.json", SMALL_CAM)
    e = np.concatenate([Rotation.from_matrix(R_TRUE @ sc.R.T).as_rotvec(), T_TRUE - sc.t])
    assert len(sc.used) == 4 and sc.n_points > 300 and sc.rms_px < 0.3
    # Detected corners carry ~0.1-0.15 px of error: the pose within 3 sigma of its covariance.
    assert (np.abs(e) < 3 * np.sqrt(np.diag(sc.cov))).all(), e / np.sqrt(np.diag(sc.cov))
    assert np.abs(e[3:]).max() < 3.0 and np.abs(e[:3]).max() < 3e-3
    out = tmp_path / "station.json"
    res = CliRunner().invoke(app, ["calibrate", "screen-markers", *paths, "--target", str(d / "target.json"),
                                   "--camera", str(d / "camera.json"), "--out", str(out)])
    assert res.exit_code == 0, res.output
    stn = json.loads(out.read_text())
    assert stn["camera"]["size"] == [800, 600] and stn["screen"]["size_px"] == [1920, 1080]
    assert_allclose(stn["screen"]["t"], sc.t, rtol=0, atol=1e-6)
    png = tmp_path / "target.png"
    res = CliRunner().invoke(app, ["calibrate", "screen-target", str(d / "target.json"), "--out", str(png)])
    assert res.exit_code == 0 and png.is_file(), res.output


def _cli(args):
    res = CliRunner().invoke(app, ["calibrate", "screen-markers", *args])
    assert res.exit_code == 2, res.output
    assert res.stderr.count("\n") == 1 and "Traceback" not in res.stderr, res.stderr
    return res.stderr


def test_input_errors_are_one_line(mirror_images, tmp_path):
    import cv2

    d, paths = mirror_images
    cam = ["--camera", str(d / "camera.json"), "--out", str(tmp_path / "st.json")]

    def target(**board):
        f = tmp_path / "t.json"
        f.write_text(json.dumps({**SMALL_TARGET, "board": {**SMALL_TARGET["board"], **board}}))
        return ["--target", str(f)]

    assert "dictionary" in _cli([*paths, *target(dictionary="DICT_5X5_9"), *cam])
    assert "marker_px" in _cli([*paths, *target(marker_px=130), *cam])
    assert "does not fit" in _cli([*paths, *target(origin_px=[400, 60]), *cam])
    assert "squares" in _cli([*paths, *target(squares=[2, 8]), *cam])
    assert "at least 3" in _cli([*paths[:2], "--target", str(d / "target.json"), *cam])
    blank = []
    for k in range(3):
        blank.append(str(tmp_path / f"blank{k}.png"))
        cv2.imwrite(blank[-1], np.full((600, 800), 128, np.uint8))
    msg = _cli([*blank, "--target", str(d / "target.json"), *cam])
    assert "at least 3" in msg and "blank0.png (0 corners)" in msg
    cv2.imwrite(str(tmp_path / "small.png"), np.full((60, 80), 128, np.uint8))
    assert "camera.size" in _cli([str(tmp_path / "small.png"), *paths, "--target", str(d / "target.json"), *cam])
    assert "--camera" in _cli([*paths, "--target", str(d / "target.json"), "--out", str(tmp_path / "none.json")])
    assert not (tmp_path / "st.json").exists()
    # The camera command's ChArUco boards: an unknown dictionary names the field too.
    bad = tmp_path / "board.json"
    bad.write_text(json.dumps({"type": "charuco", "squares": [8, 6], "square_mm": 10, "marker_mm": 7,
                               "dictionary": "DICT_NOPE"}))
    res = CliRunner().invoke(app, ["calibrate", "camera", *paths, "--board", str(bad)])
    assert res.exit_code == 2 and "dictionary" in res.stderr and res.stderr.count("\n") == 1, res.output


def test_station_apply_other_resolution_writes_nothing(tmp_path, make_capture):
    cap, _ = make_capture(periods=(1024, 32), steps=4, noise=False)
    src = tmp_path / "cap"
    defectkit.write_capture(src, cap)
    st = tmp_path / "station.json"
    st.write_text(json.dumps({"format": "defectkit.station/1",
                              "camera": {"size": [1280, 960], "K": [[1500.0, 0, 639.5], [0, 1500.0, 479.5], [0, 0, 1]]}}))
    out = tmp_path / "applied"
    before = sorted(p.name for p in tmp_path.iterdir())
    res = CliRunner().invoke(app, ["station", "apply", str(st), str(src), "--out", str(out)])
    assert res.exit_code == 2 and res.stderr.count("\n") == 1, res.output
    assert "camera.size" in res.stderr and "another camera" in res.stderr
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == before      # nothing left behind


def test_aruco_grid_target():
    grid = {"screen": {"size_px": [1920, 1080], "pitch_mm": [0.25, 0.25]},
            "board": {"type": "aruco_grid", "markers": [12, 7], "marker_px": 100, "separation_px": 40,
                      "dictionary": "DICT_5X5_100", "origin_px": [100, 80]}}
    ms = mirrors(POSES[:3], SMALL)
    imgs = [render_mirror_target(SMALL_CAM, SMALL["screen"], m, grid, rng=k, supersample=2) for k, m in enumerate(ms)]
    sc = calibrate_screen_markers(imgs, grid, SMALL_CAM)
    e = np.concatenate([Rotation.from_matrix(R_TRUE @ sc.R.T).as_rotvec(), T_TRUE - sc.t])
    assert sc.n_points > 900 and sc.rms_px < 0.5
    assert (np.abs(e) < 3 * np.sqrt(np.diag(sc.cov))).all(), e / np.sqrt(np.diag(sc.cov))
