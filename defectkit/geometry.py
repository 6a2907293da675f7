"""From decoded screen coordinates to surface normals, slopes and points (seed eq. 1-9).

A decoded screen point fixes a surface normal only once the surface point is known
(eq. 2: the measured normal field ``n_m(x)`` is defined everywhere in the volume), and the
surface only up to a one-parameter family; the capture's ``prior`` selects it. Normals
follow the law of reflection, ``n ∝ r̂ - ŝ``, pointing out of the surface toward the camera
(DESIGN.md; the seed's eq. 1 writes the opposite sign).

For curved parts the prior plane is only a start: normals -> slopes in the part frame ->
heights (integrated with each pixel's true footprint on the part) -> sight rays
re-intersected -> normals, until the height change is below tolerance (the non-linear
problem, eq. 5 and 9).
"""

from __future__ import annotations

import dataclasses
import functools
import os
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
from scipy import ndimage

from ._errors import InputError
from ._grid import bilinear, grid_gradient
from ._integrate import integrate
from .capture import Camera, Capture, PlanePrior, PointPrior, Screen

__all__ = [
    "INLINE_BLOCK_MM",
    "pixel_footprint_mm",
    "PartFrame",
    "NormalField",
    "sight_rays",
    "project_points",
    "screen_to_camera",
    "camera_to_screen",
    "reflection_normals",
    "measured_normals",
    "part_frame",
    "intersect_plane",
    "prior_screen_xy",
    "normals_from_decoded",
    "normal_disparity",
    "two_view_surface",
]


#: The refinement blocks of inline inspection and of training (``coarse_block_mm`` of
#: :func:`normals_from_decoded`), mm on the part.
INLINE_BLOCK_MM = 0.5

#: The block refinement in compiled passes (:func:`_refine_on_blocks`); False runs the
#: numpy loop of :func:`normals_from_decoded` instead (the reference the tests compare).
_COMPILED_BLOCKS = True

#: The block refinement's per-pixel passes in their vectorizing forms
#: (``_normal_kernels.surface_iter_rows`` / ``surface_store_rows`` for cameras without
#: lens distortion, ``block_gradient_rows_vec``); False runs ``surface_rows`` and
#: ``block_gradient_rows`` (the same values bit for bit; the tests compare them).
_VECTOR_PASSES = True

#: Threads of the block refinement's compiled passes (they release the GIL).
NORMAL_THREADS = max(1, min(2, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))


# ----------------------------------------------------------------------------- camera

def sight_rays(camera: Camera, pixels=None) -> np.ndarray:
    """Undistorted sight-ray directions with unit z (``[x/z, y/z, 1]``), camera frame.

    Parameters
    ----------
    camera : Camera
        OpenCV intrinsics ``K`` and distortion ``dist``.
    pixels : (..., 2) array, optional
        Image points (u, v) = (column, row), px. Default: every pixel centre, ``(H, W, 2)``.

    Returns
    -------
    (..., 3) float64 array
        Directions with z = 1 (multiply by a depth to get a point at that depth).
    """
    if pixels is None:
        v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
        pixels = np.stack([u, v], axis=-1)
    px = np.asarray(pixels, dtype=np.float64)
    shape = px.shape[:-1]
    pts = px.reshape(-1, 2)
    K = camera.K_array
    dist = camera.dist_array
    if np.any(dist != 0):
        # Iterative undistortion converges badly for strong distortion with the default
        # 5 iterations; ask for more and a tight epsilon.
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
        src = pts.reshape(-1, 1, 2)
        if hasattr(cv2, "undistortPointsIter"):      # OpenCV 4
            und = cv2.undistortPointsIter(src, K, dist, None, None, crit)
        else:                                         # OpenCV 5 folded the criteria in
            und = cv2.undistortPoints(src, K, dist, None, None, criteria=crit)
        und = und.reshape(-1, 2)
    else:
        und = np.stack([(pts[:, 0] - K[0, 2] - K[0, 1] * (pts[:, 1] - K[1, 2]) / K[1, 1]) / K[0, 0],
                        (pts[:, 1] - K[1, 2]) / K[1, 1]], axis=1)
    out = np.concatenate([und, np.ones((und.shape[0], 1))], axis=1)
    return out.reshape(shape + (3,))


def project_points(camera: Camera, points) -> np.ndarray:
    """Camera-frame points (..., 3) mm to image pixels (..., 2), with distortion."""
    p = np.asarray(points, dtype=np.float64)
    shape = p.shape[:-1]
    flat = p.reshape(-1, 3)
    dist = camera.dist_array
    K = camera.K_array
    with np.errstate(divide="ignore", invalid="ignore"):
        if np.any(dist != 0):
            out, _ = cv2.projectPoints(flat.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
            out = out.reshape(-1, 2)
            out[flat[:, 2] <= 0] = np.nan
        else:
            x, y = flat[:, 0] / flat[:, 2], flat[:, 1] / flat[:, 2]
            out = np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=1)
            out[flat[:, 2] <= 0] = np.nan
    return out.reshape(shape + (2,))


# ----------------------------------------------------------------------------- screen

def screen_to_camera(screen: Screen, screen_xy) -> np.ndarray:
    """Screen px (..., 2) to camera-frame points (..., 3) mm: ``R @ [x px, y py, 0] + t``."""
    xy = np.asarray(screen_xy, dtype=np.float64)
    local = np.stack([xy[..., 0] * screen.pitch_mm[0], xy[..., 1] * screen.pitch_mm[1]], axis=-1)
    R = screen.R_array
    return local[..., 0:1] * R[:, 0] + local[..., 1:2] * R[:, 1] + screen.t_array


def camera_to_screen(screen: Screen, points) -> np.ndarray:
    """Camera-frame points on the screen plane (..., 3) mm back to screen px (..., 2)."""
    local = (np.asarray(points, dtype=np.float64) - screen.t_array) @ screen.R_array
    return np.stack([local[..., 0] / screen.pitch_mm[0], local[..., 1] / screen.pitch_mm[1]], axis=-1)


# ----------------------------------------------------------------------------- normals

def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / n


def reflection_normals(points, screen_points) -> np.ndarray:
    """Normals by the law of reflection for hypothesised surface points (seed eq. 1-2).

    Parameters
    ----------
    points : (..., 3) array
        Surface points x, camera frame, mm (the camera centre is the origin).
    screen_points : (..., 3) array
        Screen points l seen by reflection at x, camera frame, mm.

    Returns
    -------
    (..., 3) float64 array
        Unit normals ``(r̂ - ŝ) / ||r̂ - ŝ||`` with ŝ = x/|x| and r̂ = (l - x)/|l - x|;
        they point toward the camera.
    """
    x = np.asarray(points, dtype=np.float64)
    l = np.asarray(screen_points, dtype=np.float64)
    return _unit(_unit(l - x) - _unit(x))


def measured_normals(points, decoded_screen_xy, camera: Camera, screen: Screen) -> np.ndarray:
    """The measured normal field ``n_m(x)`` anywhere in the volume (seed eq. 2).

    Each point is projected into the camera, the decoded screen coordinate is read there
    (bilinear interpolation of the ``(H, W, 2)`` map), and the normal is the one a mirror at
    that point would need to show that screen point.
    """
    pts = np.asarray(points, dtype=np.float64)
    uv = project_points(camera, pts)
    xy = bilinear(decoded_screen_xy, uv[..., 0], uv[..., 1])
    return reflection_normals(pts, screen_to_camera(screen, xy))


# ----------------------------------------------------------------------------- prior

@dataclasses.dataclass(frozen=True)
class PartFrame:
    """The part frame of capture-format.md: origin on the surface, z along the prior normal.

    ``x_cam = origin + R @ x_part`` (mm); the columns of ``R`` are the part axes.
    """

    origin: np.ndarray
    R: np.ndarray

    @property
    def normal(self) -> np.ndarray:
        return self.R[:, 2]

    def to_part(self, points_cam) -> np.ndarray:
        return (np.asarray(points_cam, dtype=np.float64) - self.origin) @ self.R

    def to_camera(self, points_part) -> np.ndarray:
        return np.asarray(points_part, dtype=np.float64) @ self.R.T + self.origin

    def vectors_to_part(self, vectors_cam) -> np.ndarray:
        return np.asarray(vectors_cam, dtype=np.float64) @ self.R


def part_frame(prior, camera: Camera | None = None) -> PartFrame:
    """The part frame of a plane or point prior (capture-format.md)."""
    if isinstance(prior, PointPrior):
        if camera is None:
            raise InputError("prior", "pixel", "a point prior needs the camera to place its point")
        ray = sight_rays(camera, np.array(prior.pixel, dtype=np.float64))
        origin = ray * prior.z_mm
    elif isinstance(prior, PlanePrior):
        origin = np.array(prior.point, dtype=np.float64)
    else:
        raise InputError("prior", "type", "capture has no prior: deflectometry alone cannot fix the surface")
    z = np.array(prior.normal, dtype=np.float64)
    z /= np.linalg.norm(z)
    if np.dot(z, origin) >= 0:
        raise InputError("prior", "normal", "must point toward the camera (normal . point < 0)")
    xa = np.array(prior.x_axis if prior.x_axis is not None else (1.0, 0.0, 0.0), dtype=np.float64)
    x = xa - np.dot(xa, z) * z
    if np.linalg.norm(x) < 1e-9:
        raise InputError("prior", "x_axis", "is parallel to the prior normal")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return PartFrame(origin=origin, R=np.stack([x, y, z], axis=1))


def prior_screen_xy(camera: Camera, screen: Screen, prior) -> np.ndarray:
    """Screen px (H, W, 2) each pixel would see by reflection in the prior's plane.

    Every pixel's sight ray meets the plane through the prior's point normal to its normal
    and is reflected there onto the screen plane: what a part lying on its prior shows.
    NaN where the plane or the screen lies behind the ray. The decoder takes a relative
    decode's whole-period offset from it, and its diagnoses the expected axis orientation.
    """
    return prior_screen_of_rays(camera, screen, prior, _unit(sight_rays(camera)))


def prior_screen_of_rays(camera: Camera, screen: Screen, prior, d) -> np.ndarray:
    """:func:`prior_screen_xy` for given unit sight rays ``d`` (..., 3): screen px (..., 2).

    One copy of the reflection arithmetic, for the whole field and for a subset of its
    pixels (the decoder's sequence check reads a few bands).
    """
    frame = part_frame(prior, camera)
    n = frame.normal
    x = intersect_plane(d, frame.origin, n)
    r = d - 2.0 * (d @ n)[..., None] * n
    sn = screen.R_array[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = ((screen.t_array - x) @ sn) / (r @ sn)
    hit = x + r * np.where(mu > 0, mu, np.nan)[..., None]
    return camera_to_screen(screen, hit)


def intersect_plane(rays, point, normal) -> np.ndarray:
    """Points where rays from the camera centre meet a plane (NaN where parallel or behind)."""
    d = np.asarray(rays, dtype=np.float64)
    n = np.asarray(normal, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.dot(point, n) / (d @ n)
    lam = np.where(lam > 0, lam, np.nan)
    return d * lam[..., None]


# ----------------------------------------------------------------------------- normal field

@dataclasses.dataclass(frozen=True)
class NormalField:
    """Surface normals of one measuring field and the surface they were evaluated on.

    Attributes
    ----------
    normal : (H, W, 3) float64 array
        Unit normals, camera frame, toward the camera; NaN where invalid.
    position : (H, W, 3) float64 array
        Surface points, camera frame, mm.
    valid : (H, W) bool array
    slopes : (H, W, 2) float64 array
        ``dh/dx, dh/dy`` in the part frame (dimensionless).
    height : (H, W) float64 array
        Part-frame height, mm (zero at the prior's point).
    frame : PartFrame
    iterations : int
        Refinement iterations run (0: normals on the prior surface only).
    final_change_mm : float
        Largest height change of the last iteration, mm.
    block_px : int
        Pixels per refinement block (1: refined at full resolution).
    """

    normal: np.ndarray
    position: np.ndarray
    valid: np.ndarray
    slopes: np.ndarray
    height: np.ndarray
    frame: PartFrame
    iterations: int
    final_change_mm: float
    block_px: int = 1

    def arrays(self) -> dict:
        """The arrays ``defectkit normals --out`` writes."""
        return {"normal": self.normal, "position": self.position, "valid": self.valid,
                "slopes": self.slopes, "height": self.height}


def pixel_footprint_mm(normals: NormalField) -> float:
    """Median edge of a camera pixel's footprint on the part, mm (sqrt of its area).

    From the surface points: the area of the parallelogram spanned by the points'
    derivatives along image columns and rows, ``|P_u x P_v|``. NaN without valid pixels.
    """
    area = _footprint_areas(np.where(normals.valid[..., None], normals.position, np.nan))
    ok = np.isfinite(area)
    return float(np.sqrt(np.median(area[ok]))) if ok.any() else float("nan")


def _footprint_areas(P) -> np.ndarray:
    """``|P_u x P_v|`` per pixel of a grid of surface points (H, W, 3): the area, in the
    points' units squared, of the parallelogram a grid step spans on the surface."""
    du, dv = (np.stack(d, -1) for d in zip(*(grid_gradient(P[..., k]) for k in range(3))))
    return np.linalg.norm(np.cross(du, dv), axis=-1)


def slopes_from_normals(normals_part) -> np.ndarray:
    """Part-frame slopes ``(dh/dx, dh/dy) = (-n_x / n_z, -n_y / n_z)`` (seed eq. 4-5)."""
    n = np.asarray(normals_part, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.stack([-n[..., 0] / n[..., 2], -n[..., 1] / n[..., 2]], axis=-1)


def footprint_gradients(slopes, xy_part, mask) -> tuple[np.ndarray, np.ndarray]:
    """Height gradients along image columns and rows from part-frame slopes.

    The camera-to-part grid is not uniform (perspective, tilt, curvature), so the slopes
    ``dh/dx, dh/dy`` are carried onto the pixel grid through each pixel's true footprint:
    ``dh/du = h_x x_u + h_y y_u`` and ``dh/dv = h_x x_v + h_y y_v``, with the part
    coordinates' own derivatives along the grid. Integrating these with unit spacing gives
    the height at each pixel's surface point.
    """
    sl, xy, m = np.asarray(slopes), np.asarray(xy_part), np.asarray(mask)
    if sl.ndim == 3 and sl.shape[-1] == 2 and xy.shape[:2] == m.shape and xy.ndim == 3 and m.ndim == 2 \
            and sl.shape[:2] == m.shape and sl.dtype == xy.dtype == np.float64 and m.dtype == bool:
        # One compiled pass per plane (a window of the frame in the measure stage),
        # _footprint_gradients_numpy's values bit for bit.
        from . import _normal_kernels as nk

        H, W = m.shape
        x, y, gu, gv = np.empty((H, W)), np.empty((H, W)), np.empty((H, W)), np.empty((H, W))
        nk.masked_xy_planes(xy, m, x, y)
        nk.footprint_gradient_planes(sl, x, y, gu, gv)
        return gu, gv
    return _footprint_gradients_numpy(slopes, xy_part, mask)


def _footprint_gradients_numpy(slopes, xy_part, mask) -> tuple[np.ndarray, np.ndarray]:
    """:func:`footprint_gradients` as numpy passes (the formulation its kernel keeps)."""
    x = np.where(mask, xy_part[..., 0], np.nan)
    y = np.where(mask, xy_part[..., 1], np.nan)
    xu, xv = grid_gradient(x)
    yu, yv = grid_gradient(y)
    gu = slopes[..., 0] * xu + slopes[..., 1] * yu
    gv = slopes[..., 0] * xv + slopes[..., 1] * yv
    return gu, gv


def normals_from_decoded(capture: Capture, decoded, *, refine: bool = True, tol_mm: float = 1e-5,
                         max_iter: int = 30, method: str = "auto", coarse_block_mm: float | None = None) -> NormalField:
    """Normals, slopes, heights and surface points of a decoded capture.

    Parameters
    ----------
    capture : Capture
        For the camera, screen and prior.
    decoded : Decoded
        ``defectkit.decode(capture)``.
    refine : bool
        Iterate normals -> heights -> re-intersected sight rays (the non-linear problem,
        seed eq. 5 / 9) until the largest height change is below ``tol_mm``. Without it the
        normals are those of the prior surface.
    tol_mm : float
        Convergence tolerance on the height change, mm.
    max_iter : int
        Most refinement iterations.
    method : str
        Integrator for the refinement (``defectkit.reconstruct.integrate``); ``"auto"``
        takes DCT for a full rectangle and sparse least squares for masked fields.
    coarse_block_mm : float, optional
        Refine on blocks of pixels about this wide on the part (block means of the height
        gradients, integrated there and interpolated back bilinearly) instead of at full
        resolution. The refinement corrects the surface points for the part's smooth
        departure from the prior; a defect's µm-scale height moves the points, and so the
        normals, far below their noise. Bilinear interpolation over blocks of ``b`` mm
        misses a part of radius ``R`` by at most ``b**2 / (8 R)``: 0.1 µm for 0.5 mm blocks
        on R = 300 mm (``inspect`` uses that; measured in ``tests/test_refinement.py``).
        ``height`` is then the interpolated block height. Where a pixel is already
        that wide, the field is refined at full resolution.
    """
    cam, scr = capture.camera, capture.screen
    frame = part_frame(capture.prior, cam)
    valid = np.asarray(decoded.valid, dtype=bool)
    if not valid.any():
        raise InputError(capture.path or "capture", "decode", "no valid pixel: nothing to compute normals on")
    n_hat = frame.normal
    # DCT Poisson: exact on a full field, preconditioned CG on masked ones (fast when the
    # mask is most of the field); sparse LSQ is the fallback when CG does not converge.
    method = "dct" if method == "auto" else method
    if coarse_block_mm is None:
        factor = 1
    else:
        # The block size from every 8th pixel's point on the prior (what _block_factor reads).
        v8, u8 = np.mgrid[0:cam.height:8, 0:cam.width:8].astype(np.float64)
        pts8 = intersect_plane(sight_rays(cam, np.stack([u8, v8], -1)), frame.origin, n_hat)
        factor = _block_factor(pts8, valid[::8, ::8] & np.isfinite(pts8).all(axis=-1), coarse_block_mm,
                               subsampled=True)
    if refine and factor > 1 and max_iter >= 1 and _COMPILED_BLOCKS:
        return _refine_on_blocks(capture, decoded, frame, valid, factor, method, tol_mm, max_iter)
    rays = sight_rays(cam)
    screen_pts = screen_to_camera(scr, decoded.screen_xy)
    pts = intersect_plane(rays, frame.origin, n_hat)
    valid = valid & np.isfinite(pts).all(axis=-1)
    origin_uv = project_points(cam, frame.origin)
    d_dot_n = rays @ n_hat
    p_dot_n = float(np.dot(frame.origin, n_hat))

    height = np.where(valid, 0.0, np.nan)
    change = np.inf
    it = 0
    normal = reflection_normals(pts, screen_pts)
    if refine:
        for it in range(1, max_iter + 1):
            xy_part = frame.to_part(pts)[..., :2]
            slopes = slopes_from_normals(frame.vectors_to_part(normal))
            ok = valid & np.isfinite(slopes).all(axis=-1)
            gu, gv = footprint_gradients(slopes, xy_part, ok)
            if factor > 1:
                new_h = _integrate_coarse(gu, gv, ok, factor, method)
            else:
                new_h = integrate(gu, gv, ok, method=method, spacing=(1.0, 1.0))
            new_h = new_h - _height_at(new_h, origin_uv, ok)
            change = float(np.nanmax(np.abs(new_h - height)[ok]))
            height = new_h
            valid = ok
            lam = (height + p_dot_n) / d_dot_n
            pts = rays * lam[..., None]
            normal = reflection_normals(pts, screen_pts)
            if change < tol_mm:
                break
    else:
        change = 0.0
    part_pts = frame.to_part(pts)
    slopes = slopes_from_normals(frame.vectors_to_part(normal))
    normal = np.where(valid[..., None], normal, np.nan)
    pts = np.where(valid[..., None], pts, np.nan)
    slopes = np.where(valid[..., None], slopes, np.nan)
    height = np.where(valid, part_pts[..., 2], np.nan)
    return NormalField(normal=normal, position=pts, valid=valid, slopes=slopes, height=height, frame=frame,
                       iterations=it, final_change_mm=change, block_px=factor)


def _row_chunks(n, parts):
    """``parts`` contiguous ``(start, stop)`` ranges covering ``0:n``."""
    edges = np.linspace(0, n, parts + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def _run_chunks(fn, chunks):
    """``[fn(a, b) for a, b in chunks]``, in :data:`NORMAL_THREADS` threads (the kernels
    release the GIL)."""
    if NORMAL_THREADS > 1 and len(chunks) > 1:
        with ThreadPoolExecutor(max_workers=NORMAL_THREADS) as pool:
            return list(pool.map(lambda c: fn(*c), chunks))
    return [fn(*c) for c in chunks]


def _refine_on_blocks(capture, decoded, frame, valid, factor, method, tol_mm, max_iter) -> NormalField:
    """:func:`normals_from_decoded`'s refinement on blocks of ``factor`` px, with the
    per-pixel chain in compiled passes (:mod:`defectkit._normal_kernels`).

    The same iteration as the numpy loop there, step for step: surface points on the
    current heights, normals, slopes, footprint gradients summed per block
    (:func:`_integrate_coarse`'s block means), heights on the blocks, interpolated back
    bilinearly; only the full-size temporaries are gone.
    """
    from . import _normal_kernels as nk

    cam, scr = capture.camera, capture.screen
    H, W = valid.shape
    f = factor
    K = np.ascontiguousarray(cam.K_array, dtype=np.float64)
    use_rays = bool(np.any(cam.dist_array != 0))
    rays = np.ascontiguousarray(sight_rays(cam)) if use_rays else np.zeros((1, 1, 3))
    sxy = np.ascontiguousarray(decoded.screen_xy, dtype=np.float64)
    pitch = np.array(scr.pitch_mm, dtype=np.float64)
    SR, St = np.ascontiguousarray(scr.R_array, dtype=np.float64), np.asarray(scr.t_array, dtype=np.float64)
    R, o = np.ascontiguousarray(frame.R), np.asarray(frame.origin, dtype=np.float64)
    nh = np.ascontiguousarray(frame.normal)
    p_dot_n = float(np.dot(frame.origin, nh))
    origin_uv = project_points(cam, frame.origin)
    rows = _row_chunks(H, 2 * NORMAL_THREADS)
    hc, wc = -(-H // f), -(-W // f)
    brows = _row_chunks(hc, 2 * NORMAL_THREADS)
    xp, yp = np.empty((H, W)), np.empty((H, W))
    sl = np.empty((H, W, 2))
    ok = np.empty((H, W), dtype=bool)
    su, sv, cnt = np.empty((hc, wc)), np.empty((hc, wc)), np.empty((hc, wc))
    dummy3, dummy2, dummy1 = np.empty((1, 1, 3)), np.empty((1, 1, 2)), np.empty((1, 1))
    height = np.where(valid, 0.0, np.nan)
    valid_in = np.ascontiguousarray(valid)
    change, it, first = np.inf, 0, True
    sxy2, sl2 = sxy.reshape(H, 2 * W), sl.reshape(H, 2 * W)
    for it in range(1, max_iter + 1):
        if use_rays or not _VECTOR_PASSES:
            _run_chunks(lambda a, b: nk.surface_rows(a, b, K, rays, use_rays, sxy, pitch, SR, St, R, o, nh, p_dot_n,
                                                     height, first, valid_in, xp, yp, sl, ok, dummy3, dummy3,
                                                     dummy2, dummy1, False), rows)
        else:
            # The vectorizing form (2.4-2.9x faster, the same values); the first pass
            # reads the prior plane as height 0, which ``height`` is on ``valid``.
            _run_chunks(lambda a, b: nk.surface_iter_rows(a, b, K, sxy2, pitch, SR, St, R, o, nh, p_dot_n, height,
                                                          first, valid_in, xp, yp, sl2, ok), rows)
        first = False
        if _VECTOR_PASSES:
            _run_chunks(lambda a, b: nk.block_gradient_rows_vec(a, b, f, xp, yp, sl2, ok, su, sv, cnt), brows)
        else:
            _run_chunks(lambda a, b: nk.block_gradient_rows(a, b, f, xp, yp, sl, ok, su, sv, cnt), brows)
        hraw = _coarse_heights(su, sv, cnt, f, (H, W), method)
        if hraw is None:       # no block holds a valid gradient: the full-resolution solve
            gu, gv = footprint_gradients(sl, np.stack([xp, yp], -1), ok)
            hraw = integrate(gu, gv, ok, method=method, spacing=(1.0, 1.0))
        h0 = _height_at_window(hraw, origin_uv, ok)
        new_h = np.empty((H, W))
        worst = _run_chunks(lambda a, b: nk.offset_change_rows(a, b, hraw, h0, ok, height, new_h), rows)
        worst = max(worst)
        change = float(worst) if worst >= 0 else float("nan")
        height, valid_in = new_h, ok.copy()
        if change < tol_mm:
            break
    normal, pos = np.empty((H, W, 3)), np.empty((H, W, 3))
    slopes, zpart = np.empty((H, W, 2)), np.empty((H, W))
    if use_rays or not _VECTOR_PASSES:
        _run_chunks(lambda a, b: nk.surface_rows(a, b, K, rays, use_rays, sxy, pitch, SR, St, R, o, nh, p_dot_n,
                                                 height, False, valid_in, xp, yp, sl, ok, normal, pos, slopes,
                                                 zpart, True), rows)
    else:
        n3, p3, s2 = normal.reshape(H, 3 * W), pos.reshape(H, 3 * W), slopes.reshape(H, 2 * W)
        _run_chunks(lambda a, b: nk.surface_store_rows(a, b, K, sxy2, pitch, SR, St, R, o, nh, p_dot_n, height,
                                                       valid_in, n3, p3, s2, zpart), rows)
    return NormalField(normal=normal, position=pos, valid=valid_in, slopes=slopes, height=zpart, frame=frame,
                       iterations=it, final_change_mm=change, block_px=f)


def _coarse_heights(su, sv, cnt, f, shape, method):
    """Heights on blocks of ``f`` px from the per-block gradient sums and counts, brought
    back to the fine ``shape`` bilinearly, unmasked (the caller masks); None where no
    block holds a valid gradient.

    The one coarse solve of both refinement paths (:func:`_refine_on_blocks`'s compiled
    sums and :func:`_integrate_coarse`'s numpy ones): block means of the gradients times
    ``f`` (a spacing of ``f`` px) are integrated; blocks without a valid pixel continue
    the plane of their nearest valid block; block centre ``i`` sits at fine pixel
    ``f * i + (f - 1) / 2``.
    """
    H, W = shape
    hc, wc = su.shape
    with np.errstate(invalid="ignore", divide="ignore"):
        cu = su / cnt * f
        cv = sv / cnt * f
    cm = (cnt > 0) & np.isfinite(cu) & np.isfinite(cv)
    if not cm.any():
        return None
    hcoarse = integrate(np.where(cm, cu, np.nan), np.where(cm, cv, np.nan), cm,
                        method="dct" if method == "fc" else method, spacing=(1.0, 1.0))
    if not cm.all():
        # Cells without a valid pixel continue their nearest valid cell's plane (its height
        # and mean gradient): the fine pixels beside them interpolate toward it.
        _, (iy, ix) = ndimage.distance_transform_edt(~cm, return_indices=True)
        jy, jx = np.mgrid[0:hc, 0:wc]
        hcoarse = hcoarse[iy, ix] + cu[iy, ix] * (jx - ix) + cv[iy, ix] * (jy - iy)
    # One cell of linear extrapolation on every side: the outer half-blocks lie beyond the
    # outermost block centres, and a flat continuation there would cost slope x f / 2.
    hp = np.pad(hcoarse, 1, mode="reflect", reflect_type="odd")
    if f in (2, 4, 8, 16):
        # cv2.remap places its samples on a 1/32 px grid; the block fractions (2k + 1) / 2f
        # lie on it for these f, and then an upscale by f, cropped by one block, samples
        # the same points with the same weights: equal to rounding, a tenth of the time.
        up = cv2.resize(hp, (hp.shape[1] * f, hp.shape[0] * f), interpolation=cv2.INTER_LINEAR)
        return up[f:f + H, f:f + W]
    mx, my = _block_maps(H, W, f)
    return cv2.remap(hp, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


@functools.lru_cache(maxsize=4)
def _block_maps(H, W, f):
    """The fine pixels' positions in the padded block grid (cv2.remap maps), read-only."""
    xs = ((np.arange(W) - (f - 1) / 2.0) / f + 1).astype(np.float32)
    ys = ((np.arange(H) - (f - 1) / 2.0) / f + 1).astype(np.float32)
    mx, my = np.meshgrid(xs, ys)
    mx.flags.writeable = my.flags.writeable = False
    return mx, my


def _height_at_window(h, uv, mask) -> float:
    """:func:`_height_at` of ``where(mask, h, nan)`` from the 2 x 2 pixels the bilinear
    sample reads, without the full-size masked copy."""
    H, W = mask.shape
    if np.all(np.isfinite(uv)) and 0 <= uv[0] <= W - 1 and 0 <= uv[1] <= H - 1:
        u0 = int(np.clip(np.floor(uv[0]), 0, max(W - 2, 0)))
        v0 = int(np.clip(np.floor(uv[1]), 0, max(H - 2, 0)))
        win = np.where(mask[v0:v0 + 2, u0:u0 + 2], h[v0:v0 + 2, u0:u0 + 2], np.nan)
        val = bilinear(win, uv[0] - u0, uv[1] - v0)
        if np.isfinite(val):
            return float(val)
    return float(np.nanmean(np.where(mask, h, np.nan)))


def _block_factor(pts, valid, block_mm, subsampled=False) -> int:
    """Pixels per refinement block: ``block_mm`` over the median pixel footprint on the
    prior (sampled every 8th pixel: the footprint varies smoothly; ``subsampled``: the
    points and mask given are already every 8th pixel's)."""
    sub = np.where(valid[..., None], pts, np.nan)
    area = _footprint_areas(sub if subsampled else sub[::8, ::8])
    ok = np.isfinite(area) & (area > 0)
    if not ok.any():
        return 1
    footprint = np.sqrt(np.median(area[ok])) / 8.0
    return max(1, int(block_mm // footprint))


def _integrate_coarse(gu, gv, mask, factor, method):
    """Heights from per-pixel gradients on a grid ``factor`` times coarser, back at full size.

    The numpy path's block sums of the gradients (over each block's valid pixels) and
    counts, solved by :func:`_coarse_heights` as the compiled path's are; the
    full-resolution solve where no block holds a valid gradient. NaN outside ``mask``.
    """
    H, W = mask.shape
    f = factor
    hc, wc = -(-H // f), -(-W // f)
    pad = ((0, hc * f - H), (0, wc * f - W))

    def blocks(a):
        return np.pad(a, pad).reshape(hc, f, wc, f).sum(axis=(1, 3))

    h = _coarse_heights(blocks(np.where(mask, gu, 0.0)), blocks(np.where(mask, gv, 0.0)),
                        blocks(mask.astype(np.float64)), f, (H, W), method)
    if h is None:
        return integrate(gu, gv, mask, method=method, spacing=(1.0, 1.0))
    return np.where(mask, h.astype(np.float64), np.nan)


def _height_at(h, uv, mask) -> float:
    """Height at the prior's pixel (bilinear); the mean where that pixel is not measured."""
    if np.all(np.isfinite(uv)):
        val = bilinear(np.where(mask, h, np.nan), uv[0], uv[1])
        if np.isfinite(val):
            return float(val)
    return float(np.nanmean(np.where(mask, h, np.nan)))


# ----------------------------------------------------------------------------- two views

def normal_disparity(points, view1, view2) -> np.ndarray:
    """Normal disparity ``d(x) = ||n_m1(x) - n_m2(x)||`` of two captures at world points.

    Parameters
    ----------
    points : (..., 3) array
        Points in the common (part / world) frame, mm.
    view1, view2 : tuple (Capture, Decoded)
        Two captures of one part with ``pose`` blocks (``x_world = R @ x_cam + t``).

    Returns
    -------
    (...) array
        ``||n1 - n2||`` (seed §4.7, fig. 5); NaN where a view does not see the point.
    """
    pts = np.asarray(points, dtype=np.float64)
    normals = []
    for cap, dec in (view1, view2):
        if cap.meta.pose is None:
            raise InputError(cap.path or "capture", "pose", "two-view regularisation needs each capture's pose")
        R = np.array(cap.meta.pose.R, dtype=np.float64)
        t = np.array(cap.meta.pose.t, dtype=np.float64)
        local = (pts - t) @ R                       # world -> this camera
        n_cam = measured_normals(local, dec.screen_xy, cap.camera, cap.screen)
        normals.append(n_cam @ R.T)                 # back to the world frame
    return np.linalg.norm(normals[0] - normals[1], axis=-1)


def two_view_surface(view1, view2, pixels, depths) -> tuple[np.ndarray, np.ndarray]:
    """Surface points where two views' measured normals agree best (seed §4.7).

    For each pixel of view 1, candidate points along its sight ray at the given depths
    (camera-1 z, mm) are scored by the normal disparity; the minimum is refined by a
    parabola through its neighbours.

    Returns
    -------
    points : (N, 3) array
        World-frame surface points (NaN where no depth has both views).
    disparity : (N, D) array
        The disparity along each ray.
    """
    cap1, _ = view1
    rays = sight_rays(cap1.camera, np.asarray(pixels, dtype=np.float64))
    depths = np.asarray(depths, dtype=np.float64)
    cand = rays[:, None, :] * depths[None, :, None]
    R = np.array(cap1.meta.pose.R, dtype=np.float64)
    t = np.array(cap1.meta.pose.t, dtype=np.float64)
    world = cand @ R.T + t
    disp = normal_disparity(world, view1, view2)
    best = np.full(len(rays), np.nan)
    for i, d in enumerate(disp):
        if not np.isfinite(d).any():
            continue
        k = int(np.nanargmin(d))
        z = depths[k]
        q = d * d        # d is V-shaped at its zero; its square is a parabola there
        if 0 < k < len(depths) - 1 and np.isfinite(q[k - 1]) and np.isfinite(q[k + 1]):
            den = q[k - 1] - 2 * q[k] + q[k + 1]
            if den > 0:
                z = depths[k] + 0.5 * (q[k - 1] - q[k + 1]) / den * (depths[k + 1] - depths[k])
        best[i] = z
    pts = rays * best[:, None]
    return pts @ R.T + t, disp
