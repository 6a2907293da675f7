"""Calibration targets for synthetic calibration round trips.

:func:`render_board_image` renders a checkerboard plane exactly through the full OpenCV
camera model (each pixel's footprint supersampled), so ``defectkit.calibrate`` can be
checked against known intrinsics.
"""

from __future__ import annotations

import numpy as np

from defectkit._errors import InputError
from defectkit.calibrate import board_from
from defectkit.geometry import sight_rays

__all__ = ["render_board_image"]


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
