"""Measuring defect regions: where, how large and how deep (the verdict's defect fields).

Tiles whose score exceeds the model's threshold are joined into connected regions and
refined to pixels by the curvature map; each region gets its centroid (px and part-frame
mm), box, area (mm², from every pixel's true footprint on the part), depth from a local
reconstruction (seed eq. 7 on a window around it) and its curvature contrast against the
zone's good texture. Undecodable pockets inside the part (light scattered by a scratch or
pore) are regions too: evidence, not gaps.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ._grid import grid_jacobian, pixel_area_mm2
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
    return pixel_area_mm2(grid_jacobian(np.where(normals.valid[..., None], xy, np.nan)))


def _region_record(core, weight, area_map, normals, score, cls, tiles, xy=None):
    vv, uu = np.nonzero(core)
    ww = weight[vv, uu]
    if not np.sum(ww) > 0:
        ww = np.ones(vv.size)
    cu, cv = float(np.sum(uu * ww) / np.sum(ww)), float(np.sum(vv * ww) / np.sum(ww))
    area = float(np.nansum(area_map[core])) if np.isfinite(area_map[core]).any() else float("nan")
    if xy is None:
        xy = normals.frame.to_part(normals.position)[..., :2]
    ok = core & normals.valid
    centroid_mm = None
    if ok.any():
        w = weight[ok] if np.sum(weight[ok]) > 0 else np.ones(int(ok.sum()))
        centroid_mm = [float(np.sum(xy[ok][:, k] * w) / np.sum(w)) for k in range(2)]
    return {"region": core, "tiles": tiles, "centroid_px": [cu, cv], "centroid_mm": centroid_mm,
            "bbox_px": [int(uu.min()), int(vv.min()), int(uu.max()) + 1, int(vv.max()) + 1],
            "area_px": int(core.sum()), "area_mm2": area if np.isfinite(area) else None,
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
    az_all = np.abs(np.nan_to_num(z))
    xy = normals.frame.to_part(normals.position)[..., :2] if n else None
    out = []
    for k in range(1, n + 1):
        in_region = np.flatnonzero(lab.ravel() == k)
        region = np.isin(tiles.index, in_region) & normals.valid
        if not region.any():
            continue
        az = np.where(region, az_all, 0.0)
        core = region & (az > 3.0)
        if not core.any():
            core = region & (az >= np.max(az) * 0.5)
        best = in_region[np.argmax(tile_score[in_region])]
        out.append(_region_record(core, az * core, area_map, normals, tile_score[in_region].max(),
                                  str(tile_class[best]), in_region, xy=xy))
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
    filled = np.nan_to_num(area_map, nan=np.nanmedian(area_map))
    H, W = part.shape
    half = 9 // 2
    xy = normals.frame.to_part(normals.position)[..., :2]
    out = []
    for k, sl in enumerate(ndimage.find_objects(lab), start=1):
        core = np.zeros(part.shape, bool)
        core[sl] = lab[sl] == k
        if core.sum() < min_px:
            continue
        v0, v1 = max(0, sl[0].start - half), min(H, sl[0].stop + half)
        u0, u1 = max(0, sl[1].start - half), min(W, sl[1].stop + half)
        fill = np.full(part.shape, np.nan)
        fill[v0:v1, u0:u1] = ndimage.median_filter(filled[v0:v1, u0:u1], size=9)
        out.append(_region_record(core, core.astype(np.float64), fill, normals, np.inf, "scatter", np.array([]), xy=xy))
    return out


def local_depth_um(normals, region, cls: str, *, margin_px: int = 6) -> float | None:
    """Defect depth (µm, positive for dents, negative for bumps) from a local reconstruction.

    The slopes in a window around the region (its box grown by ``margin_px`` and by its own
    size) are integrated with their true footprint; a quadratic fitted to the window's
    border, outside the region, is the nominal surface; the extreme of the difference inside
    the region is the depth.
    """
    vv, uu = np.nonzero(region)
    if vv.size == 0:
        return None
    H, W = region.shape
    grow = max(margin_px, int(0.75 * max(np.ptp(vv), np.ptp(uu))))
    v0, v1 = max(0, vv.min() - grow), min(H, vv.max() + grow + 1)
    u0, u1 = max(0, uu.min() - grow), min(W, uu.max() + grow + 1)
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
    inside = ndimage.binary_dilation(region[win], iterations=2)
    ring = ok & ~ndimage.binary_dilation(region[win], iterations=max(3, grow // 2))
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
