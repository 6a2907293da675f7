"""Station calibration: camera intrinsics, screen response, station files (round trips)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

import defectkit
from defectkit.calibrate import apply_station, calibrate_camera, calibrate_response
from defectkit.synth.targets import render_board_image
from defectkit.capture import Camera, UniformPattern
from defectkit.cli import app

BOARD = {"type": "checkerboard", "inner_corners": [9, 6], "square_mm": 10.0}
TRUE = Camera(size=[640, 480], K=[[800, 0, 322.5], [0, 805, 238.0], [0, 0, 1]],
              dist=[-0.12, 0.06, 0.001, -0.0008, 0.0])


def board_views(n=24, seed=1, lateral=0.32):
    """Views of the board tilted up to 35° and spread over the image (distortion needs the
    corners), 170-230 mm away."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        R = Rotation.from_euler("xyz", [rng.uniform(-35, 35), rng.uniform(-35, 35), rng.uniform(-20, 20)],
                                degrees=True).as_matrix()
        z = rng.uniform(170, 230)
        c = np.array([rng.uniform(-lateral, lateral) * z * 0.8, rng.uniform(-lateral, lateral) * z * 0.6, z])
        out.append(render_board_image(TRUE, R, c - R @ np.array([40.0, 25.0, 0.0]), BOARD, rng=k))
    return out


@pytest.mark.slow
def test_camera_intrinsics_round_trip(tmp_path):
    import cv2

    paths = []
    for k, img in enumerate(board_views()):
        p = tmp_path / f"view{k:02d}.png"
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    cal = calibrate_camera(paths, BOARD)
    K = np.array(TRUE.K)
    assert cal.rms_px < 0.1
    assert len(cal.used) >= 20
    assert_allclose(cal.K[[0, 1], [0, 1]], K[[0, 1], [0, 1]], rtol=1e-3, atol=0)       # 0.1 %
    assert_allclose(cal.K[[0, 1], [2, 2]], K[[0, 1], [2, 2]], rtol=0, atol=0.5)
    assert_allclose(cal.dist[:2], TRUE.dist[:2], rtol=0, atol=0.01)
    assert cal.std["fx"] > 0
    res = CliRunner().invoke(app, ["calibrate", "camera", *paths, "--board", str(_board_file(tmp_path)),
                                   "--out", str(tmp_path / "station.json")])
    assert res.exit_code == 0, res.output
    st = json.loads((tmp_path / "station.json").read_text())
    assert st["camera"]["size"] == [640, 480]


def _board_file(tmp_path):
    f = tmp_path / "board.json"
    f.write_text(json.dumps(BOARD))
    return f


def test_board_not_found_names_the_images(tmp_path):
    import cv2

    paths = []
    for k in range(3):
        p = tmp_path / f"blank{k}.png"
        cv2.imwrite(str(p), np.full((120, 160), 128, np.uint8))
        paths.append(str(p))
    with pytest.raises(defectkit.InputError, match="blank0.png"):
        calibrate_camera(paths, BOARD)
    res = CliRunner().invoke(app, ["calibrate", "camera", *paths, "--board", str(_board_file(tmp_path))])
    assert res.exit_code == 2 and "at least 3" in res.stderr
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"type": "checkerboard", "inner_corners": [9, 6], "square_mm": -1}))
    res = CliRunner().invoke(app, ["calibrate", "camera", *paths, "--board", str(bad)])
    assert res.exit_code == 2 and "square_mm" in res.stderr


def test_response_round_trip(tmp_path):
    from defectkit.patterns import ScreenResponse
    from defectkit.sensor import Sensor
    from defectkit.synth.analytic import capture_from_screen_xy, default_camera, default_screen

    v = np.linspace(0, 1, 9)
    table = np.stack([v, 0.01 + 0.99 * v ** 2.1], 1)
    levels = [0.0, 0.1, 0.2, 0.3, 0.45, 0.6, 0.75, 0.9, 1.0]
    seq = [UniformPattern(type="uniform", level=lv) for lv in levels for _ in range(4)]
    h, w = 48, 64
    xy = np.stack(np.meshgrid(np.arange(w) * 10.0 + 50, np.arange(h) * 10.0 + 50), -1)
    cap = capture_from_screen_xy(xy, seq, camera=default_camera(w, h), screen=default_screen(response=table),
                                 sensor=Sensor(bit_depth=12, full_well_dn=3000.0, black_dn=40.0, e_per_dn=4.0,
                                               read_noise_dn=2.0), rng=0)
    res = calibrate_response(cap)
    r_true = ScreenResponse.from_screen(cap.screen)
    got = np.array(res.table)
    # Relative to white, black-corrected by the displayed black (the camera sees r(v) - r(0)).
    expect = (r_true(got[:, 0]) - r_true(0.0)) / (r_true(1.0) - r_true(0.0))
    assert_allclose(got[:, 1], expect, rtol=0, atol=0.01)
    assert 1.9 < res.gamma < 2.4
    with pytest.raises(defectkit.InputError, match="levels"):
        calibrate_response(defectkit.Capture(frames=cap.frames[:8], meta=cap.meta.model_copy(
            update={"sequence": cap.meta.sequence[:8]})))


def test_station_apply(tmp_path, make_capture):
    cap, _ = make_capture(periods=(1024, 32), steps=4, noise=False)
    src = tmp_path / "cap"
    defectkit.write_capture(src, cap)
    before = (src / "capture.json").read_text()
    st = tmp_path / "station.json"
    K = [[150.0, 0, 31.5], [0, 150.0, 23.5], [0, 0, 1]]
    prior = {"type": "plane", "point": [0.0, 0.0, 400.0], "normal": [0.0, 0.0, -1.0]}
    st.write_text(json.dumps({"format": "defectkit.station/1", "camera": {"size": [64, 48], "K": K},
                              "prior": prior, "station": "line 3"}))
    out = tmp_path / "applied"
    res = CliRunner().invoke(app, ["station", "apply", str(st), str(src), "--out", str(out)])
    assert res.exit_code == 0, res.output
    back = defectkit.read_capture(out)
    assert back.camera.K[0][0] == 150.0 and back.prior.point[2] == 400.0 and back.meta.station == "line 3"
    assert back.camera.radiometry == cap.camera.radiometry          # kept from the capture
    assert (src / "capture.json").read_text() == before             # the input is untouched
    res = CliRunner().invoke(app, ["station", "apply", str(st), str(src), "--out", str(out)])
    assert res.exit_code == 2 and "exists already" in res.stderr
    st.write_text(json.dumps({"camera": {"size": [10, 10], "K": K}}))
    with pytest.raises(defectkit.InputError, match="camera.size"):
        apply_station(st, src, tmp_path / "other")
    st.write_text(json.dumps({"lens": {}}))
    with pytest.raises(defectkit.InputError, match="lens"):
        apply_station(st, src, tmp_path / "other2")


# ---------------------------------------------------------------- screen pose (mirror method)

def _mirror_views(poses, *, guess=True):
    from defectkit.patterns import phase_sequence
    from defectkit.sensor import Sensor
    from defectkit.synth.analytic import render_mirror
    from defectkit.synth.station import mirror_station
    from defectkit.synth.surfaces import Plane

    st = mirror_station(128, 96)
    R_true, t_true = np.array(st["screen"]["R"]), np.array(st["screen"]["t"])
    n0, p0 = np.array(st["prior"]["normal"]), np.array(st["prior"]["point"])
    sensor = Sensor(bit_depth=12, full_well_dn=3000.0, black_dn=40.0, e_per_dn=8.0, read_noise_dn=2.0)
    caps = []
    for k, (ax, ay, dz) in enumerate(poses):
        n = Rotation.from_euler("xy", [ax, ay], degrees=True).as_matrix() @ n0
        p = p0 + np.array([0.0, 0.0, dz])
        cap = render_mirror({**st, "prior": {"type": "plane", "point": p.tolist(), "normal": n.tolist()}}, Plane(),
                            phase_sequence((2048, 256, 32), steps=8), sensor=sensor, rng=k)
        # What a user knows before calibrating: the screen within 10 mm and 1°, each
        # mirror within 5 mm and 2°.
        Rg = Rotation.from_euler("xyz", [1, -1, 0.5], degrees=True).as_matrix() @ R_true
        tg = t_true + np.array([10.0, -8.0, 6.0])
        ng = Rotation.from_euler("xy", [2, -1.5], degrees=True).as_matrix() @ n
        meta = cap.meta.model_copy(update={
            "screen": cap.meta.screen.model_copy(update={"R": tuple(map(tuple, Rg)), "t": tuple(tg)}),
            "prior": cap.meta.prior.model_copy(update={"point": tuple(p + [0, 0, 5.0]), "normal": tuple(ng)})})
        caps.append(defectkit.Capture(frames=cap.frames, meta=meta, truth=cap.truth))
    return caps, st, R_true, t_true


POSES = [(0, 0, 0), (6, 0, -40), (0, 6, 40), (-5, -5, 20), (5, -4, -20)]


@pytest.mark.slow
def test_screen_pose_round_trip_and_normals():
    from defectkit.calibrate import calibrate_screen
    from defectkit.geometry import normals_from_decoded
    from defectkit.patterns import phase_sequence
    from defectkit.sensor import Sensor
    from defectkit.synth.analytic import render_mirror
    from defectkit.synth.surfaces import Sphere

    caps, st, R_true, t_true = _mirror_views(POSES)
    sc = calibrate_screen(caps)
    assert Rotation.from_matrix(sc.R @ R_true.T).magnitude() < 1e-4          # 0.1 mrad
    assert np.abs(sc.t - t_true).max() < 0.1                                 # 0.1 mm
    # Normals of a curved part with the recovered screen: within 2x the error with the true one.
    sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=None, read_noise_dn=1.0)
    part = render_mirror(st, Sphere(1000.0), phase_sequence((2048, 256, 32), steps=8), sensor=sensor, rng=9)
    dec = defectkit.decode(part)
    errs = []
    for R, t in ((R_true, t_true), (sc.R, sc.t)):
        scr = part.meta.screen.model_copy(update={"R": tuple(map(tuple, R)), "t": tuple(t)})
        cap = defectkit.Capture(frames=part.frames, meta=part.meta.model_copy(update={"screen": scr}))
        nf = normals_from_decoded(cap, dec)
        errs.append(np.nanmedian(np.linalg.norm(nf.normal - part.truth.normal, axis=-1)))
    assert errs[1] <= 2 * errs[0], errs


def test_screen_calibration_refuses_bad_pose_sets():
    from defectkit.calibrate import calibrate_screen

    caps, *_ = _mirror_views([(0, 0, 0), (0, 0, 30)])
    with pytest.raises(defectkit.InputError, match="at least 3"):
        calibrate_screen(caps)
    parallel, *_ = _mirror_views([(0, 0, 0), (0, 0, 30), (0, 0, -30)])
    with pytest.raises(defectkit.InputError, match="degenerate pose set"):
        calibrate_screen(parallel)


def test_reference_prior_recovers_the_plane(tmp_path):
    from defectkit.calibrate import reference_prior

    caps, st, R_true, t_true = _mirror_views([(4, -3, 15)])
    cap = caps[0]
    # The station's screen is calibrated (true); the prior is only a rough guess.
    scr = cap.meta.screen.model_copy(update={"R": tuple(map(tuple, R_true)), "t": tuple(t_true)})
    cap = defectkit.Capture(frames=cap.frames, meta=cap.meta.model_copy(update={"screen": scr}), truth=cap.truth)
    prior = reference_prior(cap)
    n = np.array(prior["normal"])
    pos = cap.truth.position.reshape(-1, 3)
    pos = pos[np.isfinite(pos).all(1)]
    # Every true surface point lies on the recovered plane within 0.1 mm, the normal within 0.1 mrad.
    assert np.abs((pos - np.array(prior["point"])) @ n).max() < 0.1
    n_true = np.nanmedian(cap.truth.normal.reshape(-1, 3), axis=0)
    assert np.arccos(np.clip(n @ (n_true / np.linalg.norm(n_true)), -1, 1)) < 1e-4
    folder = tmp_path / "ref"
    defectkit.write_capture(folder, cap)
    res = CliRunner().invoke(app, ["calibrate", "prior", str(folder), "--out", str(tmp_path / "st.json")])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "st.json").read_text())["prior"]["type"] == "plane"


def test_charuco_board_path():
    """ChArUco detection and calibration end to end. The views are OpenCV's board image
    warped by a homography (resampling costs ~0.3 px RMS), so this checks the path, at
    0.5 % on the focal length; the exact checkerboard renderer carries the 0.1 % test."""
    import cv2

    sq, mk, ppm = 10.0, 7.0, 20
    spec = {"type": "charuco", "squares": [8, 6], "square_mm": sq, "marker_mm": mk, "dictionary": "DICT_5X5_100"}
    cb = cv2.aruco.CharucoBoard((8, 6), sq, mk, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_100))
    board_img = cb.generateImage((8 * int(sq * ppm), 6 * int(sq * ppm)), marginSize=0)
    K = np.array([[800, 0, 319.5], [0, 805, 239.5], [0, 0, 1.0]])
    to_mm = np.array([[1 / ppm, 0, 0.5 / ppm], [0, 1 / ppm, 0.5 / ppm], [0, 0, 1]])
    rng = np.random.default_rng(3)
    imgs = []
    for _ in range(16):
        R = Rotation.from_euler("xyz", [rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-20, 20)],
                                degrees=True).as_matrix()
        z = rng.uniform(180, 240)
        c = np.array([rng.uniform(-0.25, 0.25) * z * 0.8, rng.uniform(-0.25, 0.25) * z * 0.6, z])
        H = K @ np.column_stack([R[:, 0], R[:, 1], c - R @ np.array([40.0, 30.0, 0.0])]) @ to_mm
        img = cv2.warpPerspective(board_img, H, (640, 480), flags=cv2.INTER_AREA, borderValue=200)
        imgs.append(np.clip(img + rng.normal(0, 1, img.shape), 0, 255).astype(np.uint8))
    cal = calibrate_camera(imgs, spec)
    assert len(cal.used) >= 14
    assert_allclose(cal.K[[0, 1], [0, 1]], K[[0, 1], [0, 1]], rtol=5e-3, atol=0)
    assert_allclose(cal.K[[0, 1], [2, 2]], K[[0, 1], [2, 2]], rtol=0, atol=5.0)
