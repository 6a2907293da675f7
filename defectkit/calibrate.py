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
from pydantic import BaseModel, Field, field_validator, model_validator
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ._errors import InputError
from ._validation import StrictModel, load_document
from .decoding import decode
from .geometry import screen_to_camera, sight_rays
from .io import _capture_paths, read_capture, read_capture_meta

__all__ = ["BoardSpec", "CameraCalibration", "calibrate_camera", "ResponseCalibration", "calibrate_response",
           "ScreenTarget", "load_screen_target", "screen_target_image", "detect_screen_target",
           "MarkerScreenCalibration", "screen_pose_from_corners", "calibrate_screen_markers",
           "ScreenCalibration", "calibrate_screen", "reference_prior",
           "StationFile", "apply_station"]


class CheckerboardSpec(StrictModel):
    type: Literal["checkerboard"] = "checkerboard"
    inner_corners: tuple[Annotated[int, Field(ge=2)], Annotated[int, Field(ge=2)]]   # (columns, rows)
    square_mm: Annotated[float, Field(gt=0)]


def _aruco_dictionary(name: str) -> str:
    """Validate an OpenCV ArUco dictionary name (``DICT_5X5_100``, ``DICT_APRILTAG_36h11``...)."""
    if not (isinstance(name, str) and name.startswith("DICT_") and isinstance(getattr(cv2.aruco, name, None), int)):
        known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and n.upper() == n)
        raise ValueError(f"unknown ArUco dictionary {name!r}; OpenCV knows {', '.join(known)}")
    return name


def _dictionary_size(name: str) -> int:
    return int(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)).bytesList.shape[0])


class CharucoSpec(StrictModel):
    type: Literal["charuco"]
    squares: tuple[Annotated[int, Field(ge=3)], Annotated[int, Field(ge=3)]]         # (x, y)
    square_mm: Annotated[float, Field(gt=0)]
    marker_mm: Annotated[float, Field(gt=0)]
    dictionary: Literal[tuple(sorted(k for k in dir(cv2.aruco) if k.startswith("DICT_")))] = "DICT_5X5_100"  # cv2.aruco

    @field_validator("dictionary")
    @classmethod
    def _dict(cls, v):
        return _aruco_dictionary(v)

    @model_validator(mode="after")
    def _fits(self):
        if self.marker_mm >= self.square_mm:
            raise ValueError("marker_mm: must be smaller than square_mm")
        return self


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

    Blocks the station file does not give are kept from the capture. Everything is checked
    before anything is written: the new ``capture.json``, the station camera's size against
    the capture's frames (and part mask), and ``out`` not existing. The copy is made in a
    hidden sibling folder and renamed to ``out`` only once it reads back as a capture, so a
    failure leaves nothing behind.
    """
    import os
    import tempfile

    from .capture import Capture

    st = load_document(station_path, StationFile)
    folder, json_path = _capture_paths(capture_path)
    doc = json.loads(Path(json_path).read_text(encoding="utf-8")) if Path(json_path).is_file() else None
    if doc is None:
        raise InputError(str(json_path), "", "no such file")
    dest = Path(out)
    if dest.exists():
        raise InputError(str(dest), "", "exists already; refusing to overwrite it")
    src = read_capture(folder)              # the capture as it is (its own frames and camera)
    for key in ("camera", "screen", "prior"):
        block = getattr(st, key)
        if block is not None:
            if key == "camera" and "radiometry" in doc.get("camera", {}) and "radiometry" not in block:
                block = {**block, "radiometry": doc["camera"]["radiometry"]}
            doc[key] = block
    if st.station:
        doc["station"] = st.station
    text = json.dumps(doc, indent=1)
    meta = read_capture_meta(str(dest / "capture.json"), text=text)       # validate before writing
    H, W = src.frames.shape[1:]
    if tuple(meta.camera.size) != (W, H):
        raise InputError(str(station_path), "camera.size",
                         f"{list(meta.camera.size)} differs from the capture's frames, {W} x {H} px: the station "
                         f"was calibrated for another camera or resolution (capture {folder})")
    Capture(frames=src.frames, meta=meta, truth=None, path=str(station_path))     # count, size, bit depth
    part = getattr(meta, "part", None)
    if part is not None and getattr(part, "mask", None):
        m = cv2.imread(str(folder / part.mask), cv2.IMREAD_UNCHANGED)
        if m is not None and (m.shape[1], m.shape[0]) != (W, H):
            raise InputError(str(folder / part.mask), "", f"part mask {m.shape[1]} x {m.shape[0]} px differs "
                                                          f"from the frames, {W} x {H} px")
    if not dest.parent.is_dir():
        raise InputError(str(dest), "", f"folder {dest.parent} does not exist")
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".part", dir=dest.parent))
    try:
        shutil.copytree(folder, tmp, dirs_exist_ok=True)
        (tmp / "capture.json").write_text(text + "\n", encoding="utf-8")
        read_capture(tmp)          # the copy reads back as a capture
        os.rename(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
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


# ----------------------------------------------------------------- screen pose from markers

class _ScreenBlock(StrictModel):
    size_px: tuple[Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)]]
    pitch_mm: tuple[Annotated[float, Field(gt=0, allow_inf_nan=False)],
                    Annotated[float, Field(gt=0, allow_inf_nan=False)]]


class _ScreenBoard(StrictModel):
    """What every marker target shown on the screen has: its ArUco dictionary and where
    its top-left pixel sits on the screen."""

    dictionary: str = "DICT_5X5_250"
    origin_px: tuple[Annotated[int, Field(ge=0)], Annotated[int, Field(ge=0)]] = (0, 0)

    @field_validator("dictionary")
    @classmethod
    def _dict(cls, v):
        return _aruco_dictionary(v)


class ScreenCharuco(_ScreenBoard):
    """A ChArUco board shown on the screen, in screen pixels."""

    type: Literal["charuco"]
    squares: tuple[Annotated[int, Field(ge=3)], Annotated[int, Field(ge=3)]]         # (x, y)
    square_px: Annotated[int, Field(ge=8)]
    marker_px: Annotated[int, Field(ge=6)]

    @model_validator(mode="after")
    def _fits(self):
        if self.marker_px >= self.square_px:
            raise ValueError("marker_px: must be smaller than square_px")
        need = (self.squares[0] * self.squares[1]) // 2
        if need > _dictionary_size(self.dictionary):
            raise ValueError(f"dictionary: {self.dictionary} has {_dictionary_size(self.dictionary)} markers; "
                             f"a {self.squares[0]} x {self.squares[1]} board needs {need}")
        return self

    @property
    def extent_px(self):
        return self.squares[0] * self.square_px, self.squares[1] * self.square_px


class ScreenArucoGrid(_ScreenBoard):
    """A grid of ArUco markers shown on the screen, in screen pixels."""

    type: Literal["aruco_grid"]
    markers: tuple[Annotated[int, Field(ge=2)], Annotated[int, Field(ge=2)]]         # (x, y)
    marker_px: Annotated[int, Field(ge=6)]
    separation_px: Annotated[int, Field(ge=1)]

    @model_validator(mode="after")
    def _fits(self):
        need = self.markers[0] * self.markers[1]
        if need > _dictionary_size(self.dictionary):
            raise ValueError(f"dictionary: {self.dictionary} has {_dictionary_size(self.dictionary)} markers; "
                             f"a {self.markers[0]} x {self.markers[1]} grid needs {need}")
        return self

    @property
    def extent_px(self):
        m, s = self.marker_px, self.separation_px
        return self.markers[0] * (m + s) - s, self.markers[1] * (m + s) - s


class ScreenTarget(StrictModel):
    """A marker target shown on the screen (``defectkit.screen-target/1``).

    ``screen`` gives the screen's ``size_px`` and ``pitch_mm``; ``board`` the target in
    screen pixels: its image is shown with its top-left pixel at screen pixel
    ``origin_px``, so board point (X, Y) px lies at screen coordinate
    ``origin_px - 0.5 + (X, Y)`` (pixel centres at integers, capture-format.md).
    """

    format: Literal["defectkit.screen-target/1"] = "defectkit.screen-target/1"
    screen: _ScreenBlock
    board: Annotated[Union[ScreenCharuco, ScreenArucoGrid], Field(discriminator="type")]

    @model_validator(mode="after")
    def _on_screen(self):
        w, h = self.board.extent_px
        x0, y0 = self.board.origin_px
        if x0 + w > self.screen.size_px[0] or y0 + h > self.screen.size_px[1]:
            raise ValueError(f"board: a {w} x {h} px board at origin_px {[x0, y0]} does not fit the "
                             f"{self.screen.size_px[0]} x {self.screen.size_px[1]} px screen")
        return self


def load_screen_target(path) -> ScreenTarget:
    """Read a screen-target file (JSON); errors name the file and the field."""
    return load_document(path, ScreenTarget, skip=("charuco", "aruco_grid"))


def screen_target_from(spec) -> ScreenTarget:
    if isinstance(spec, ScreenTarget):
        return spec
    try:
        return ScreenTarget.model_validate(spec)
    except Exception as exc:
        import pydantic

        if isinstance(exc, pydantic.ValidationError):
            from ._validation import field_path

            e = exc.errors()[0]
            raise InputError("target", field_path(e["loc"], skip=("charuco", "aruco_grid")),
                             e["msg"].removeprefix("Value error, ")) from None
        raise


def _cv_board(board):
    dic = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
    if board.type == "charuco":
        return cv2.aruco.CharucoBoard(tuple(board.squares), float(board.square_px), float(board.marker_px), dic)
    return cv2.aruco.GridBoard(tuple(board.markers), float(board.marker_px), float(board.separation_px), dic)


def screen_target_image(target) -> np.ndarray:
    """The screen image to show, ``(SH, SW)`` uint8: the board on a white screen."""
    target = screen_target_from(target)
    b = target.board
    w, h = b.extent_px
    img = np.full(target.screen.size_px[::-1], 255, np.uint8)
    x0, y0 = b.origin_px
    img[y0:y0 + h, x0:x0 + w] = _cv_board(b).generateImage((w, h), marginSize=0)
    return img


def target_points(target) -> np.ndarray:
    """Every corner the target defines, ``(N, 2)`` screen px (pixel-centre coordinates)."""
    target = screen_target_from(target)
    b = target.board
    cvb = _cv_board(b)
    if b.type == "charuco":
        obj = np.asarray(cvb.getChessboardCorners(), float).reshape(-1, 3)
    else:
        obj = np.concatenate([np.asarray(o, float).reshape(-1, 3) for o in cvb.getObjPoints()])
    return obj[:, :2] + np.array(b.origin_px, float) - 0.5


def detect_screen_target(image, target, *, name: str = "image"):
    """Corners of the screen target found in one image seen via a mirror.

    The mirror flips the target left to right, so the image is searched flipped (and as
    is, for a screen that shows the target mirrored); the view with more corners wins.

    Returns
    -------
    screen_xy : (N, 2) float64
        The corners' screen coordinates, screen px.
    image_uv : (N, 2) float64
        Where the camera sees them, image px (as distorted by the lens).
    """
    target = screen_target_from(target)
    b = target.board
    g = _read_grey(image) if not isinstance(image, np.ndarray) else np.asarray(image)
    if g.ndim == 3:
        g = cv2.cvtColor(g, cv2.COLOR_BGR2GRAY)
    if g.dtype != np.uint8:
        g = cv2.normalize(g, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    cvb = _cv_board(b)
    W = g.shape[1]
    best = (np.zeros((0, 2)), np.zeros((0, 2)))
    for flipped in (True, False):
        im = cv2.flip(g, 1) if flipped else g
        if b.type == "charuco":
            det = cv2.aruco.CharucoDetector(cvb)
            cc, ci, _, _ = det.detectBoard(im)
            if ci is None or len(ci) < 4:
                continue
            obj, imgp = cvb.matchImagePoints(cc, ci)
        else:
            params = cv2.aruco.DetectorParameters()
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
            det = cv2.aruco.ArucoDetector(cvb.getDictionary(), params)
            corners, ids, _ = det.detectMarkers(im)
            if ids is None or len(ids) < 1:
                continue
            obj, imgp = cvb.matchImagePoints(corners, ids)
        if obj is None or len(obj) == 0:
            continue
        obj = np.asarray(obj, float).reshape(-1, 3)[:, :2]
        uv = np.asarray(imgp, float).reshape(-1, 2)
        if flipped:
            uv[:, 0] = (W - 1) - uv[:, 0]
        if len(obj) > len(best[0]):
            best = (obj + np.array(b.origin_px, float) - 0.5, uv)
        if len(best[0]) >= 8:
            break               # seen mirrored, as a mirror shows it: no need to look again
    return best


@dataclasses.dataclass(frozen=True)
class MarkerScreenCalibration:
    """The screen pose from a marker target seen via a flat mirror.

    ``R`` (3, 3), ``t`` (3,) mm: screen pixel (x, y) lies at ``R @ [x px, y py, 0] + t``
    (camera frame). ``cov`` (6, 6): the covariance of the pose, rad and mm, ordered
    ``(rx, ry, rz, tx, ty, tz)``; the rotation part is that of a small rotation vector
    ``delta`` with ``R_true = expm([delta]x) @ R`` (camera frame). ``std_rot_rad`` and
    ``std_t_mm`` are its diagonal's square roots. ``mirrors``: each mirror plane (unit
    normal toward the camera and the plane's point closest to the camera, mm) with its
    view's name. ``rms_px``: RMS reprojection residual of all corners; ``sigma_px`` the
    residual standard deviation the covariance is scaled by. ``n_points`` corners in
    ``used`` views; ``rejected``: views with too few corners.
    """

    R: np.ndarray
    t: np.ndarray
    cov: np.ndarray
    std_rot_rad: np.ndarray
    std_t_mm: np.ndarray
    mirrors: list
    rms_px: float
    sigma_px: float
    n_points: int
    used: tuple
    rejected: tuple
    seconds: float

    def screen_block(self, screen, base: Optional[dict] = None) -> dict:
        """The station file's ``screen`` block: ``base`` (kept: gamma, response) with this pose."""
        doc = dict(base or {"gamma": 1.0})
        doc.update({"size_px": list(screen.size_px), "pitch_mm": list(screen.pitch_mm),
                    "R": self.R.tolist(), "t": self.t.tolist()})
        return doc


def _skew(v):
    """(N, 3) -> (N, 3, 3) cross-product matrices."""
    z = np.zeros(v.shape[0])
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1), np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], 1)


def _left_jacobian(phi):
    th = float(np.linalg.norm(phi))
    Kx = _skew(phi[None])[0]
    if th < 1e-8:
        return np.eye(3) + 0.5 * Kx
    return np.eye(3) + (1 - np.cos(th)) / th ** 2 * Kx + (th - np.sin(th)) / th ** 3 * (Kx @ Kx)


class _MirrorProblem:
    """Reprojection of screen points through per-view mirror planes; analytic Jacobian.

    Parameters ``x = (delta (3), t (3), m_1 (3), ..., m_K (3))``: screen rotation
    ``expm([delta]x) @ R0``, translation, and each mirror plane as its point closest to the
    camera ``m`` (the plane is ``{X: m . X = |m|^2}``; a smooth chart with no pole).
    """

    def __init__(self, Q, view, uv, K, R0):
        self.Q, self.view, self.uv = Q, view, uv
        self.fx, self.fy, self.cx, self.cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        self.R0 = R0
        self.nv = int(view.max()) + 1

    def _parts(self, x):
        R = _rot(x[:3]) @ self.R0
        t = x[3:6]
        M = x[6:].reshape(-1, 3)[self.view]
        RQ = self.Q @ R.T
        S = RQ + t
        mu = np.einsum("ij,ij->i", M, M)
        s = np.einsum("ij,ij->i", M, S)
        alpha = s / mu - 1.0
        V = S - 2.0 * alpha[:, None] * M
        return R, RQ, S, M, mu, s, alpha, V

    def project(self, V):
        return np.stack([self.fx * V[:, 0] / V[:, 2] + self.cx, self.fy * V[:, 1] / V[:, 2] + self.cy], -1)

    def residuals(self, x):
        V = self._parts(x)[-1]
        return (self.project(V) - self.uv).ravel()

    def jacobian(self, x, *, local=False):
        R, RQ, S, M, mu, s, alpha, V = self._parts(x)
        N = len(V)
        iz = 1.0 / V[:, 2]
        dp = np.zeros((N, 2, 3))
        dp[:, 0, 0] = self.fx * iz
        dp[:, 0, 2] = -self.fx * V[:, 0] * iz ** 2
        dp[:, 1, 1] = self.fy * iz
        dp[:, 1, 2] = -self.fy * V[:, 1] * iz ** 2
        H = np.eye(3)[None] - 2.0 * M[:, :, None] * M[:, None, :] / mu[:, None, None]
        dS_rot = -_skew(RQ) @ (np.eye(3) if local else _left_jacobian(x[:3]))
        g = S / mu[:, None] - 2.0 * (s / mu ** 2)[:, None] * M
        dV_m = -2.0 * alpha[:, None, None] * np.eye(3)[None] - 2.0 * M[:, :, None] * g[:, None, :]
        dpH = dp @ H
        J = np.zeros((N, 2, 6 + 3 * self.nv))
        J[:, :, 0:3] = dpH @ dS_rot
        J[:, :, 3:6] = dpH
        blk = dp @ dV_m
        cols = 6 + 3 * self.view[:, None] + np.arange(3)[None]
        rows = np.arange(N)
        for c in range(3):
            J[rows, :, cols[:, c]] = blk[:, :, c]
        return J.reshape(2 * N, -1)


def _planar_pose(Qxy, uv, K):
    """Proper-rotation pose of a planar point set ``(x, y, 0)``: OpenCV IPPE then LM."""
    obj = np.column_stack([Qxy, np.zeros(len(Qxy))]).astype(np.float64)
    ok, rv, tv = cv2.solvePnP(obj, uv.astype(np.float64), K, None, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rv, tv = cv2.solvePnPRefineLM(obj, uv.astype(np.float64), K, None, rv, tv)
    return _rot(np.asarray(rv, float).ravel()), np.asarray(tv, float).ravel()


def _closed_form(virtual, names, min_angle_deg):
    """Screen pose and mirror planes from the virtual (mirrored) poses, closed form.

    The virtual pose of view i is the real one reflected: ``Rv_i = H_i R`` (improper) and
    ``tv_i = H_i t + 2 d_i n_i`` with ``H_i = I - 2 n_i n_i^T``. For planar points the
    proper rotation PnP returns is ``Rv_i diag(1, 1, -1)``, so ``Rp_i Rp_j^T = H_i H_j``:
    a rotation about ``n_i x n_j`` by twice the angle between the mirrors. Each mirror
    normal is thus perpendicular to the axes of all its pairwise rotations (Takahashi,
    Nobuhara & Matsuyama, CVPR 2012, DOI 10.1109/CVPR.2012.6247787); R follows by
    averaging ``H_i Rp_i diag(1, 1, -1)``, and t, d_i by linear least squares.
    """
    K = len(virtual)
    axes = np.zeros((K, K, 3))
    ang = np.zeros((K, K))
    for i in range(K):
        for j in range(K):
            if i != j:
                rv = Rotation.from_matrix(virtual[i][0] @ virtual[j][0].T).as_rotvec()
                ang[i, j] = np.linalg.norm(rv)
                axes[i, j] = rv
    if np.degrees(ang.max()) / 2 < min_angle_deg:
        raise InputError(", ".join(names), "", f"degenerate pose set: all mirrors within "
                                               f"{np.degrees(ang.max()) / 2:.1f}° of parallel; tilt them by more "
                                               f"than {min_angle_deg:g}° between poses")
    normals = []
    for i in range(K):
        A = np.delete(axes[i], i, axis=0)
        sv, vt = np.linalg.svd(A)[1:]
        if sv.size < 2 or sv[1] < 0.05 * max(sv[0], 1e-12) or np.degrees(sv[1]) / 2 < 0.5 * min_angle_deg:
            raise InputError(", ".join(names), "", "degenerate pose set: the mirrors were all tilted about one "
                                                   "axis; tilt them about two different axes")
        n = vt[-1]
        if n @ virtual[i][2] > 0:          # toward the camera: the virtual points lie behind the mirror
            n = -n
        normals.append(n)
    D = np.diag([1.0, 1.0, -1.0])
    acc = np.zeros((3, 3))
    for n, (Rp, _, _) in zip(normals, virtual):
        acc += (np.eye(3) - 2 * np.outer(n, n)) @ Rp @ D
    U, _, Vt = np.linalg.svd(acc)
    R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    A = np.zeros((3 * K, 3 + K))
    b = np.zeros(3 * K)
    for i, (n, (_, tp, _)) in enumerate(zip(normals, virtual)):
        A[3 * i:3 * i + 3, :3] = np.eye(3) - 2 * np.outer(n, n)
        A[3 * i:3 * i + 3, 3 + i] = 2 * n
        b[3 * i:3 * i + 3] = tp
    sol = np.linalg.lstsq(A, b, rcond=None)[0]
    return R, sol[:3], [n * d for n, d in zip(normals, sol[3:])]


def screen_pose_from_corners(views, camera, pitch_mm, *, names=None, min_views: int = 3, min_corners: int = 8,
                             min_angle_deg: float = 2.0) -> MarkerScreenCalibration:
    """The screen pose from screen corners seen via a flat mirror in several poses.

    Parameters
    ----------
    views : sequence of ((N_i, 2), (N_i, 2)) arrays
        Per mirror pose, the corners' screen coordinates (screen px) and where the camera
        saw them (image px, distorted as the lens does).
    camera : Camera or dict
        Intrinsics ``K`` and ``dist`` (known).
    pitch_mm : (2,) float
        Screen pixel pitch, mm.

    Notes
    -----
    The closed form of :func:`_closed_form` from each view's planar PnP starts a bundle
    adjustment over the screen pose and one plane per mirror that minimises the
    reprojection error of every corner through its mirror (``least_squares``, analytic
    Jacobian). The covariance is ``s^2 (J^T J)^-1`` at the solution with ``s^2`` the
    residual variance (sum of squares over 2N - P).
    """
    import time

    from .capture import Camera

    t0 = time.perf_counter()
    cam = camera if isinstance(camera, Camera) else Camera.model_validate(camera)
    names = list(names) if names is not None else [f"view[{i}]" for i in range(len(views))]
    used, rejected, kept = [], [], []
    for name, (sxy, uv) in zip(names, views):
        sxy, uv = np.asarray(sxy, float).reshape(-1, 2), np.asarray(uv, float).reshape(-1, 2)
        if len(sxy) < min_corners:
            rejected.append(f"{name} ({len(sxy)} corners)")
            continue
        used.append(name)
        kept.append((sxy, uv))
    if len(kept) < min_views:
        why = f"; too few corners in {', '.join(rejected)}" if rejected else ""
        raise InputError(", ".join(names) or "images", "", f"the target was found in {len(kept)} mirror pose(s) "
                                                           f"with {min_corners}+ corners; the screen pose needs at "
                                                           f"least {min_views}{why}")
    Kmat = cam.K_array
    dist = cam.dist_array
    pts, virt, view = [], [], []
    for k, (sxy, uv) in enumerate(kept):
        if np.any(dist != 0):
            uv = cv2.undistortPointsIter(uv.reshape(-1, 1, 2), Kmat, dist, None, Kmat,
                                         (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)).reshape(-1, 2)
        Qxy = sxy * np.asarray(pitch_mm, float)
        pose = _planar_pose(Qxy, uv, Kmat)
        if pose is None:
            raise InputError(used[k], "", "the target's pose in this view cannot be found (PnP failed)")
        centre = pose[0] @ np.append(Qxy.mean(0), 0.0) + pose[1]
        virt.append((pose[0], pose[1], centre))
        pts.append((Qxy, uv))
        view.append(np.full(len(sxy), k))
    R0, t0_, m0 = _closed_form(virt, used, min_angle_deg)
    Q = np.column_stack([np.concatenate([p[0] for p in pts]), np.zeros(sum(len(p[0]) for p in pts))])
    uv = np.concatenate([p[1] for p in pts])
    prob = _MirrorProblem(Q, np.concatenate(view), uv, Kmat, R0)
    x0 = np.concatenate([np.zeros(3), t0_, np.ravel(m0)])
    sol = least_squares(prob.residuals, x0, jac=prob.jacobian, method="lm", x_scale="jac",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
    R = _rot(sol.x[:3]) @ R0
    t = sol.x[3:6]
    r = prob.residuals(sol.x)
    J = prob.jacobian(sol.x, local=True)
    dof = max(r.size - J.shape[1], 1)
    s2 = float(r @ r) / dof
    JtJ = J.T @ J
    ev = np.linalg.eigvalsh(JtJ)
    if ev[0] <= 1e-12 * ev[-1]:
        raise InputError(", ".join(used), "", "degenerate pose set: the mirror poses do not determine the screen")
    cov_all = s2 * np.linalg.inv(JtJ)
    cov = cov_all[:6, :6]
    mirrors = []
    for name, m in zip(used, sol.x[6:].reshape(-1, 3)):
        n = -m / np.linalg.norm(m)
        mirrors.append({"view": name, "normal": n.tolist(), "point": m.tolist()})
    return MarkerScreenCalibration(
        R=R, t=t, cov=cov, std_rot_rad=np.sqrt(np.diag(cov)[:3]), std_t_mm=np.sqrt(np.diag(cov)[3:]),
        mirrors=mirrors, rms_px=float(np.sqrt(np.mean(r ** 2))), sigma_px=float(np.sqrt(s2)), n_points=len(uv),
        used=tuple(used), rejected=tuple(rejected), seconds=time.perf_counter() - t0)


def calibrate_screen_markers(images, target, camera, *, min_views: int = 3, min_corners: int = 8,
                             min_angle_deg: float = 2.0) -> MarkerScreenCalibration:
    """The screen's pose from a marker target on the screen seen via a flat mirror.

    Parameters
    ----------
    images : sequence of paths or (H, W) arrays
        One image per mirror pose (at least ``min_views``), the mirror tilted about two
        different axes between poses.
    target : ScreenTarget, dict or path
        The screen and the board it shows (:class:`ScreenTarget`).
    camera : Camera or dict
        Calibrated intrinsics (``size``, ``K``, ``dist``); images must have its size.

    Raises
    ------
    InputError
        One line: an image of the wrong size, too few views with enough corners, or a
        degenerate pose set.
    """
    from .capture import Camera

    target = load_screen_target(target) if isinstance(target, (str, Path)) else screen_target_from(target)
    cam = camera if isinstance(camera, Camera) else Camera.model_validate(camera)
    views, names = [], []
    for k, im in enumerate(images):
        name = str(im) if not isinstance(im, np.ndarray) else f"image[{k}]"
        g = _read_grey(im) if not isinstance(im, np.ndarray) else np.asarray(im)
        if (g.shape[1], g.shape[0]) != tuple(cam.size):
            raise InputError(name, "", f"size {g.shape[1]} x {g.shape[0]} differs from the camera's "
                                       f"{cam.size[0]} x {cam.size[1]} (camera.size)")
        views.append(detect_screen_target(g, target, name=name))
        names.append(name)
    return screen_pose_from_corners(views, cam, target.screen.pitch_mm, names=names, min_views=min_views,
                                    min_corners=min_corners, min_angle_deg=min_angle_deg)
