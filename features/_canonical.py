"""The canonical feature grid: camera fields resampled once to a fixed pixel size in mm.

Every feature family has a width somewhere that is counted in pixels (the tile, the LBP
radii, the GLCM distances, the AR neighbourhood and its energy window): counted in camera
pixels, the same part seen by a station at 0.05 mm per pixel and one at 0.4 mm per pixel
gives features of two different surfaces, and a model serves only the scale it was
trained at. Resampling the decoded fields once, at the start, onto a grid of
``FeatureSpec.grid_mm`` per pixel makes every pixel count a length on the part, at the
cost of one area-weighted pass over each field (issue 15, item 1: "resample once onto a
canonical mm grid").

The grid stays aligned with the camera's rows and columns and is scaled isotropically by
the field's median linear pixel density (the geometric mean of the footprint's two axes,
as the model's range is stated): the part-frame positions travel with the other fields,
so curvature and inclination, which read the true footprint Jacobian, keep their
physical values under perspective; only the tile and texture lattices follow the mean
footprint.

Downsampling (a camera finer than the grid) is an area average (``cv2.INTER_AREA``), the
pixel integration a coarser camera would have done; upsampling (a camera coarser than the
grid) is bilinear. Both are normalised convolutions under the validity mask, so invalid
pixels never leak into valid ones.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from defectkit._grid import jacobian_planes, px_per_mm

from ._utils import tile_index

__all__ = ["GridMap", "camera_density", "grid_map", "to_grid", "resample_weighted", "to_camera", "to_camera_window",
           "tile_layout"]


@dataclasses.dataclass(frozen=True)
class GridMap:
    """How the feature grid sits on the camera image.

    Attributes
    ----------
    camera_shape, grid_shape : (H, W)
    scale : (sy, sx) float
        Camera pixels per grid pixel along rows and columns (``camera / grid`` sizes: the
        factors ``cv2.resize`` applies). 1 on both axes is the identity.
    footprint_mm : float
        The camera's median pixel footprint on the part (mm, geometric mean of the axes).
    grid_mm : float or None
        The grid's pixel size (mm); None where the features run on the camera grid itself.
    """

    camera_shape: tuple
    grid_shape: tuple
    scale: tuple
    footprint_mm: float
    grid_mm: float | None

    @property
    def identity(self) -> bool:
        return tuple(self.camera_shape) == tuple(self.grid_shape)


def camera_density(xy, mask) -> float:
    """Median linear pixel density of the camera field, px per mm, from a sparse lattice.

    ``xy`` is the (H, W, 2) part-frame x, y or a pair of (H, W) planes (values outside
    ``mask`` are ignored).

    The footprint Jacobian on every ``step``-th pixel (``step`` keeping about 128 samples
    along the shorter side) gives the density of that lattice; times ``step`` it is the
    camera's. A smooth footprint (every station's) has the same median either way, at a
    sixty-fourth of the work of a megapixel.
    """
    H, W = mask.shape
    step = max(1, min(H, W) // 128)
    if isinstance(xy, tuple):            # the x and y planes: only the lattice is stacked
        sub = np.stack([xy[0][::step, ::step], xy[1][::step, ::step]], -1)
    else:
        sub = xy[::step, ::step]
    planes = jacobian_planes(sub, mask[::step, ::step])
    return px_per_mm(planes) * step


def grid_map(camera_shape, density_px_per_mm: float, grid_mm: float | None) -> GridMap:
    """The grid of ``grid_mm`` pixels over a camera field of the given density."""
    H, W = (int(s) for s in camera_shape)
    fp = 1.0 / density_px_per_mm if density_px_per_mm > 0 else float("nan")
    if grid_mm is None or not np.isfinite(fp):
        return GridMap((H, W), (H, W), (1.0, 1.0), fp, None if grid_mm is None else float(grid_mm))
    f = grid_mm / fp                       # camera px per grid px
    Hg, Wg = max(1, int(round(H / f))), max(1, int(round(W / f)))
    return GridMap((H, W), (Hg, Wg), (H / Hg, W / Wg), fp, float(grid_mm))


def to_grid(gm: GridMap, fields, mask, *, min_support: float = 0.5):
    """Resample camera fields onto the grid under a validity mask.

    Parameters
    ----------
    gm : GridMap
    fields : sequence of (H, W) float arrays
        Values outside ``mask`` are ignored (they may be NaN).
    mask : (H, W) bool
    min_support : float
        A grid pixel is valid where this share of its resampling weight falls on valid
        camera pixels.

    Returns
    -------
    list of (Hg, Wg) float64 arrays (NaN outside the grid mask), and the (Hg, Wg) bool grid
    mask. On an identity map the fields come back masked and unchanged.
    """
    mask = np.asarray(mask, bool)
    if gm.identity:
        return [np.where(mask, np.asarray(f, np.float64), np.nan) for f in fields], mask.copy()
    return resample_weighted(gm, [np.where(mask, np.asarray(f, np.float64), 0.0) for f in fields],
                             mask.astype(np.float64), min_support=min_support)


def resample_weighted(gm: GridMap, zeroed, weight, *, min_support: float = 0.5):
    """:func:`to_grid` of fields already zero outside their mask, with the mask as a
    float ``weight`` (1 on it, 0 off it): its resampling, on a map that is not the
    identity.

    What ``to_grid`` computes after its masking, for callers that prepared the
    zero-filled fields themselves (``feature_maps``' compiled pass). With ``weight`` None
    the fields come back resampled only (and None for the mask): multi-channel images
    whose weights are among their channels, divided by the caller.
    """
    Hg, Wg = gm.grid_shape
    down = gm.scale[0] * gm.scale[1] >= 1.0
    interp = cv2.INTER_AREA if down else cv2.INTER_LINEAR
    rs = lambda a: cv2.resize(a, (Wg, Hg), interpolation=interp)  # noqa: E731
    if weight is None:                     # the caller divides: the resampled fields alone
        return [rs(f) for f in zeroed], None
    w = rs(weight)
    gmask = w >= min_support
    out = []
    with np.errstate(invalid="ignore", divide="ignore"):
        for f in zeroed:
            s = rs(f)
            np.divide(s, w, out=s)
            s[~gmask] = np.nan
            out.append(s)
    return out, gmask


def to_camera(gm: GridMap, a) -> np.ndarray:
    """A grid map (NaN outside its mask) brought back to the camera pixels.

    Bilinear under the map's own finite mask: NaN where less than half the interpolation
    weight falls on finite grid pixels. The identity returns ``a`` itself.
    """
    a = np.asarray(a, np.float64)
    if gm.identity:
        return a
    H, W = gm.camera_shape
    ok = np.isfinite(a)
    rs = lambda b: cv2.resize(b, (W, H), interpolation=cv2.INTER_LINEAR)  # noqa: E731
    w = rs(ok.astype(np.float64))
    s = rs(np.where(ok, a, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        np.divide(s, w, out=s)
    s[w < 0.5] = np.nan
    return s


def to_camera_window(gm: GridMap, a, box) -> np.ndarray:
    """:func:`to_camera` of ``a`` on the camera pixels of ``box`` only (a (rows, columns)
    pair of slices): what a defect's measurement reads, at the cost of its window
    instead of the whole frame.

    The same bilinear weights as ``cv2.resize``'s (source coordinate ``(d + 0.5) *
    scale - 0.5``, clamped at the border), under the same finite mask and half-weight
    rule, from the grid pixels the window's samples read.
    """
    a = np.asarray(a, np.float64)
    if gm.identity:
        return a[box]
    H, W = gm.camera_shape
    Hg, Wg = a.shape
    rows = np.arange(*box[0].indices(H))
    cols = np.arange(*box[1].indices(W))

    def taps(d, n_src, n_dst):
        x = (d + 0.5) * (n_src / n_dst) - 0.5
        i0 = np.floor(x).astype(np.int64)
        t = x - i0
        lo, hi = np.clip(i0, 0, n_src - 1), np.clip(i0 + 1, 0, n_src - 1)
        t = np.where(i0 < 0, 0.0, np.where(i0 >= n_src - 1, 0.0, t))
        return lo, hi, t

    r0, r1, tr = taps(rows, Hg, H)
    c0, c1, tc = taps(cols, Wg, W)
    ok = np.isfinite(a)
    v = np.where(ok, a, 0.0)
    w = ok.astype(np.float64)

    def interp(f):
        top = f[r0][:, c0] * (1 - tc) + f[r0][:, c1] * tc
        bot = f[r1][:, c0] * (1 - tc) + f[r1][:, c1] * tc
        return top * (1 - tr)[:, None] + bot * tr[:, None]

    ww, s = interp(w), interp(v)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = s / ww
    s[ww < 0.5] = np.nan
    return s


def tile_layout(gm: GridMap, tile: int):
    """Tiles of ``tile`` grid pixels, in grid and in camera pixels.

    The grid's tiles follow ``features._utils.tile_index`` (the ragged remainder joins the
    last row and column); their edges are carried to the camera by the grid's scale and
    rounded, so the camera tiles also partition the frame.

    Returns
    -------
    grid_index : (Hg, Wg) int
    camera_index : (H, W) int
    grid : (ny, nx)
    camera_boxes : (ny * nx, 4) int, ``(u0, v0, u1, v1)`` camera pixel bounds.
    """
    gidx, grid, gboxes = tile_index(gm.grid_shape, tile)
    if gm.identity:
        return gidx, gidx, grid, gboxes
    ny, nx = grid
    H, W = gm.camera_shape
    sy, sx = gm.scale
    ev = np.append(np.round(np.arange(ny) * tile * sy).astype(int), H)
    eu = np.append(np.round(np.arange(nx) * tile * sx).astype(int), W)
    ti = np.searchsorted(ev[1:-1], np.arange(H), side="right")
    tj = np.searchsorted(eu[1:-1], np.arange(W), side="right")
    cidx = ti[:, None] * nx + tj[None, :]
    jj, ii = np.meshgrid(np.arange(nx), np.arange(ny))
    boxes = np.stack([eu[jj.ravel()], ev[ii.ravel()], eu[jj.ravel() + 1], ev[ii.ravel() + 1]], 1)
    return gidx, cidx, grid, boxes
