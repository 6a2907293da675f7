"""Measuring defect regions: where, how large and how deep (the verdict's defect fields).

Tiles whose score exceeds the model's threshold are joined into connected regions and
refined to pixels by the curvature map; each region gets its centroid (px and part-frame
mm), box, area (mm², from every pixel's true footprint on the part), depth from a local
reconstruction (seed eq. 7 on a window around it) and its curvature contrast against the
zone's good texture. Undecodable pockets inside the part (light scattered by a scratch or
pore) are regions too: evidence, not gaps.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from ._grid import jacobian_planes, pixel_area_mm2
from ._integrate import integrate
from .geometry import footprint_gradients

__all__ = ["pixel_area_map", "defect_regions", "scatter_regions", "local_depth_um", "curvature_contrast",
           "DARK_CLASSES", "MIN_SCATTER_PX"]

#: Classes whose depth is the deepest point (dents and what scatters like them).
DARK_CLASSES = frozenset({"dent", "crater", "pore", "scratch", "scatter"})

#: Least size of an undecodable pocket inside the part that counts as a defect: single
#: pixels fail to decode for noise alone.
MIN_SCATTER_PX = 4


def pixel_area_map(normals) -> np.ndarray:
    """Each valid pixel's footprint on the part, mm² (NaN where invalid)."""
    xy = normals.frame.to_part(normals.position)[..., :2]
    return pixel_area_mm2(jacobian_planes(xy, np.asarray(normals.valid, bool)))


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


def _region_record(core, box, weight, area_map, valid, xy, score, cls, tiles):
    """The record of one region: ``core`` the (H, W) mask, ``box`` slices holding it,
    ``weight`` and ``area_map`` the box's weights and footprints (box-sized).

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
        xyb = xy[box][ok]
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
    area_map : (H, W) array
        :func:`pixel_area_map`, mm².
    """
    ny, nx = tiles.grid
    above = (tile_score > threshold).reshape(ny, nx)
    lab, n = ndimage.label(above, structure=np.ones((3, 3), bool))
    z = next((fmaps.maps[k] for k in fmaps.maps if k.startswith("curv_s")), None)
    if z is None:
        z = next(iter(fmaps.maps.values()))
    xy = normals.frame.to_part(normals.position)[..., :2] if n else None
    valid = np.asarray(normals.valid, bool)
    boxes = np.asarray(tiles.boxes)
    out = []
    # Each region is worked on the pixel box of its tiles' box (tile boxes tile the
    # frame, ragged border included), not on the whole frame: the same pixels, and
    # every per-region pass costs its box instead of a megapixel.
    for k, (ts, us) in enumerate(ndimage.find_objects(lab), start=1):
        in_region = np.flatnonzero(lab.ravel() == k)
        t0, t1 = ts.start * nx + us.start, (ts.stop - 1) * nx + us.stop - 1
        box = (slice(int(boxes[t0, 1]), int(boxes[t1, 3])), slice(int(boxes[t0, 0]), int(boxes[t1, 2])))
        region = np.isin(tiles.index[box], in_region) & valid[box]
        if not region.any():
            continue
        az = np.where(region, np.abs(np.nan_to_num(z[box])), 0.0)
        core_b = region & (az > 3.0)
        if not core_b.any():
            core_b = region & (az >= np.max(az) * 0.5)
        best = in_region[np.argmax(tile_score[in_region])]
        core = np.zeros(valid.shape, bool)
        core[box] = core_b
        out.append(_region_record(core, box, az * core_b, area_map[box], valid, xy, tile_score[in_region].max(),
                                  str(tile_class[best]), in_region))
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
    filled = None
    H, W = part.shape
    half = 9 // 2
    xy = normals.frame.to_part(normals.position)[..., :2]
    valid = np.asarray(normals.valid, bool)
    out = []
    for k, sl in enumerate(ndimage.find_objects(lab), start=1):
        pocket = lab[sl] == k
        if np.count_nonzero(pocket) < min_px:
            continue
        if filled is None:
            filled = np.nan_to_num(area_map, nan=np.nanmedian(area_map))
        v0, v1 = max(0, sl[0].start - half), min(H, sl[0].stop + half)
        u0, u1 = max(0, sl[1].start - half), min(W, sl[1].stop + half)
        med = ndimage.median_filter(filled[v0:v1, u0:u1], size=9)
        fill = med[sl[0].start - v0:sl[0].stop - v0, sl[1].start - u0:sl[1].stop - u0]
        core = np.zeros(part.shape, bool)
        core[sl] = pocket
        out.append(_region_record(core, sl, pocket.astype(np.float64), fill, valid, xy, np.inf, "scatter",
                                  np.array([])))
    return out


_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def _dilate(mask, iterations: int):
    """``scipy.ndimage.binary_dilation(mask, iterations=n)`` (the 4-neighbour cross, nothing
    outside the window), as cv2.dilate: the same mask, without scipy's pass per iteration
    in Python-level generality."""
    return cv2.dilate(np.ascontiguousarray(mask).view(np.uint8), _CROSS, iterations=iterations,
                      borderType=cv2.BORDER_CONSTANT, borderValue=0).view(bool)


def local_depth_um(normals, region, cls: str, *, margin_px: int = 6) -> float | None:
    """Defect depth (µm, positive for dents, negative for bumps) from a local reconstruction.

    The slopes in a window around the region (its box grown by ``margin_px`` and by its own
    size) are integrated with their true footprint; a quadratic fitted to the window's
    border, outside the region, is the nominal surface; the extreme of the difference inside
    the region is the depth.
    """
    region = np.asarray(region, bool)
    box = _bbox(region)
    if box is None:
        return None
    H, W = region.shape
    # The region's extent (np.ptp of its rows and columns) from its box.
    vmin, vmax, umin, umax = box[0].start, box[0].stop - 1, box[1].start, box[1].stop - 1
    grow = max(margin_px, int(0.75 * max(vmax - vmin, umax - umin)))
    v0, v1 = max(0, vmin - grow), min(H, vmax + grow + 1)
    u0, u1 = max(0, umin - grow), min(W, umax + grow + 1)
    win = (slice(v0, v1), slice(u0, u1))
    valid = normals.valid[win]
    xy = normals.frame.to_part(normals.position[win])[..., :2]
    gu, gv = footprint_gradients(normals.slopes[win], xy, valid)
    ok = valid & np.isfinite(gu) & np.isfinite(gv)
    if ok.sum() < 20:
        return None
    # A window with every pixel valid is a full rectangle: the DCT solves its discrete
    # Poisson problem exactly and directly; holes need the sparse least squares.
    h = integrate(gu, gv, ok, method="dct" if ok.all() else "lsq")
    inside = _dilate(region[win], 2)
    ring = ok & ~_dilate(region[win], max(3, grow // 2))
    if ring.sum() < 12:
        ring = ok & ~inside
    if ring.sum() < 6:
        return None
    X, Y = xy[..., 0], xy[..., 1]
    A = np.stack([np.ones_like(X), X, Y, X * X, X * Y, Y * Y], -1)
    coef, *_ = np.linalg.lstsq(A[ring], h[ring], rcond=None)
    d = h - A @ coef
    sel = ok & inside
    if not sel.any():
        return None
    lo, hi = float(np.nanmin(d[sel])), float(np.nanmax(d[sel]))
    if cls in DARK_CLASSES:
        return -lo * 1e3
    if cls in ("bump", "inclusion", "sag"):
        return -hi * 1e3
    return -lo * 1e3 if abs(lo) >= abs(hi) else -hi * 1e3


def curvature_contrast(raw_curvature, region, good) -> float | None:
    """Peak |mean curvature| in the region over the RMS of the zone's good texture."""
    if raw_curvature is None or not good.any() or not np.isfinite(raw_curvature[region]).any():
        return None
    good_rms = float(np.nanstd(raw_curvature[good]))
    peak = float(np.nanmax(np.abs(raw_curvature[region])))
    return peak / good_rms if good_rms > 0 else None
