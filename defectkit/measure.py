"""Measuring defect regions: where, how large and how deep (the verdict's defect fields).

Tiles whose score exceeds the model's threshold are joined into connected regions and
refined to pixels by the curvature map (:func:`defect_regions`); undecodable pockets inside
the part (light scattered by a scratch or pore) are regions too (:func:`scatter_regions`):
evidence, not gaps. Those regions only say where to look. What is reported is measured
from each defect's height profile (:func:`defect_profile`, :func:`measure_regions`): a
local reconstruction (seed eq. 7) in a window sized to the defect in mm, less a quadratic
nominal surface fitted on a ring outside it, gives

- ``depth_um``: the profile's extreme, µm (positive below the nominal surface);
- ``area_mm2``: the footprint on the part (mm², each pixel's true footprint) of the
  defect's extent, the connected pixels where its height exceeds
  :data:`PROFILE_FRACTION` (10 %) of its peak: the area a customer reads off a height
  map, independent of the depth and of the classifier's threshold (for a Gaussian dent of
  sigma s, ``2 pi s^2 ln 10``);
- ``length_mm``, ``width_mm``: the extent along and across its principal axis (mm);
- ``centroid_px``, ``centroid_mm``: the extent's centre, weighted by ``|height|``.

Regions whose extents come within :data:`MERGE_GAP_MM` of each other are one physical
defect and one record. Where no profile stands out of the texture (a black pocket on a
flat part, a groove narrower than a pixel) the region's own pixels and footprint stand.
The curvature contrast compares the region with the zone's good texture.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from ._grid import jacobian_planes, pixel_area_mm2
from ._integrate import integrate
from .features._canonical import to_camera_window
from .geometry import footprint_gradients

__all__ = ["pixel_area_map", "Footprints", "defect_regions", "scatter_regions", "measure_regions", "defect_profile",
           "local_depth_um", "curvature_contrast", "region_curvature_contrast", "DARK_CLASSES", "MIN_SCATTER_PX",
           "PROFILE_FRACTION", "MARGIN_MM", "MERGE_GAP_MM"]

#: Classes whose depth is the deepest point (dents and what scatters like them).
DARK_CLASSES = frozenset({"dent", "crater", "pore", "scratch", "scatter"})

#: Least size of an undecodable pocket inside the part that counts as a defect: single
#: pixels fail to decode for noise alone.
MIN_SCATTER_PX = 4


def _part_xy(frame, points) -> np.ndarray:
    """Part-frame x, y (..., 2) of camera-frame points: ``frame.to_part(points)[..., :2]``.

    For a :class:`~defectkit.geometry.PartFrame` as two sums of products on the
    coordinate planes, equal to the matrix product's to rounding and some three times
    faster on a window (numpy's matmul with a 3 x 3 operand runs a slow generic loop);
    the window's points are read several times per defect.
    """
    R, o = getattr(frame, "R", None), getattr(frame, "origin", None)
    if R is None or o is None:
        return frame.to_part(points)[..., :2]
    points = np.asarray(points)
    if points.ndim == 3 and points.shape[-1] == 3 and points.dtype == np.float64:
        # A window of the frame's points: one compiled read of it, the same sums of
        # products term for term (_part_xy_numpy's values bit for bit).
        from ._normal_kernels import part_xy_points

        out = np.empty(points.shape[:-1] + (2,))
        part_xy_points(points, np.asarray(o, np.float64), np.asarray(R, np.float64), out)
        return out
    return _part_xy_numpy(R, o, points)


def _part_xy_numpy(R, o, points) -> np.ndarray:
    """:func:`_part_xy`'s numpy passes (the formulation the compiled window kernel keeps)."""
    q = np.asarray(points, np.float64) - o
    q0, q1, q2 = q[..., 0], q[..., 1], q[..., 2]
    out = np.empty(q.shape[:-1] + (2,))
    out[..., 0] = q0 * R[0, 0] + q1 * R[1, 0] + q2 * R[2, 0]
    out[..., 1] = q0 * R[0, 1] + q1 * R[1, 1] + q2 * R[2, 1]
    return out


def _pixel_area(xy, valid) -> np.ndarray:
    """``pixel_area_mm2(jacobian_planes(xy, valid))``: each pixel's footprint (mm²) from
    its part-frame x, y (h, w, 2) and validity, in two compiled passes (the masked planes,
    then the grid derivatives and the inverse Jacobian's determinant per pixel), the
    numpy passes' values bit for bit (:func:`_pixel_area_numpy`, the tests compare)."""
    xy, valid = np.asarray(xy), np.asarray(valid)
    if not (xy.ndim == 3 and xy.shape[-1] == 2 and xy.dtype == np.float64 and valid.shape == xy.shape[:2]
            and valid.dtype == bool):
        return _pixel_area_numpy(xy, valid)
    from ._normal_kernels import masked_xy_planes, pixel_area_planes

    H, W = valid.shape
    x, y, out = np.empty((H, W)), np.empty((H, W)), np.empty((H, W))
    masked_xy_planes(xy, valid, x, y)
    pixel_area_planes(x, y, out)
    return out


def _pixel_area_numpy(xy, valid) -> np.ndarray:
    """:func:`_pixel_area`'s numpy formulation."""
    return pixel_area_mm2(jacobian_planes(xy, valid))


def pixel_area_map(normals) -> np.ndarray:
    """Each valid pixel's footprint on the part, mm² (NaN where invalid)."""
    xy = _part_xy(normals.frame, normals.position)
    return _pixel_area(xy, np.asarray(normals.valid, bool))


class Footprints:
    """Each pixel's footprint on the part (mm², NaN where invalid), :func:`pixel_area_map`'s
    values computed on demand for the windows a measurement reads.

    Indexing with a box (a pair of slices), a bool mask of the frame or a pair of pixel
    index arrays gives the same values as indexing the whole map: a footprint is a
    3-point difference of the pixels' part-frame positions, so a window grown by one
    pixel holds every neighbour its pixels read. A capture with one defect then costs
    that defect's window, not a megapixel; :meth:`whole` is the whole map (zone rules).
    """

    def __init__(self, normals):
        self.normals = normals
        self.shape = tuple(np.shape(normals.valid))
        self._whole = None

    def whole(self) -> np.ndarray:
        if self._whole is None:
            self._whole = pixel_area_map(self.normals)
        return self._whole

    def window(self, box) -> np.ndarray:
        """The footprints of the pixels of ``box`` (a (rows, columns) pair of slices)."""
        if self._whole is not None:
            return self._whole[box]
        H, W = self.shape
        v0, v1, _ = box[0].indices(H)
        u0, u1, _ = box[1].indices(W)
        g0, g1, h0, h1 = max(0, v0 - 1), min(H, v1 + 1), max(0, u0 - 1), min(W, u1 + 1)
        grown = (slice(g0, g1), slice(h0, h1))
        xy = _part_xy(self.normals.frame, self.normals.position[grown])
        a = _pixel_area(xy, np.asarray(self.normals.valid[grown], bool))
        return a[v0 - g0:v1 - g0, u0 - h0:u1 - h0]

    def median(self) -> float | None:
        """The field's median footprint, mm², from a lattice of about 128 pixels along the
        shorter side (the footprint varies smoothly; as ``features._canonical.camera_density``)."""
        if self._whole is not None:
            return float(np.nanmedian(self._whole)) if np.isfinite(self._whole).any() else None
        H, W = self.shape
        step = max(1, min(H, W) // 128)
        sub = (slice(None, None, step), slice(None, None, step))
        xy = _part_xy(self.normals.frame, self.normals.position[sub])
        a = _pixel_area(xy, np.asarray(self.normals.valid[sub], bool)) / (step * step)
        return float(np.nanmedian(a)) if np.isfinite(a).any() else None

    def __getitem__(self, key):
        if isinstance(key, np.ndarray) and key.dtype == bool:
            box = _bbox(key)
            return np.zeros(0) if box is None else self.window(box)[key[box]]
        if isinstance(key, tuple) and all(isinstance(k, slice) for k in key):
            return self.window(key)
        vv, uu = (np.asarray(k) for k in key)
        if vv.size == 0:
            return np.zeros(0)
        v0, u0 = int(vv.min()), int(uu.min())
        return self.window((slice(v0, int(vv.max()) + 1), slice(u0, int(uu.max()) + 1)))[vv - v0, uu - u0]


def _median_footprint(area_map) -> float | None:
    """The median footprint (mm²) of a :class:`Footprints` or an (H, W) map; None where
    nothing is finite."""
    if isinstance(area_map, Footprints):
        return area_map.median()
    return float(np.nanmedian(area_map)) if np.isfinite(area_map).any() else None


def _bbox(mask):
    """The (row, column) slices of the smallest box holding every True of ``mask``
    (None for an empty mask), from its row and column projections: a fraction of
    ``np.nonzero`` on a whole frame."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    v0, v1 = int(rows[0]), int(rows[-1]) + 1
    cols = np.flatnonzero(mask[v0:v1].any(axis=0))
    return slice(v0, v1), slice(int(cols[0]), int(cols[-1]) + 1)


def _box_xy(normals, box):
    """Part-frame x, y (mm) of the pixels of ``box`` only: a pointwise transform, the
    whole frame's values on the box."""
    return _part_xy(normals.frame, normals.position[box])


def _nonzero(mask):
    """``np.nonzero`` of an (H, W) mask, read on its :func:`_bbox` only: a region is a few
    thousand pixels of a megapixel frame."""
    box = _bbox(mask)
    if box is None:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    vv, uu = np.nonzero(mask[box])
    return vv + box[0].start, uu + box[1].start


def _region_record(core, box, weight, area_map, valid, xy, score, cls, tiles):
    """The record of one region: ``core`` the (H, W) mask, ``box`` slices holding it,
    ``weight``, ``area_map`` and ``xy`` the box's weights, footprints and part-frame
    x, y (box-sized: :func:`_box_xy`).

    Everything is taken on the box: its pixels in row-major order are the frame's, so
    every sum adds the same values in the same order as over the whole frame.
    """
    c = core[box]
    vv, uu = np.nonzero(c)
    vv, uu = vv + box[0].start, uu + box[1].start
    ww = weight[c]
    if not np.sum(ww) > 0:
        ww = np.ones(vv.size)
    cu, cv = float(np.sum(uu * ww) / np.sum(ww)), float(np.sum(vv * ww) / np.sum(ww))
    a = area_map[c]
    area = float(np.nansum(a)) if np.isfinite(a).any() else float("nan")
    ok = c & valid[box]
    centroid_mm = None
    if ok.any():
        w = weight[ok] if np.sum(weight[ok]) > 0 else np.ones(int(ok.sum()))
        xyb = xy[ok]
        centroid_mm = [float(np.sum(xyb[:, k] * w) / np.sum(w)) for k in range(2)]
    return {"region": core, "tiles": tiles, "centroid_px": [cu, cv], "centroid_mm": centroid_mm,
            "bbox_px": [int(uu.min()), int(vv.min()), int(uu.max()) + 1, int(vv.max()) + 1],
            "area_px": int(vv.size), "area_mm2": area if np.isfinite(area) else None,
            "score": float(score), "class": cls}


def defect_regions(threshold, tiles, tile_score, tile_class, fmaps, normals, area_map) -> list[dict]:
    """Connected regions of tiles above threshold, refined to pixels by the curvature map.

    Parameters
    ----------
    threshold : float
        The model's tile threshold.
    tiles : TileFeatures
        For the tile grid, boxes and per-pixel tile index.
    tile_score, tile_class : (n_tiles,) arrays
        Score (``-inf`` where a tile was not judged) and class of each tile.
    fmaps : FeatureMaps
    normals : NormalField
    area_map : (H, W) array or Footprints
        :func:`pixel_area_map`, mm², or its on-demand windows (:class:`Footprints`).
    """
    ny, nx = tiles.grid
    above = (tile_score > threshold).reshape(ny, nx)
    lab, n = ndimage.label(above, structure=np.ones((3, 3), bool))
    key = next((k for k in fmaps.maps if k.startswith("curv_s")), next(iter(fmaps.maps)))
    valid = np.asarray(normals.valid, bool)
    boxes = np.asarray(tiles.boxes)
    out = []
    # Each region is worked on the pixel box of its tiles' box (tile boxes tile the
    # frame, ragged border included), not on the whole frame: the same pixels, and
    # every per-region pass costs its box instead of a megapixel; the feature grid's map
    # and the part-frame positions are brought to that box alone.
    for k, (ts, us) in enumerate(ndimage.find_objects(lab), start=1):
        in_region = np.flatnonzero(lab.ravel() == k)
        t0, t1 = ts.start * nx + us.start, (ts.stop - 1) * nx + us.stop - 1
        box = (slice(int(boxes[t0, 1]), int(boxes[t1, 3])), slice(int(boxes[t0, 0]), int(boxes[t1, 2])))
        region = np.isin(tiles.index[box], in_region) & valid[box]
        if not region.any():
            continue
        zb = fmaps.maps[key][box] if fmaps.grid is None else to_camera_window(fmaps.grid, fmaps.maps[key], box)
        az = np.where(region, np.abs(np.nan_to_num(zb)), 0.0)
        core_b = region & (az > 3.0)
        if not core_b.any():
            core_b = region & (az >= np.max(az) * 0.5)
        best = in_region[np.argmax(tile_score[in_region])]
        core = np.zeros(valid.shape, bool)
        core[box] = core_b
        out.append(_region_record(core, box, az * core_b, area_map[box], valid, _box_xy(normals, box),
                                  tile_score[in_region].max(), str(tile_class[best]), in_region))
    return out


def scatter_regions(part, normals, area_map, *, min_px: int = MIN_SCATTER_PX) -> list[dict]:
    """Undecodable pockets inside the part, as regions of class ``scatter``.

    A scratch or pore scatters the light it should mirror, so its pixels do not decode;
    their area comes from the footprint of the decoded pixels around them.
    """
    holes = part & ~normals.valid
    lab, n = ndimage.label(holes)
    if n == 0:
        return []
    # Undecoded pixels have no surface point: give them the median footprint nearby (a
    # 9 px median filter, evaluated only on each pocket's box grown by its half width:
    # the same values as filtering the whole field, at a fraction of its cost).
    fill_mm2 = None
    H, W = part.shape
    half = 9 // 2
    valid = np.asarray(normals.valid, bool)
    out = []
    for k, sl in enumerate(ndimage.find_objects(lab), start=1):
        pocket = lab[sl] == k
        if np.count_nonzero(pocket) < min_px:
            continue
        if fill_mm2 is None:
            fill_mm2 = _median_footprint(area_map)
            fill_mm2 = np.nan if fill_mm2 is None else fill_mm2
        v0, v1 = max(0, sl[0].start - half), min(H, sl[0].stop + half)
        u0, u1 = max(0, sl[1].start - half), min(W, sl[1].stop + half)
        med = ndimage.median_filter(np.nan_to_num(area_map[v0:v1, u0:u1], nan=fill_mm2), size=9)
        fill = med[sl[0].start - v0:sl[0].stop - v0, sl[1].start - u0:sl[1].stop - u0]
        core = np.zeros(part.shape, bool)
        core[sl] = pocket
        out.append(_region_record(core, sl, pocket.astype(np.float64), fill, valid, _box_xy(normals, sl), np.inf,
                                  "scatter", np.array([])))
    return out


_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def _dilate(mask, iterations: int):
    """``scipy.ndimage.binary_dilation(mask, iterations=n)`` (the 4-neighbour cross, nothing
    outside the window), as cv2.dilate: the same mask, without scipy's pass per iteration
    in Python-level generality."""
    return cv2.dilate(np.ascontiguousarray(mask).view(np.uint8), _CROSS, iterations=iterations,
                      borderType=cv2.BORDER_CONSTANT, borderValue=0).view(bool)


#: A defect's extent is where its height departs from the nominal surface by more than
#: this share of its peak (a customer's "10 % of peak" contour; the capture format's
#: ``defect_mask`` uses the same rule, synth/defects.py).
PROFILE_FRACTION = 0.1

#: Least distance (mm) from a defect's extent to the ring where the nominal surface is
#: fitted, and least width (mm) of that ring: a quadratic fitted too close to the defect
#: takes up its flanks and makes it shallower (the 40-62 % of issue 15).
MARGIN_MM = 1.0

#: Regions closer than this (mm, edge to edge, between their measured extents) are one
#: physical defect: a scratch cut into tiles and its undecodable pockets, say.
MERGE_GAP_MM = 1.0

#: A height profile counts as measured when its peak exceeds this many times the robust
#: spread (µm) of the heights on the nominal ring: below it the "extent" is texture.
MIN_PROFILE_SNR = 4.0

#: The extent's height level is at least this many times the ring's robust spread.
TEXTURE_LEVEL = 2.0

#: A dark defect whose extent is at least this many times longer than wide (and 3 mm
#: long) is a scratch, whatever the tiles' classes said about its pieces.
SCRATCH_ASPECT = 5.0


def _window(shape, mask, grow):
    vv, uu = _nonzero(mask)
    H, W = shape
    v0, v1 = max(0, vv.min() - grow), min(H, vv.max() + grow + 1)
    u0, u1 = max(0, uu.min() - grow), min(W, uu.max() + grow + 1)
    return (slice(v0, v1), slice(u0, u1))


def _half_width_px(mask) -> float:
    """Half the narrow extent of a mask, px: ``2 sqrt`` of its least principal variance
    (a disc's radius, about half a strip's width)."""
    vv, uu = _nonzero(mask)
    if vv.size < 3:
        return 0.5
    c = np.cov(np.stack([uu, vv]).astype(np.float64))
    return max(0.5, 2.0 * float(np.sqrt(max(np.linalg.eigvalsh(c)[0], 0.0))))


def _axes_mm(xy, w):
    """Length and width (mm) of a set of part-frame points: their extent along and across
    the principal axis (plus one pixel pitch, the points being pixel centres)."""
    c = np.average(xy, axis=0, weights=w)
    d = xy - c
    cov = (d * w[:, None]).T @ d / np.sum(w)
    _, evecs = np.linalg.eigh(cov)
    a, b = d @ evecs[:, 1], d @ evecs[:, 0]
    return float(np.ptp(a)), float(np.ptp(b))


def _quadratic_design(x, y):
    """The columns ``1, x, y, x², xy, y²`` of the nominal quadratic, (n, 6)."""
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], -1)


def _quadratic(coef, x, y):
    """The quadratic ``coef`` (:func:`_quadratic_design`'s order) at ``x``, ``y``."""
    c0, c1, c2, c3, c4, c5 = (float(c) for c in coef)
    return c0 + x * (c1 + c3 * x + c4 * y) + y * (c2 + c5 * y)


def _quadratic_fit(x, y, h):
    """Least-squares coefficients of :func:`_quadratic_design` for heights ``h`` at
    centred ring points ``x``, ``y`` (1-D).

    From the 6 x 6 normal equations of the unit-norm columns rather than an SVD of the
    (n, 6) design: the ring of a 3 mm dent at 0.06 mm per pixel holds some 50 000 points
    and ``np.linalg.lstsq`` on them cost about 20 ms per refit, five refits a defect. The
    columns are centred and scaled, so the Gram matrix's condition number (the design's
    squared) stays near 1e3 for a ring a few mm across, and the solution matches
    ``lstsq``'s to rounding (``tests/test_measure_windows.py``); ``lstsq`` of the small
    system keeps its minimum-norm answer where the ring is degenerate (collinear points).
    """
    A = _quadratic_design(np.asarray(x, np.float64), np.asarray(y, np.float64))
    norm = np.sqrt(np.einsum("ij,ij->j", A, A))
    norm[norm == 0] = 1.0
    A /= norm
    G = A.T @ A
    b = A.T @ np.asarray(h, np.float64)
    coef, *_ = np.linalg.lstsq(G, b, rcond=None)
    return coef / norm


def _fill_holes(mask):
    """``ndimage.binary_fill_holes(mask)``, exactly: the background's 4-connected
    components that do not touch the window's border are holes.

    One labelling instead of ``binary_fill_holes``' dilation of the border inward until
    it stops, which costs a pass over the window per pixel of its depth (tens of passes
    on a dent's window).
    """
    lab, n = ndimage.label(~mask)
    if n == 0:
        return mask.copy()
    edge = np.zeros(n + 1, bool)
    for side in (lab[0], lab[-1], lab[:, 0], lab[:, -1]):
        edge[side] = True
    edge[0] = True                     # label 0: the mask itself
    return ~edge[lab] | mask


def defect_profile(normals, region, cls: str = "", area_map=None, *, fraction: float = PROFILE_FRACTION,
                   margin_mm: float = MARGIN_MM, margin_px: int = 6, max_iter: int = 6) -> dict | None:
    """A defect's height profile from a local reconstruction: its depth, extent and area.

    The slopes in a window around the defect are integrated with their true footprint
    (seed eq. 7); a quadratic fitted on a ring around the defect, outside it, is the
    nominal surface, and the difference is the defect's height profile ``d``. The defect's
    extent is the connected set of pixels around its extreme where ``|d|`` exceeds
    ``fraction`` of the peak (or :data:`TEXTURE_LEVEL` times the ring's spread, where that
    is higher: below it the contour follows the texture), pieces up to two pixels apart
    joined and holes (undecodable pockets) included. The window is sized to
    that extent, not to the region that seeded it: the ring lies at least half the
    extent's half width (and ``margin_mm``) outside it, which for a Gaussian of sigma s
    is beyond 3.2 s, where the dent is under 1 % of its depth, and the estimate is
    repeated until the extent stops changing.

    Parameters
    ----------
    normals : NormalField
    region : (H, W) bool array
        The pixels that seeded the defect (its curvature core, or an undecodable pocket).
    cls : str
        Its class; used only to choose the sign where pit and peak are equally strong.
    area_map : (H, W) array or Footprints, optional
        :func:`pixel_area_map`, mm² (or :class:`Footprints`); computed from the window's
        surface points when None.
    fraction : float
        The extent's height level, a share of the peak (0.1: the customer's 10 % contour).
    margin_mm, margin_px : float, int
        Least distance from the extent to the ring, and least ring width: mm on the part,
        and px (whichever is more).
    max_iter : int
        Most re-sizings of the window.

    Returns
    -------
    dict or None
        None when fewer than 20 pixels could be integrated. Otherwise ``depth_um`` (µm,
        positive below the nominal surface: dents, scratches; negative for bumps),
        ``noise_um`` (robust spread of ``d`` on the ring, µm), ``measured`` (the peak is at
        least :data:`MIN_PROFILE_SNR` times ``noise_um``: the extent is the defect's, not
        the texture's), ``mask`` ((H, W) bool, the extent), ``area_mm2`` (the extent's
        footprint on the part, mm², undecodable pixels given the median footprint around
        them), ``length_mm`` and ``width_mm`` (the extent along and across its principal
        axis, mm), ``centroid_px`` and ``centroid_mm`` (weighted by ``|d|``).
    """
    region = np.asarray(region, bool)
    if not region.any():
        return None
    H, W = region.shape
    extent = region
    last = None
    # mm -> px by the pixel pitch on the part around the seed.
    box = _window(region.shape, region, max(margin_px, int(2 * _half_width_px(region))))
    xy0 = _part_xy(normals.frame, normals.position[box])
    am = _pixel_area(xy0, np.asarray(normals.valid[box], bool))
    pitch = float(np.sqrt(np.nanmedian(am))) if np.isfinite(am).any() else 1.0
    m = max(margin_px / 2.0, margin_mm / pitch)
    for it in range(max_iter):
        r = _half_width_px(extent)
        gap = max(m, 0.6 * r)                     # extent -> ring
        ring_w = max(2.0 * m, 1.0 * r)            # the ring's own width
        win = _window(region.shape, extent | region, int(np.ceil(gap + ring_w)) + 1)
        valid = normals.valid[win]
        xy = _part_xy(normals.frame, normals.position[win])
        gu, gv = footprint_gradients(normals.slopes[win], xy, valid)
        ok = valid & np.isfinite(gu) & np.isfinite(gv)
        if ok.sum() < 20:
            return None
        # A window with every pixel valid is a full rectangle: the DCT solves its discrete
        # Poisson problem exactly and directly; with holes (a scratch's undecodable
        # pockets) the same least squares by CG, the DCT its preconditioner, at a fraction
        # of the sparse solver's time on the windows a long scratch needs.
        h = integrate(gu, gv, ok, method="dct")
        seen = (extent | region)[win]
        dist = ndimage.distance_transform_edt(~seen)
        ring = ok & (dist > gap)
        if ring.sum() < 12:
            ring = ok & (dist > 2)
        if ring.sum() < 6:
            return None
        X, Y = xy[..., 0], xy[..., 1]
        xc, yc = np.nanmean(X[ring]), np.nanmean(Y[ring])
        Xc, Yc = np.nan_to_num(X - xc), np.nan_to_num(Y - yc)
        # The nominal surface: a quadratic on the ring, refitted without the ring's
        # outliers (a neighbouring defect, a pocket's rim) so that they do not tilt it.
        fit = ring
        for _ in range(3):
            coef = _quadratic_fit(Xc[fit], Yc[fit], h[fit])
            d = np.where(ok, h - _quadratic(coef, Xc, Yc), np.nan)
            res = d[ring]
            noise = 1.4826 * float(np.median(np.abs(res - np.median(res))))
            keep = ring & (np.abs(np.nan_to_num(d)) <= 3.0 * noise + 1e-12)
            if keep.sum() < 12 or keep.sum() == fit.sum():
                break
            fit = keep
        # The extreme: first near the seed, then inside the current extent.
        look = ok & (ndimage.binary_dilation(region[win], iterations=2) if it == 0 else extent[win])
        if not look.any():
            look = ok & (dist <= 2)
        if not look.any():
            return None
        lo, hi = float(np.nanmin(d[look])), float(np.nanmax(d[look]))
        if abs(lo) > abs(hi) or (abs(lo) == abs(hi) and cls in DARK_CLASSES):
            sign, peak = -1.0, lo
        else:
            sign, peak = 1.0, hi
        where = np.flatnonzero((d == peak).ravel() & look.ravel())[0]
        pv, pu = np.unravel_index(where, d.shape)
        # Where the fraction's contour sinks into the good texture, the extent is taken at
        # the texture's level instead: below it the contour follows the texture, not the
        # defect (a shallow scratch's runs off along the orange peel).
        level = max(fraction * abs(peak), TEXTURE_LEVEL * noise)
        above = ok & (sign * d > level)
        # Pieces of the extent a pixel or two apart are one: a groove about a pixel wide
        # is sampled into beads along its line.
        lab, _ = ndimage.label(ndimage.binary_dilation(above, structure=np.ones((3, 3), bool)),
                               structure=np.ones((3, 3), bool))
        comp = _fill_holes(above & (lab == lab[pv, pu]))
        new = np.zeros(region.shape, bool)
        new[win] = comp
        result = (win, d, new, peak, noise, sign, xy, lo)
        # The extent may run off the window only where the window is the field's edge.
        cut = (comp[0].any() and win[0].start > 0) or (comp[-1].any() and win[0].stop < H) or \
            (comp[:, 0].any() and win[1].start > 0) or (comp[:, -1].any() and win[1].stop < W)
        stable = last is not None and abs(int(new.sum()) - int(last.sum())) <= 0.03 * max(int(last.sum()), 1)
        last = extent = new
        if (stable and not cut) or not abs(peak) > MIN_PROFILE_SNR * noise:
            break                     # converged, or nothing but texture to follow
    win, d, mask, peak, noise, sign, xy, lo = result
    measured = bool(abs(peak) > MIN_PROFILE_SNR * noise)
    if not measured and cls in DARK_CLASSES:
        peak = lo                     # no profile: a dark class's depth, as its deepest point
    # Footprints: undecodable pixels inside the extent take the window's median footprint.
    if area_map is None:
        fa = _pixel_area(xy, np.asarray(normals.valid[win], bool))
    else:
        fa = area_map[win]
    fa = np.where(np.isfinite(fa), fa, np.nanmedian(fa) if np.isfinite(fa).any() else np.nan)
    mw = mask[win]
    area = float(np.sum(fa[mw]))
    wgt = np.abs(np.nan_to_num(d))
    vv, uu = np.nonzero(mw)
    ww = wgt[vv, uu]
    ww = ww if np.sum(ww) > 0 else np.ones(vv.size)
    cpx = None
    if vv.size:                       # empty where the peak is below the texture's level
        cpx = [float(np.sum((uu + win[1].start) * ww) / np.sum(ww)),
               float(np.sum((vv + win[0].start) * ww) / np.sum(ww))]
    fin = np.isfinite(xy[vv, uu]).all(-1)
    length = width = None
    cmm = None
    if fin.sum() >= 1:
        pts, pw = xy[vv, uu][fin], ww[fin]
        pw = pw if np.sum(pw) > 0 else np.ones(pw.size)
        cmm = [float(np.sum(pts[:, k] * pw) / np.sum(pw)) for k in range(2)]
        if fin.sum() >= 3:
            length, width = _axes_mm(pts, np.ones(pts.shape[0]))
            p = float(np.sqrt(np.nanmedian(fa)))
            length, width = length + p, width + p
            # The extent is a measured set of pixels: its area fixes the mean width better
            # than the extent across of a strip one or two pixels wide.
            width = min(width, area / length) if length > 0 else width
    return {"depth_um": -peak * 1e3, "noise_um": noise * 1e3, "measured": measured,
            "mask": mask, "area_mm2": area, "length_mm": length, "width_mm": width, "centroid_px": cpx,
            "centroid_mm": cmm}


def local_depth_um(normals, region, cls: str, *, margin_px: int = 6) -> float | None:
    """Defect depth (µm, positive for dents, negative for bumps) from a local reconstruction.

    :func:`defect_profile`'s ``depth_um``: the window and the ring where the nominal
    quadratic is fitted are sized to the defect's measured extent (``margin_px`` and
    :data:`MARGIN_MM` at least), not to the seed region, so a broad dent seen only by its
    curvature core is not flattened by the fit.
    """
    prof = defect_profile(normals, region, cls, margin_px=margin_px)
    return None if prof is None else prof["depth_um"]


def _grown_box(mask, grow, shape):
    vv, uu = _nonzero(mask)
    return (max(0, vv.min() - grow), min(shape[0], vv.max() + grow + 1),
            max(0, uu.min() - grow), min(shape[1], uu.max() + grow + 1))


def _region_axes_mm(region, pitch):
    """Length and width (mm) of a region from its pixel grid and the median pixel pitch."""
    vv, uu = np.nonzero(region)
    if vv.size < 3:
        return None, None
    L, Wd = _axes_mm(np.stack([uu, vv], -1).astype(np.float64) * pitch, np.ones(vv.size))
    L, Wd = L + pitch, Wd + pitch
    return L, min(Wd, vv.size * pitch ** 2 / L)


def _extent_measures(mask, normals, area_map, median_mm2) -> dict:
    """Area (mm²), length and width (mm) and centre (px, mm) of an extent's pixels;
    undecodable ones take ``median_mm2``, the field's median footprint."""
    vv, uu = _nonzero(mask)
    fa = area_map[vv, uu]
    fa = np.where(np.isfinite(fa), fa, median_mm2)
    area = float(np.sum(fa))
    xy = _part_xy(normals.frame, normals.position[vv, uu])
    fin = np.isfinite(xy).all(-1)
    out = {"area_mm2": area, "centroid_px": [float(uu.mean()), float(vv.mean())], "centroid_mm": None,
           "length_mm": None, "width_mm": None}
    if fin.any():
        out["centroid_mm"] = [float(np.mean(xy[fin, k])) for k in range(2)]
    if fin.sum() >= 3:
        L, Wd = _axes_mm(xy[fin], np.ones(int(fin.sum())))
        p = float(np.sqrt(median_mm2))
        out["length_mm"] = L + p
        out["width_mm"] = min(Wd + p, area / (L + p))
    return out


def _near(mask, grow):
    """Pixels within ``grow`` px of a mask (computed on its grown box only)."""
    out = np.zeros(mask.shape, bool)
    if not mask.any():
        return out
    v0, v1, u0, u1 = _grown_box(mask, grow, mask.shape)
    out[v0:v1, u0:u1] = ndimage.distance_transform_edt(~mask[v0:v1, u0:u1]) <= grow
    return out


#: Most defects one region of tiles is split into.
MAX_SPLIT = 8

#: A further defect split off a region must stand this many times above the texture's
#: robust spread: its seed is the largest piece of core left anywhere in the region, so it
#: is the best of many texture extremes, where the first defect's SNR test
#: (:data:`MIN_PROFILE_SNR`) is one test at one place. A 4.5 sigma orange-peel blob 3.6 mm
#: off a scratch's line passed the first (tests/test_measure_accuracy.py, 30 degrees).
MIN_SPLIT_SNR = 8.0


def _split_region(r, normals, area_map, grow):
    """``(core, profile)`` for each defect in one region: the first from the whole core
    (its strongest extreme), then from the largest piece of core left more than ``grow``
    px from every extent found, while the piece's own profile is measured."""
    core = r["region"]
    prof = defect_profile(normals, core, r["class"], area_map)
    if prof is None or not prof["measured"] or r["class"] == "scatter":
        return [(core, prof)]
    found = [prof]
    left = core & ~_near(prof["mask"], grow)
    while left.any() and len(found) < MAX_SPLIT:
        # Labelled on the box of what is left: the same pieces, in the same order.
        box = _bbox(left)
        lab, n = ndimage.label(left[box], structure=np.ones((3, 3), bool))
        sizes = np.bincount(lab.ravel())[1:]
        seed = np.zeros(left.shape, bool)
        seed[box] = lab == 1 + int(np.argmax(sizes))
        if seed.sum() < MIN_SCATTER_PX:
            break
        left &= ~seed
        q = defect_profile(normals, seed, r["class"], area_map)
        if q is not None and q["measured"] and abs(q["depth_um"]) > MIN_SPLIT_SNR * q["noise_um"]:
            found.append(q)
            left &= ~_near(q["mask"], grow)
    if len(found) == 1:
        return [(core, prof)]
    # Each core pixel goes with the extent it lies next to; the rest with the first.
    near = [_near(q["mask"], grow) for q in found]
    cores = [core & n for n in near]
    cores[0] |= core & ~np.logical_or.reduce(near)
    return [(c if c.any() else q["mask"], q) for c, q in zip(cores, found)]


def measure_regions(regions, normals, area_map, *, gap_mm: float = MERGE_GAP_MM) -> list[dict]:
    """Measure each region's height profile and join the regions of one physical defect.

    Two regions are one defect when their extents (:func:`defect_profile`'s ``mask``, or
    the region itself where no profile could be measured) come within ``gap_mm`` of each
    other: the tiles of one scratch, the undecodable pockets along it. A joined defect
    keeps the class and score of its strongest scored member (``scatter`` only if all
    members are pockets); its extent is the union of its members' extents and its depth
    the deepest of theirs. Conversely a region of tiles holding several defects (two dents
    a few mm apart) is split: the part of its curvature core more than ``gap_mm`` from the
    first defect's extent seeds the next, kept where its own profile is measured. A dark
    defect whose extent is :data:`SCRATCH_ASPECT` times longer than wide (and 3 mm long)
    is a ``scratch``.

    Parameters
    ----------
    regions : list of dict
        :func:`defect_regions` and :func:`scatter_regions` records.
    normals : NormalField
    area_map : (H, W) array or Footprints
        :func:`pixel_area_map`, mm², or its on-demand windows (:class:`Footprints`).
    gap_mm : float
        Largest gap (mm on the part) between the extents of regions of one defect.

    Returns
    -------
    list of dict
        The records, joined and split, each with ``profile`` (:func:`defect_profile`'s
        dict or None) and, where the profile was measured, ``area_mm2``, ``centroid_px``,
        ``centroid_mm``, ``bbox_px``, ``area_px`` and ``region`` of the measured extent (the
        10 % of peak contour) instead of the thresholded region's; ``length_mm`` and
        ``width_mm`` (the extent along and across, mm, or None); ``members`` (how many
        parts it joined).
    """
    if not regions:
        return []
    shape = regions[0]["region"].shape
    med_mm2 = _median_footprint(area_map)
    med_mm2 = 1.0 if med_mm2 is None else med_mm2
    pitch = float(np.sqrt(med_mm2))
    grow = max(1, int(np.ceil(gap_mm / pitch)))
    # One region of tiles may hold several defects (tiles of two dents a few mm apart
    # touch): what of its curvature core lies away from the first defect's extent seeds
    # the next, kept where its own profile stands out of the texture.
    parts = []
    for r in regions:
        for core, prof in _split_region(r, normals, area_map, grow):
            parts.append((dict(r, region=core), prof))
    regions = [r for r, _ in parts]
    profs = [p for _, p in parts]

    def extent(r, p):
        return r["region"] | p["mask"] if p is not None and p["measured"] else r["region"]

    ext = [extent(r, p) for r, p in zip(regions, profs)]
    boxes = [_grown_box(e, grow, shape) for e in ext]
    parent = list(range(len(regions)))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(len(regions)):
        for j in range(i + 1, len(regions)):
            a, b = boxes[i], boxes[j]
            if a[1] <= b[0] or b[1] <= a[0] or a[3] <= b[2] or b[3] <= a[2]:
                continue
            v0, v1, u0, u1 = min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3])
            near = ndimage.distance_transform_edt(~ext[i][v0:v1, u0:u1]) <= grow
            if (near & ext[j][v0:v1, u0:u1]).any():
                parent[find(i)] = find(j)
    groups = {}
    for i in range(len(regions)):
        groups.setdefault(find(i), []).append(i)
    out = []
    for members in sorted(groups.values(), key=lambda g: g[0]):
        if len(members) == 1:
            rec, prof = dict(regions[members[0]]), profs[members[0]]
        else:
            scored = [i for i in members if regions[i]["class"] != "scatter"] or members
            best = max(scored, key=lambda i: regions[i]["score"])
            core = np.zeros(shape, bool)
            for i in members:
                core |= regions[i]["region"]
            tiles = np.unique(np.concatenate([np.asarray(regions[i]["tiles"], dtype=np.int64) for i in members]))
            box = _bbox(core)
            rec = _region_record(core, box, core[box].astype(np.float64), area_map[box], normals.valid,
                                 _box_xy(normals, box), regions[best]["score"], regions[best]["class"], tiles)
            if regions[best]["class"] == "scatter":
                # Pockets alone: their own footprint, as scatter_regions measures them.
                rec["area_mm2"] = float(sum(regions[i]["area_mm2"] or 0.0 for i in members))
            meas = [profs[i] for i in members if profs[i] is not None and profs[i]["measured"]]
            if meas:
                # One defect of several measured parts: the union of their extents (and
                # of their undecodable pockets, evidence too), as deep as the deepest. The
                # curvature cores only joined them: smoothed over the features' scales,
                # they overrun a scratch's ends.
                union = np.logical_or.reduce([(profs[i]["mask"] if profs[i] is not None and profs[i]["measured"]
                                               else False) | (regions[i]["region"] & ~normals.valid)
                                              for i in members])
                deepest = max(meas, key=lambda q: abs(q["depth_um"]))
                prof = dict(deepest, mask=union, **_extent_measures(union, normals, area_map, med_mm2))
            else:
                prof = next((profs[i] for i in members if profs[i] is not None), None)
        rec["members"] = len(members)
        rec["profile"] = prof
        if prof is not None and prof["measured"]:
            m = prof["mask"] | rec["region"]
            vv, uu = _nonzero(m)
            rec.update(area_mm2=prof["area_mm2"], centroid_px=prof["centroid_px"],
                       centroid_mm=prof["centroid_mm"] if prof["centroid_mm"] is not None else rec["centroid_mm"],
                       bbox_px=[int(uu.min()), int(vv.min()), int(uu.max()) + 1, int(vv.max()) + 1],
                       area_px=int(prof["mask"].sum()), region=m)
            L, Wd = prof["length_mm"], prof["width_mm"]
        else:
            # No height profile stands out of the texture (a groove narrower than a pixel
            # averages out in the slopes; a black pocket has none): the extent is the
            # region's own, undecodable pixels given the median footprint around them.
            L, Wd = _region_axes_mm(rec["region"], pitch)
            ok = np.isfinite(area_map[rec["region"]])
            if len(members) > 1 and rec["region"].any():
                rec["area_mm2"] = float(np.sum(area_map[rec["region"]][ok]) + (~ok).sum() * pitch ** 2)
        dark = prof is None or not prof["measured"] or prof["depth_um"] > 0
        if dark and L is not None and Wd and L >= 3.0 and L >= SCRATCH_ASPECT * Wd:
            rec["class"] = "scratch"
        rec["length_mm"], rec["width_mm"] = L, Wd
        out.append(rec)
    return out


def region_curvature_contrast(fmaps, key, region, zone) -> float | None:
    """:func:`curvature_contrast` of one region, read where the curvature was computed.

    The peak is read on the region's box alone (the feature grid's map brought to those
    camera pixels, :func:`features._canonical.to_camera_window`); the good texture's RMS
    on the feature grid's own pixels whose centres fall in ``zone`` ((H, W) bool, the
    region's zone) and off the region: the measured samples, not their interpolation to
    a finer camera, and never a megapixel per defect.

    Parameters
    ----------
    fmaps : FeatureMaps
    key : str
        The raw curvature map (``curv_s...``).
    region, zone : (H, W) bool arrays
        The region's and its zone's camera pixels.
    """
    raw = fmaps.raw[key]
    box = _bbox(region)
    if box is None:
        return None
    gm = fmaps.grid
    if gm is None or gm.identity:
        return curvature_contrast(raw, region, zone & ~region)
    peak_map = to_camera_window(gm, raw, box)
    # Each grid pixel's centre on the camera (cv2.resize's convention), nearest pixel.
    H, W = gm.camera_shape
    Hg, Wg = raw.shape
    rv = np.clip(np.rint((np.arange(Hg) + 0.5) * (H / Hg) - 0.5).astype(np.int64), 0, H - 1)
    cu = np.clip(np.rint((np.arange(Wg) + 0.5) * (W / Wg) - 0.5).astype(np.int64), 0, W - 1)
    good = zone[rv][:, cu] & ~region[rv][:, cu]
    return _contrast(peak_map[region[box]], raw[good])


def _contrast(in_region, good):
    """Peak |value| of ``in_region`` over the RMS (standard deviation) of ``good``, both
    1-D samples (NaN ignored); None where either has no finite sample or the RMS is 0."""
    if not np.isfinite(in_region).any() or not np.isfinite(good).any():
        return None
    good_rms = float(np.nanstd(good))
    peak = float(np.nanmax(np.abs(in_region)))
    return peak / good_rms if good_rms > 0 else None


def curvature_contrast(raw_curvature, region, good) -> float | None:
    """Peak |mean curvature| in the region over the RMS of the zone's good texture."""
    if raw_curvature is None or not good.any() or not np.isfinite(raw_curvature[region]).any():
        return None
    return _contrast(raw_curvature[region], raw_curvature[good])
