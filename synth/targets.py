"""Calibration targets for synthetic calibration round trips.

:func:`render_board_image` renders a checkerboard plane exactly through the full OpenCV
camera model (each pixel's footprint supersampled), so ``defectkit.calibrate`` can be
checked against known intrinsics.

:func:`mirror_target_corners` and :func:`render_mirror_target` show a screen marker
target (``defectkit.calibrate.ScreenTarget``) as the camera sees it via a flat mirror:
the exact pinhole projection of the target's corners reflected in the mirror plane, and
the image (each camera pixel's rays reflected in the mirror onto the screen's pixels).
"""

from __future__ import annotations

import numpy as np

from defectkit._errors import InputError
from defectkit.calibrate import board_from, screen_target_from, screen_target_image, target_points
from defectkit.geometry import sight_rays

__all__ = ["render_board_image", "mirror_target_corners", "render_mirror_target"]


_RAYS: dict = {}


def render_board_image(camera, pose_R, pose_t, board, *, supersample: int = 4, rng=None, noise_dn: float = 1.0,
                       white: float = 220.0, black: float = 30.0) -> np.ndarray:
    """Exact synthetic image of a checkerboard plane (for calibration round trips).

    ``x_cam = pose_R @ [X, Y, 0] + pose_t`` (mm, board frame origin at the first inner
    corner). Each pixel averages ``supersample^2`` rays through OpenCV's full distortion.
    """
    board = board_from(board)
    if board.type != "checkerboard":
        raise InputError("board", "type", "synthetic images are made for checkerboards")
    rng = np.random.default_rng(rng)
    H, W = camera.height, camera.width
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    acc = np.zeros((H, W))
    n = np.asarray(pose_R)[:, 2]
    t = np.asarray(pose_t, float)
    cols, rows = board.inner_corners
    key = (camera.model_dump_json(), supersample)
    if key not in _RAYS:
        # The rays depend on the camera alone: undistort them once for every pose.
        _RAYS.clear()
        _RAYS[key] = [sight_rays(camera, np.stack([u + (k + 0.5) / supersample - 0.5,
                                                   v + (j + 0.5) / supersample - 0.5], -1))
                      for k in range(supersample) for j in range(supersample)]
    for d in _RAYS[key]:
        lam = (t @ n) / (d @ n)
        p = (d * lam[..., None] - t) @ np.asarray(pose_R)          # board coordinates
        X, Y = p[..., 0] / board.square_mm + 1.0, p[..., 1] / board.square_mm + 1.0
        inside = (X >= 0) & (X <= cols + 1) & (Y >= 0) & (Y <= rows + 1) & (lam > 0)
        margin = (X >= -1) & (X <= cols + 2) & (Y >= -1) & (Y <= rows + 2) & (lam > 0)
        sq = ((np.floor(X) + np.floor(Y)) % 2 == 0)
        acc += np.where(inside, np.where(sq, black, white), np.where(margin, white, 0.5 * white))
    img = acc / supersample ** 2 + rng.normal(0, noise_dn, (H, W))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _mirror(mirror):
    """``{"normal": n, "point": p}`` (or an (n, p) pair) to unit n and d with n . X = d."""
    n, p = (mirror["normal"], mirror["point"]) if isinstance(mirror, dict) else mirror
    n = np.asarray(n, float)
    n = n / np.linalg.norm(n)
    return n, float(n @ np.asarray(p, float))


def _screen_arrays(screen):
    get = (lambda k: screen[k]) if isinstance(screen, dict) else (lambda k: getattr(screen, k))
    return np.asarray(get("R"), float), np.asarray(get("t"), float), np.asarray(get("pitch_mm"), float)


def mirror_target_corners(camera, screen, mirror, target, *, rng=None, noise_px: float = 0.0):
    """Exact image positions of a screen target's corners seen via a flat mirror.

    Parameters
    ----------
    camera : Camera
        The camera (OpenCV model, distortion included).
    screen : Screen or dict
        ``R``, ``t``, ``pitch_mm`` of the real screen.
    mirror : dict
        ``{"normal": n, "point": p}``: the mirror plane (infinite).
    noise_px : float
        Standard deviation of Gaussian noise added to each corner coordinate, px.

    Returns
    -------
    screen_xy : (N, 2) float64
        Corners that the camera sees inside its image, screen px.
    image_uv : (N, 2) float64
        Their image positions, px.
    """
    import cv2

    R, t, pitch = _screen_arrays(screen)
    n, d = _mirror(mirror)
    sxy = target_points(target)
    S = (sxy * pitch) @ R[:, :2].T + t
    V = S - 2.0 * (S @ n - d)[:, None] * n
    front = (V[:, 2] > 1e-6) & (S @ n > d)            # the screen stands in front of the mirror
    uv = cv2.projectPoints(V.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), camera.K_array,
                           camera.dist_array)[0].reshape(-1, 2)
    inside = front & (uv[:, 0] > 2) & (uv[:, 1] > 2) & (uv[:, 0] < camera.width - 3) & (uv[:, 1] < camera.height - 3)
    uv = uv[inside]
    if noise_px:
        uv = uv + np.random.default_rng(rng).normal(0.0, noise_px, uv.shape)
    return sxy[inside], uv


def render_mirror_target(camera, screen, mirror, target, *, supersample: int = 3, rng=None, noise_dn: float = 1.0,
                         white: float = 220.0, black: float = 25.0, background: float = 8.0) -> np.ndarray:
    """The camera's image of a screen target via a flat (infinite) mirror, uint8.

    Each camera pixel averages ``supersample^2`` sight rays (through OpenCV's full
    distortion), each reflected in the mirror plane onto the screen; a screen pixel holds
    its displayed value over its whole area (nearest pixel). Rays that miss the screen see
    ``background``.
    """
    target = screen_target_from(target)
    img_s = screen_target_image(target).astype(np.float64) / 255.0
    SH, SW = img_s.shape
    R, t, pitch = _screen_arrays(screen)
    n, d = _mirror(mirror)
    rng = np.random.default_rng(rng)
    H, W = camera.height, camera.width
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    acc = np.zeros((H, W))
    zs = R[:, 2]
    for k in range(supersample):
        for j in range(supersample):
            r = sight_rays(camera, np.stack([u + (k + 0.5) / supersample - 0.5, v + (j + 0.5) / supersample - 0.5],
                                            -1))
            rn = r @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                lam = d / rn
                P = r * lam[..., None]
                rr = r - 2.0 * rn[..., None] * n
                mu = ((t - P) @ zs) / (rr @ zs)
                X = P + rr * mu[..., None] - t
                x = (X @ R[:, 0]) / pitch[0]
                y = (X @ R[:, 1]) / pitch[1]
            ok = (lam > 0) & (mu > 0) & np.isfinite(x) & np.isfinite(y)
            xi = np.rint(np.where(ok, x, -1)).astype(np.int64)
            yi = np.rint(np.where(ok, y, -1)).astype(np.int64)
            on = ok & (xi >= 0) & (xi < SW) & (yi >= 0) & (yi < SH)
            val = np.full((H, W), background)
            val[on] = black + (white - black) * img_s[yi[on], xi[on]]
            acc += val
    img = acc / supersample ** 2 + rng.normal(0, noise_dn, (H, W))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
