"""Calibrate a station: camera intrinsics, screen response, and station files for captures.

- :func:`calibrate_camera`: OpenCV's calibration from images of a checkerboard or a
  ChArUco board, with the RMS reprojection error and each parameter's standard deviation;
- :func:`calibrate_response`: displayed level against camera grey value from a capture's
  uniform frames, as the ``response`` table, with a gamma fit for reference;
- :class:`StationFile` and :func:`apply_station`: a station's ``camera``, ``screen`` and
  ``prior`` blocks, written into a capture's ``capture.json`` (a new folder: the user's
  capture is never overwritten).

- :func:`calibrate_screen`: the screen's pose by the flat-mirror method (three or more
  mirror poses, solved jointly with the mirror planes);
- :func:`reference_prior`: the plane of a flat reference part as the ``prior``.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Annotated, Literal, Optional, Union

import cv2
import numpy as np
from pydantic import BaseModel, Field
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ._errors import InputError
from ._validation import StrictModel, load_document
from .decoding import decode
from .geometry import screen_to_camera, sight_rays
from .io import _capture_paths, read_capture, read_capture_meta

__all__ = ["BoardSpec", "CameraCalibration", "calibrate_camera", "ResponseCalibration", "calibrate_response",
           "ScreenCalibration", "calibrate_screen", "reference_prior",
           "StationFile", "apply_station"]


class CheckerboardSpec(StrictModel):
    type: Literal["checkerboard"] = "checkerboard"
    inner_corners: tuple[Annotated[int, Field(ge=2)], Annotated[int, Field(ge=2)]]   # (columns, rows)
    square_mm: Annotated[float, Field(gt=0)]


class CharucoSpec(StrictModel):
    type: Literal["charuco"]
    squares: tuple[Annotated[int, Field(ge=3)], Annotated[int, Field(ge=3)]]         # (x, y)
    square_mm: Annotated[float, Field(gt=0)]
    marker_mm: Annotated[float, Field(gt=0)]
    dictionary: Literal[tuple(sorted(k for k in dir(cv2.aruco) if k.startswith("DICT_")))] = "DICT_5X5_100"  # cv2.aruco


BoardSpec = Annotated[Union[CheckerboardSpec, CharucoSpec], Field(discriminator="type")]


class _Board(BaseModel):
    board: BoardSpec


def load_board(path) -> Union[CheckerboardSpec, CharucoSpec]:
    """Read a board spec file (JSON); errors name the file and the field."""
    return load_document(path, _Board, text=_wrap(path), skip=("board", "checkerboard", "charuco")).board


def _wrap(path) -> str:
    try:
        return '{"board": ' + Path(path).read_text(encoding="utf-8") + "}"
    except FileNotFoundError:
        raise InputError(str(path), "", "no such file") from None


def board_from(spec) -> Union[CheckerboardSpec, CharucoSpec]:
    if isinstance(spec, (CheckerboardSpec, CharucoSpec)):
        return spec
    return _Board.model_validate({"board": spec}).board


@dataclasses.dataclass(frozen=True)
class CameraCalibration:
    """``K`` (3, 3), ``dist`` (5,), RMS reprojection error (px), standard deviations of
    ``fx, fy, cx, cy, k1, k2, p1, p2, k3``, the images used and those without a board."""

    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    std: dict
    image_size: tuple
    used: tuple
    rejected: tuple

    def camera_block(self) -> dict:
        return {"size": list(self.image_size), "K": self.K.tolist(), "dist": self.dist.tolist()}


def _read_grey(path):
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(str(path), "", "cannot be read as an image")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return img


def _detect(img, board):
    """Object points (N, 3) mm and image points (N, 2) px of the corners found, or None."""
    if board.type == "checkerboard":
        ok, corners = cv2.findChessboardCornersSB(img, tuple(board.inner_corners), flags=cv2.CALIB_CB_ACCURACY)
        if not ok:
            return None
        cols, rows = board.inner_corners
        obj = np.zeros((rows * cols, 3), np.float32)
        obj[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * board.square_mm
        return obj, corners.reshape(-1, 2)
    dic = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
    cb = cv2.aruco.CharucoBoard(tuple(board.squares), board.square_mm, board.marker_mm, dic)
    det = cv2.aruco.CharucoDetector(cb)
    ch_corners, ch_ids, _, _ = det.detectBoard(img)
    if ch_ids is None or len(ch_ids) < 6:
        return None
    obj, imgp = cb.matchImagePoints(ch_corners, ch_ids)
    return obj.reshape(-1, 3).astype(np.float32), imgp.reshape(-1, 2).astype(np.float32)


def calibrate_camera(images, board, *, fix_k3: bool = True) -> CameraCalibration:
    """Intrinsics and distortion from images of a calibration board.

    Parameters
    ----------
    images : sequence of paths or (H, W) arrays
        Views of the board in different poses (at least three with the board found).
    board : dict or BoardSpec
        ``{"type": "checkerboard", "inner_corners": [cols, rows], "square_mm": s}`` or
        ``{"type": "charuco", "squares": [x, y], "square_mm": s, "marker_mm": m}``.
    fix_k3 : bool
        Hold k3 at zero (OpenCV's advice unless the lens is strongly distorted).
    """
    board = board_from(board)
    objs, imgs, used, rejected, size = [], [], [], [], None
    for k, im in enumerate(images):
        name = str(im) if not isinstance(im, np.ndarray) else f"image[{k}]"
        g = _read_grey(im) if not isinstance(im, np.ndarray) else np.asarray(im, np.uint8)
        if size is None:
            size = (g.shape[1], g.shape[0])
        elif (g.shape[1], g.shape[0]) != size:
            raise InputError(name, "", f"size {g.shape[1]} x {g.shape[0]} differs from the first image's {size}")
        found = _detect(g, board)
        if found is None:
            rejected.append(name)
            continue
        objs.append(found[0])
        imgs.append(found[1])
        used.append(name)
    if len(used) < 3:
        raise InputError(", ".join(rejected[:3]) + ("..." if len(rejected) > 3 else "") if rejected else "images",
                         "", f"the board was found in {len(used)} image(s); calibration needs at least 3")
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, dist, _, _, std_in, _, _ = cv2.calibrateCameraExtended(objs, imgs, size, None, None, flags=flags,
                                                                   criteria=crit)
    names = ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"]
    std = {n: float(v) for n, v in zip(names, np.asarray(std_in).ravel()[:9])}
    return CameraCalibration(K=np.asarray(K, float), dist=np.asarray(dist, float).ravel()[:5], rms_px=float(rms),
                             std=std, image_size=size, used=tuple(used), rejected=tuple(rejected))


@dataclasses.dataclass(frozen=True)
class ResponseCalibration:
    """Measured screen response: ``table`` rows ``[displayed value, relative radiance]``,
    the best power-law ``gamma`` and its RMS misfit."""

    table: list
    gamma: float
    gamma_rms: float


def calibrate_response(capture, *, min_levels: int = 4) -> ResponseCalibration:
    """The screen-to-camera response from a capture's uniform frames.

    Every uniform level's frame is black-corrected with the level-0 frame (or the
    radiometry's black level) and normalised by the level-1 frame per pixel; the median over
    lit pixels is the relative radiance of that level. Levels must include 0 and 1.
    """
    levels = [(i, e.level) for i, e in enumerate(capture.sequence) if e.type == "uniform"]
    src = capture.path or "capture"
    if len({lv for _, lv in levels}) < min_levels:
        raise InputError(src, "sequence", f"response calibration needs uniform frames at {min_levels} or more "
                                          f"levels, got {len({lv for _, lv in levels})}")
    by = {}
    for i, lv in levels:
        by.setdefault(lv, []).append(capture.frames[i].astype(np.float64))
    if 0.0 not in by or 1.0 not in by:
        raise InputError(src, "sequence", "response calibration needs uniform frames at levels 0 and 1")
    mean = {lv: np.mean(v, axis=0) for lv, v in by.items()}
    dark, white = mean[0.0], mean[1.0]
    span = white - dark
    sat = capture.saturation_dn
    lit = (span > 0.2 * np.percentile(span, 95)) & (white < sat)
    if np.count_nonzero(lit) < 16:
        raise InputError(src, "frames", "too few lit, unsaturated pixels to measure the response")
    table = []
    for lv in sorted(mean):
        r = float(np.median(((mean[lv] - dark) / span)[lit]))
        table.append([float(lv), r])
    # The response's offset at 0 is the screen's black level relative to white.
    v = np.array([t[0] for t in table])
    r = np.array([t[1] for t in table])
    sel = (v > 0) & (r > 0)
    g = float(np.sum(np.log(r[sel]) * np.log(v[sel])) / np.sum(np.log(v[sel]) ** 2)) if sel.any() else 1.0
    rms = float(np.sqrt(np.mean((v[sel] ** g - r[sel]) ** 2))) if sel.any() else 0.0
    return ResponseCalibration(table=table, gamma=g, gamma_rms=rms)


class StationFile(StrictModel):
    """A station's calibration: the ``camera``, ``screen`` and ``prior`` blocks of captures."""

    format: Literal["defectkit.station/1"] = "defectkit.station/1"
    camera: Optional[dict] = None
    screen: Optional[dict] = None
    prior: Optional[dict] = None
    station: Optional[str] = None


def apply_station(station_path, capture_path, out) -> Path:
    """Copy a capture to ``out`` with its ``camera``/``screen``/``prior`` from a station file.

    Blocks the station file does not give are kept from the capture; the result is
    validated as a capture before anything is written.
    """
    st = load_document(station_path, StationFile)
    folder, json_path = _capture_paths(capture_path)
    doc = json.loads(Path(json_path).read_text(encoding="utf-8")) if Path(json_path).is_file() else None
    if doc is None:
        raise InputError(str(json_path), "", "no such file")
    for key in ("camera", "screen", "prior"):
        block = getattr(st, key)
        if block is not None:
            if key == "camera" and "radiometry" in doc.get("camera", {}) and "radiometry" not in block:
                block = {**block, "radiometry": doc["camera"]["radiometry"]}
            doc[key] = block
    if st.station:
        doc["station"] = st.station
    text = json.dumps(doc, indent=1)
    read_capture_meta(str(Path(out) / "capture.json"), text=text)       # validate before writing
    dest = Path(out)
    if dest.exists():
        raise InputError(str(dest), "", "exists already; refusing to overwrite it")
    shutil.copytree(folder, dest)
    (dest / "capture.json").write_text(text + "\n", encoding="utf-8")
    read_capture(dest)          # the frames still match the (new) camera block
    return dest


@dataclasses.dataclass(frozen=True)
class ScreenCalibration:
    """Screen pose ``R`` (3, 3), ``t`` (3,) mm (camera frame), each mirror plane (unit normal
    toward the camera and the point on it closest to the camera, mm), and the residuals."""

    R: np.ndarray
    t: np.ndarray
    mirrors: list
    rms_mm: float
    max_mm: float
    n_points: int

    def screen_block(self, screen) -> dict:
        doc = screen.model_dump(mode="json", exclude_none=True)
        doc["R"] = self.R.tolist()
        doc["t"] = self.t.tolist()
        return doc


def _rot(v):
    return Rotation.from_rotvec(v).as_matrix()


def calibrate_screen(captures, *, decoded=None, per_view: int = 10000, min_views: int = 3,
                     min_angle_deg: float = 2.0) -> ScreenCalibration:
    """The screen's pose from a flat mirror seen in several poses (the mirror method).

    Each capture shows the coded screen through a flat mirror; its ``screen`` block is the
    starting guess of the pose (and gives pitch and size), its ``prior`` (a plane) the
    starting guess of that mirror. For every valid pixel, the decoded screen point reflected
    through its mirror's plane must lie on the pixel's sight ray; screen pose and mirror
    planes are solved jointly (scipy least squares) on a sample of pixels per view.

    Raises
    ------
    InputError
        Fewer than ``min_views`` captures, a capture without a plane prior, or mirror poses
        that are all (nearly) parallel: then the pose is not determined.
    """
    caps = list(captures)
    names = [c.path or f"capture[{i}]" for i, c in enumerate(caps)]
    if len(caps) < min_views:
        raise InputError(", ".join(names) or "captures", "", f"{len(caps)} mirror pose(s); the screen pose needs at "
                                                             f"least {min_views}")
    decs = list(decoded) if decoded is not None else [decode(c) for c in caps]
    scr0 = caps[0].screen
    px, py = scr0.pitch_mm
    rays, sxy, guesses = [], [], []
    rng = np.random.default_rng(0)
    for c, d, name in zip(caps, decs, names):
        if c.prior is None or c.prior.type != "plane":
            raise InputError(name, "prior", "each mirror capture needs a plane prior: the mirror's rough pose")
        ok = np.flatnonzero(d.valid.ravel())
        if ok.size < 20:
            raise InputError(name, "frames", "too few decoded pixels to see the mirror")
        sel = rng.choice(ok, size=min(per_view, ok.size), replace=False)
        r = sight_rays(c.camera).reshape(-1, 3)[sel]
        rays.append(r / np.linalg.norm(r, axis=1, keepdims=True))
        sxy.append(d.screen_xy.reshape(-1, 2)[sel])
        n = np.array(c.prior.normal, float)
        n /= np.linalg.norm(n)
        guesses.append((n, float(np.dot(n, c.prior.point))))
    normals0 = np.array([g[0] for g in guesses])
    ang = np.degrees(np.arccos(np.clip(normals0 @ normals0.T, -1, 1)))
    if ang.max() < min_angle_deg:
        raise InputError(", ".join(names), "prior", f"degenerate pose set: all mirrors within {ang.max():.1f}° of "
                                                    f"parallel; tilt them by more than {min_angle_deg:g}°")
    K = len(caps)

    def unpack(x):
        Rs = _rot(x[:3])
        ts = x[3:6]
        planes = []
        for k in range(K):
            a, b, dk = x[6 + 3 * k: 9 + 3 * k]
            n = np.array([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), -np.cos(a)])
            planes.append((n, dk))
        return Rs, ts, planes

    def residuals(x):
        Rs, ts, planes = unpack(x)
        out = []
        for k in range(K):
            n, dk = planes[k]
            L = sxy[k][:, :1] * px * Rs[:, 0] + sxy[k][:, 1:2] * py * Rs[:, 1] + ts
            Lp = L - 2.0 * (L @ n - dk)[:, None] * n
            r = rays[k]
            perp = Lp - (Lp * r).sum(1, keepdims=True) * r
            out.append(perp.ravel())
        return np.concatenate(out)

    x0 = [*Rotation.from_matrix(scr0.R_array).as_rotvec(), *scr0.t_array]
    for n, dk in guesses:
        a = float(np.arccos(np.clip(-n[2], -1, 1)))
        b = float(np.arctan2(n[1], n[0]))
        x0 += [a, b, dk]
    sol = least_squares(residuals, np.array(x0), method="trf", x_scale="jac", xtol=1e-14, ftol=1e-14, gtol=1e-14,
                        max_nfev=2000)
    Rs, ts, planes = unpack(sol.x)
    res = residuals(sol.x).reshape(-1, 3)
    dist = np.linalg.norm(res, axis=1)
    # The solution's own conditioning: a pose set that determines too little shows as a
    # near-singular Jacobian even when the normals differ.
    J = sol.jac[:, :6]
    sv = np.linalg.svd(J, compute_uv=False)
    if sv[-1] < 1e-9 * sv[0]:
        raise InputError(", ".join(names), "prior", "degenerate pose set: the mirror poses do not determine the screen")
    mirrors = [{"normal": n.tolist(), "point": (n * dk).tolist()} for n, dk in planes]
    return ScreenCalibration(R=Rs, t=ts, mirrors=mirrors, rms_mm=float(np.sqrt(np.mean(dist ** 2))),
                             max_mm=float(dist.max()), n_points=int(dist.size))


def reference_prior(capture, decoded=None, *, per_view: int = 20000) -> dict:
    """The plane of a flat reference part, as the capture's ``prior`` block.

    With the station's screen calibrated, a flat mirror-like part's plane is the one whose
    reflections send every pixel's sight ray to the screen point it decoded (the mirror
    problem of :func:`calibrate_screen` with the screen held fixed). The capture's own
    ``prior`` (a rough plane) is the starting guess.
    """
    src = capture.path or "capture"
    if capture.prior is None or capture.prior.type != "plane":
        raise InputError(src, "prior", "needs a rough plane prior as the starting guess")
    d = decoded if decoded is not None else decode(capture)
    ok = np.flatnonzero(d.valid.ravel())
    if ok.size < 20:
        raise InputError(src, "frames", "too few decoded pixels on the reference part")
    sel = np.random.default_rng(0).choice(ok, size=min(per_view, ok.size), replace=False)
    r = sight_rays(capture.camera).reshape(-1, 3)[sel]
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    scr = capture.screen
    L = screen_to_camera(scr, d.screen_xy.reshape(-1, 2)[sel])
    n0 = np.array(capture.prior.normal, float)
    n0 /= np.linalg.norm(n0)

    def plane(x):
        a, b, dk = x
        return np.array([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), -np.cos(a)]), dk

    def residuals(x):
        n, dk = plane(x)
        Lp = L - 2.0 * (L @ n - dk)[:, None] * n
        return (Lp - (Lp * r).sum(1, keepdims=True) * r).ravel()

    x0 = [float(np.arccos(np.clip(-n0[2], -1, 1))), float(np.arctan2(n0[1], n0[0])),
          float(np.dot(n0, capture.prior.point))]
    sol = least_squares(residuals, np.array(x0), method="trf", x_scale="jac", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    n, dk = plane(sol.x)
    # The prior's point: where the optical axis meets the plane (the field's centre).
    axis = sight_rays(capture.camera, np.array([(capture.camera.width - 1) / 2, (capture.camera.height - 1) / 2]))
    point = axis * (dk / float(axis @ n))
    return {"type": "plane", "point": point.tolist(), "normal": n.tolist()}
