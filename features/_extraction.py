"""Dense feature maps and per-tile feature matrices, under a versioned ``FeatureSpec``.

What limits detection on real surfaces is the good surface itself (orange peel, waviness),
not the decoder's noise (DESIGN.md): every map is therefore a robust z-score against the
field's own statistics (median and MAD over the valid pixels), at band-passes sized to
the defect scale, before tile statistics are taken. Modulation and reflectance carry the
defects that geometry misses (sub-pixel scratches, matte spots).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Literal, Optional

import cv2
import numpy as np
from pydantic import Field

from defectkit._errors import InputError
from defectkit._validation import StrictModel

from defectkit._grid import jacobian_planes

from ._utils import _median_mad_flat, px_per_mm
from ._canonical import GridMap, camera_density, grid_map, resample_weighted, tile_layout, to_camera, to_grid
from ._ar import ar_residual, fit_ar, local_contrast, local_energy
from ._curvature import _smoothed_shape_operator
from ._inclination import inclination
from ._matched import DEFAULT_SIGMAS_MM, matched_filter_z
from ._texture import GLCM_PROPERTIES, glcm_properties, glcm_tiles, lbp_histograms, quantize

__all__ = ["FEATURES_VERSION", "FAMILIES", "FeatureSpec", "FeatureMaps", "TileFeatures", "feature_maps",
           "tile_features", "extract", "robust_z", "localised_score_map"]

#: Bumped whenever a feature's definition changes; models record it and refuse others.
#: 2: curvature through the true inverse footprint Jacobian (1 used its transpose), the
#: AR fit's subsample seeded, normals refined on 0.5 mm blocks, ragged border tiles.
#: 3: every map on the canonical grid of ``grid_mm`` per pixel (``features._canonical``),
#: so tiles, LBP radii, GLCM distances and the AR window are lengths on the part; with
#: ``grid_mm=None`` the maps are version 2's, value for value.
#: 4: the matched filter fills holes by biharmonic interpolation and extends the border
#: smoothly (value and slope), where it mirrored the border and filled holes to first
#: order; every other feature is version 3's.
#: 5: the texture families (AR, LBP, GLCM) are scored against the part's own mean tile
#: (``FeatureSpec.relative_to_part``): a tile's departure from its own surface, so an
#: orange peel of another spectrum moves the whole part, not the defect tiles (issue 15's
#: texture transfer row); every other feature is version 4's.
FEATURES_VERSION = 5
FAMILIES = ("inclination", "curvature", "ar", "lbp", "glcm", "reflectance", "matched")
#: Families whose tile features can be taken relative to the part (``relative_to_part``).
TEXTURE_FAMILIES = ("ar", "lbp", "glcm")
#: Tiles at least this valid form the part's reference; the model card's default
#: ``min_valid_fraction`` (the tiles a model judges) is this constant.
REFERENCE_VALID_FRACTION = 0.5


class FeatureSpec(StrictModel):
    """Which features, with which parameters (recorded in every model card).

    Scales are part-frame mm. The maps are computed on the canonical grid of ``grid_mm``
    per pixel (``features._canonical``): ``tile_px``, ``energy_sigma_px``, ``lbp_radii``
    and ``glcm_distances`` count pixels of that grid, so each is a length on the part
    (the default tile is 16 x 0.3 = 4.8 mm) whatever the camera's footprint.
    ``grid_mm=None`` computes on the camera's own pixels (version 2's features, which
    serve only the scale a model was trained at). The ``matched`` family is the whitened
    matched filter of bowl-shaped defects on the base curvature (``features._matched``),
    with templates of ``matched_sigmas_mm``: the physical detector beside the learned
    statistics, given to the model as two tile features (max and mean of its z-score).
    The families in ``relative_to_part`` (texture: AR, LBP, GLCM) are given as each
    tile's difference from the part's mean tile, the homogeneity of the seed's texture
    analysis: the maps are z-scores of the part's own spread already, but a peel of
    another correlation length shifts every tile's LBP and GLCM statistics alike, which
    an absolute feature reads as a defect on every tile of a good part. The defaults are the one default spec:
    training and teach-in use it unless told otherwise, and the shipped model
    (``models/default``) records exactly these values.
    """

    version: Literal[5] = FEATURES_VERSION
    grid_mm: Optional[float] = Field(0.3, gt=0.0, le=10.0)
    tile_px: int = Field(16, ge=4, le=1024)
    families: tuple[Literal["inclination", "curvature", "ar", "lbp", "glcm", "reflectance", "matched"], ...] = FAMILIES
    scales_mm: tuple[float, ...] = (0.0, 0.5, 1.2)
    highpass_mm: float = Field(1.5, gt=0)
    ar_order: int = Field(1, ge=1, le=3)
    ar_kind: Literal["causal", "noncausal"] = "noncausal"
    energy_sigma_px: float = Field(2.0, gt=0)
    lbp_radii: tuple[int, ...] = (1, 2)
    glcm_levels: int = Field(16, ge=2, le=64)
    glcm_distances: tuple[int, ...] = (1, 2)
    glcm_angles_deg: tuple[float, ...] = (0.0, 45.0, 90.0, 135.0)
    glcm_range_z: float = Field(4.0, gt=0)
    matched_sigmas_mm: tuple[float, ...] = DEFAULT_SIGMAS_MM
    relative_to_part: tuple[Literal["ar", "lbp", "glcm"], ...] = TEXTURE_FAMILIES
    # Least scale of each robust z-score: a texture-free surface must not turn the
    # measurement's last digits into huge scores. Physical resolutions, not tuning.
    floor_curvature_per_mm: float = Field(2e-5, gt=0)
    floor_inclination_rad: float = Field(5e-6, gt=0)
    floor_reflectance: float = Field(2e-3, gt=0)

    def fingerprint(self) -> str:
        """sha256 of the canonical JSON of the spec (what a model card pins)."""
        return spec_fingerprint(self.model_dump(mode="json"))


def spec_fingerprint(recorded: dict) -> str:
    """sha256 of a spec as recorded (its JSON dump): a card's spec is checked as written, so
    a field added later with a default that keeps the old features (``matched_sigmas_mm``,
    used only by a family the card does not name) leaves older cards loadable."""
    return hashlib.sha256(json.dumps(recorded, sort_keys=True).encode()).hexdigest()


def robust_z(field, mask=None, *, floor: float = 0.0) -> np.ndarray:
    """``(f - median) / max(1.4826 MAD, floor)`` over the valid pixels.

    A constant field with no floor gives 0 everywhere.
    """
    f = np.asarray(field, dtype=np.float64)
    m = np.isfinite(f) if mask is None else (np.asarray(mask, bool) & np.isfinite(f))
    if not m.any():
        return np.full(f.shape, np.nan)
    med, mad = _median_mad_flat(f[m], overwrite=True)     # the index copy is ours to partition
    scale = max(float(mad), floor)
    if not scale > 0:
        return np.where(m, 0.0, np.nan)
    # (f - med) / scale in one buffer, NaN outside: np.where's values without its two
    # field-sized temporaries.
    out = np.subtract(f, med)
    np.divide(out, scale, out=out)
    out[~m] = np.nan
    return out


@dataclasses.dataclass(frozen=True)
class FeatureMaps:
    """Dense per-pixel maps (robust z-scores against the field), NaN outside the mask.

    ``maps`` keys: ``incl_dev`` (relative inclination), ``curv_s{scale}`` (mean curvature),
    ``curvedness_s{scale}``, ``ar_energy``, ``contrast``, ``reflectance``, ``modulation``,
    ``matched`` (the whitened matched filter's z-score, the same in ``maps`` and ``raw``);
    ``raw`` holds the same maps in physical units (rad, 1/mm, fraction).
    """

    maps: dict
    raw: dict
    mask: np.ndarray
    grid: GridMap | None = None

    def on_camera(self, key: str, *, raw: bool = False) -> np.ndarray:
        """Map ``key`` (a z-score, or its physical value with ``raw``) on the camera pixels."""
        a = (self.raw if raw else self.maps)[key]
        return a if self.grid is None else to_camera(self.grid, a)

    def surface_anomaly(self) -> np.ndarray:
        """How far each camera pixel's surface departs from the part's own, in [0, 1].

        ``tanh(z / ANOMALY_Z_SCALE)`` of the larger robust z-score of the inclination
        deviation and of the curvedness at the finest smoothing scale above zero (the
        defect's slope and its bending, the two geometric reads of a dent, a bump or a
        scratch); 1 where neither map is defined (no normal there: a pore or a scratch
        that scatters the fringes, which the tile score has already judged).

        It localises a tile's score (:func:`localised_score_map`): a tile is 4.8 mm wide,
        most defects are smaller. Returns ones when the maps hold neither family.

        Returns
        -------
        (H, W) float64 array on the camera pixels
        """
        keys = [k for k in ("incl_dev", _finest_curvedness(self.maps)) if k is not None and k in self.maps]
        if not keys:
            return np.ones(self.mask.shape if self.grid is None else self.grid.camera_shape)
        z = np.abs(self.maps[keys[0]])
        for k in keys[1:]:
            z = np.fmax(z, np.abs(self.maps[k]))
        a = np.tanh(z / ANOMALY_Z_SCALE)
        a[np.isnan(a)] = 1.0
        if self.grid is None or self.grid.identity:
            return a
        H, W = self.grid.camera_shape
        return cv2.resize(a, (W, H), interpolation=cv2.INTER_LINEAR)


#: The robust z-score at which :meth:`FeatureMaps.surface_anomaly` reads tanh(1) = 0.76:
#: the good surface's own z (within about 4) reads below 0.4, a defect's tens near 1.
ANOMALY_Z_SCALE = 10.0


def _finest_curvedness(maps) -> str | None:
    scales = sorted((float(k[len("curvedness_s"):]), k) for k in maps if k.startswith("curvedness_s"))
    above = [k for s, k in scales if s > 0]
    return above[0] if above else (scales[0][1] if scales else None)


def localised_score_map(tile_map, fmaps) -> np.ndarray:
    """Each pixel's tile score times its :meth:`FeatureMaps.surface_anomaly`.

    The image verdict stays the tiles' (a pixel never scores above its tile, so the map is
    above the threshold only inside a tile that is); within a tile the map falls to the
    defect's own pixels. ``+inf`` (a tile beyond the model's fitted range) and NaN
    (unjudged) stay as they are.

    Parameters
    ----------
    tile_map : (H, W) array
        The tile scores on the camera pixels (``score[tf.index]``).
    fmaps : FeatureMaps

    Returns
    -------
    (H, W) float64 array
    """
    t = np.asarray(tile_map, np.float64)
    out = t * fmaps.surface_anomaly()
    inf = np.isinf(t)
    out[inf] = t[inf]
    return out


def _scale_key(s: float) -> str:
    return f"{s:g}"


def feature_maps(decoded, normals, *, spec: FeatureSpec | None = None) -> FeatureMaps:
    """Every dense map ``spec`` names, from a decoded capture and its normal field.

    The maps lie on the spec's canonical grid (``FeatureMaps.grid``; ``on_camera`` brings
    one back to the camera pixels); with ``grid_mm=None`` on the camera pixels.
    """
    spec = spec or FeatureSpec()
    if spec.grid_mm is not None:
        fused = _on_grid_fused(decoded, normals, spec)
        if fused is not None:
            return fused
    slopes = np.asarray(normals.slopes, dtype=np.float64)
    mask = np.asarray(normals.valid, dtype=bool) & np.isfinite(slopes).all(axis=-1)
    xy = normals.frame.to_part(normals.position)[..., :2]
    fam = set(spec.families)
    refl = mod = None
    if "reflectance" in fam:
        refl = np.asarray(decoded.reflectance, dtype=np.float64)
        # fmin: the weaker axis where both decoded, the one that did otherwise, NaN (without
        # an all-NaN warning) where neither did.
        mod = np.fmin.reduce(np.asarray(decoded.modulation, dtype=np.float64), axis=-1)
    gm = None
    if spec.grid_mm is not None:
        ok = mask & np.isfinite(xy).all(axis=-1)
        gm = grid_map(mask.shape, camera_density(xy, ok), spec.grid_mm)
        if not gm.identity:
            (p, q, x, y), mask = to_grid(gm, (slopes[..., 0], slopes[..., 1], xy[..., 0], xy[..., 1]), ok)
            slopes, xy = np.stack([p, q], -1), np.stack([x, y], -1)
            if refl is not None:
                (refl,), _ = to_grid(gm, (refl,), ok & np.isfinite(refl))
                refl[~mask] = np.nan
                (mod,), _ = to_grid(gm, (mod,), ok & np.isfinite(mod))
                mod[~mask] = np.nan
    raw, maps = _maps(slopes, mask, xy, refl, mod, spec)
    return FeatureMaps(maps=maps, raw=raw, mask=mask, grid=gm)


def _on_grid_fused(decoded, normals, spec):
    """:func:`feature_maps` on a canonical grid that is not the camera's, with the camera
    fields it resamples prepared in one compiled pass (``_normal_kernels.
    feature_camera_planes``); None where the grid is the identity (the caller's path).

    The same masks, weights and zero-filled values as ``to_grid`` is given in
    :func:`feature_maps`' own path, so the grid fields are equal to rounding: only the
    part-frame x, y are summed in the kernel's order rather than a matrix product's. At
    1 MP that path's whole-field passes (the masks, ``to_part``, ``np.fmin.reduce`` of the
    modulation, the zero fills) cost some 120 ms before a pixel was resampled.
    """
    from defectkit import _normal_kernels as nk

    valid = np.ascontiguousarray(normals.valid, dtype=bool)
    H, W = valid.shape
    slopes = np.asarray(normals.slopes, dtype=np.float64)
    frame = normals.frame
    if hasattr(frame, "origin") and hasattr(frame, "R"):
        pos = np.ascontiguousarray(normals.position, dtype=np.float64)
        o, R = np.asarray(frame.origin, np.float64), np.ascontiguousarray(frame.R, np.float64)
    else:
        # Part-frame x, y given: through the identity with z 0, which keeps them exact
        # where both are finite (and only there are they used).
        xy = np.asarray(frame.to_part(normals.position))
        pos = np.zeros(xy.shape[:2] + (3,))
        pos[..., :2] = xy[..., :2]
        o, R = np.zeros(3), np.eye(3)
    slopes = np.ascontiguousarray(slopes)
    want = "reflectance" in spec.families
    refl = np.ascontiguousarray(decoded.reflectance) if want else np.zeros((1, 1))
    mod = np.ascontiguousarray(decoded.modulation) if want else np.zeros((1, 1, 1))
    if mod.ndim != 3 or np.shape(slopes) != (H, W, 2) or np.shape(pos) != (H, W, 3):
        return None                          # not a decoded field's layout: the numpy path says why
    mask, ok = np.empty((H, W), bool), np.empty((H, W), bool)
    A, B, C = np.empty((H, W, 4)), np.empty((H, W, 4)), np.empty((H, W))
    # Row ranges in two threads (the kernel releases the GIL; each pixel's values are its
    # own, so the planes are those of one call, tests/test_speed_equivalence.py).
    from defectkit.geometry import _row_chunks, _run_chunks

    _run_chunks(lambda a, b: nk.feature_camera_planes_rows(a, b, valid, slopes, pos, o, R, refl, mod, want, mask, ok,
                                                           A, B, C), _row_chunks(H, 2))
    gm = grid_map(mask.shape, camera_density((A[..., 3], B[..., 0]), ok), spec.grid_mm)
    if gm.identity:
        return None
    # to_grid's arithmetic on the resampled channels: each value over its weight, NaN
    # where the weight is under the minimum support (a half).
    ra, rb, *rc = resample_weighted(gm, (A, B, C) if want else (A, B), None)[0]
    refl = mod = None
    with np.errstate(invalid="ignore", divide="ignore"):
        w = ra[..., 0]
        gmask = w >= 0.5
        p, q, x, y = ra[..., 1] / w, ra[..., 2] / w, ra[..., 3] / w, rb[..., 0] / w
        for f in (p, q, x, y):
            f[~gmask] = np.nan
        if want:
            refl, mod = rb[..., 2] / rb[..., 1], rc[0] / rb[..., 3]
            refl[~(rb[..., 1] >= 0.5) | ~gmask] = np.nan
            mod[~(rb[..., 3] >= 0.5) | ~gmask] = np.nan
    raw, maps = _maps(np.stack([p, q], -1), gmask, np.stack([x, y], -1), refl, mod, spec)
    return FeatureMaps(maps=maps, raw=raw, mask=gmask, grid=gm)


def _maps(slopes, mask, xy, refl, mod, spec):
    """The maps of one field (camera or canonical grid): what ``feature_maps`` computes."""
    planes = jacobian_planes(xy, mask)                          # once for every map
    density = px_per_mm(planes)                                 # px per mm, likewise
    raw, maps = {}, {}
    fam = set(spec.families)
    need_curv = fam & {"curvature", "ar", "lbp", "glcm", "matched"}
    if "inclination" in fam:
        inc = inclination(slopes, xy=xy, mask=mask, highpass_mm=spec.highpass_mm, jacobian=planes,
                          density=density, deviation_only=True)
        raw["incl_dev"] = inc.deviation_magnitude
    if need_curv:
        # What ``curvature`` derives on each call, once for every scale: its mask (the
        # valid slopes where the footprint is finite), the slope planes and the widths.
        cmask = mask & np.isfinite(xy).all(axis=-1)
        p, q = np.ascontiguousarray(slopes[..., 0]), np.ascontiguousarray(slopes[..., 1])
        # Texture families read only the base scale; every scale only for "curvature".
        for s in (spec.scales_mm if "curvature" in fam else spec.scales_mm[:1]):
            sig_px = float(s * density) if s > 0 and np.isfinite(density) else 0.0
            c = _smoothed_shape_operator(p, q, cmask, planes, sig_px, want=("mean", "curvedness"))
            raw[f"curv_s{_scale_key(s)}"] = c["mean"]
            raw[f"curvedness_s{_scale_key(s)}"] = c["curvedness"]
    base = raw.get(f"curv_s{_scale_key(spec.scales_mm[0])}") if need_curv else None
    if "ar" in fam:
        model = fit_ar(base, mask, max_order=spec.ar_order, kind=spec.ar_kind)
        res = ar_residual(base, model, mask)
        raw["ar_energy"] = local_energy(res, spec.energy_sigma_px)
        raw["contrast"] = local_contrast(base, mask, spec.energy_sigma_px)
    if "reflectance" in fam:
        raw["reflectance"] = np.where(mask, refl, np.nan)
        raw["modulation"] = np.where(mask, mod, np.nan)
    fc, fi, fr = spec.floor_curvature_per_mm, spec.floor_inclination_rad, spec.floor_reflectance
    floors = {"incl_dev": fi, "ar_energy": fc * fc, "contrast": fc, "reflectance": fr, "modulation": fr}
    for k, v in raw.items():
        maps[k] = robust_z(v, mask, floor=floors.get(k, fc))
    if "matched" in fam:
        # Already a z-score against the part's own output (median and MAD), so it is not
        # standardised again. The templates are in mm: the field's pixel size is read from
        # its own density (the canonical grid's, or the camera's with grid_mm=None).
        if np.isfinite(density) and density > 0:
            z = matched_filter_z(base, mask, grid_mm=1.0 / float(density), sigmas_mm=spec.matched_sigmas_mm)
        else:
            z = np.full(mask.shape, np.nan)
        raw["matched"] = maps["matched"] = z
    return raw, maps


@dataclasses.dataclass(frozen=True)
class TileFeatures:
    """One feature vector per tile.

    Attributes
    ----------
    X : (n_tiles, n_features) float64 array
        Finite everywhere: a tile without valid pixels gets zeros and ``valid_fraction`` 0.
    names : tuple of str
    boxes : (n_tiles, 4) int array
        ``(u0, v0, u1, v1)`` camera pixel bounds of each tile.
    grid : (ny, nx)
    valid_fraction : (n_tiles,) array
        Share of each tile's feature-grid pixels that are valid.
    spec : FeatureSpec
    index : (H, W) int array
        The tile of every camera pixel (``features._canonical.tile_layout``: the ragged
        border joins the last row and column, so every pixel lies in one tile).
    tile_area_px : float
        A full tile's area in camera pixels (``tile_px`` squared on the camera grid).
    """

    X: np.ndarray
    names: tuple
    boxes: np.ndarray
    grid: tuple
    valid_fraction: np.ndarray
    spec: FeatureSpec
    index: np.ndarray | None = None
    tile_area_px: float = float("nan")


class _Tiles:
    """Pixels grouped by tile (a tile index of the feature grid), for per-tile reductions
    in one pass each."""

    def __init__(self, index, grid):
        self.index, self.grid = index, grid
        flat = self.index.ravel()
        self.n = self.grid[0] * self.grid[1]
        self.order = np.argsort(flat, kind="stable")
        self.counts = np.bincount(flat, minlength=self.n)
        self.starts = np.concatenate([[0], np.cumsum(self.counts)[:-1]])

    def grouped(self, a):
        return np.asarray(a).ravel()[self.order]

    def sum(self, a):
        return np.add.reduceat(self.grouped(a), self.starts)

    def max(self, a):
        return np.maximum.reduceat(self.grouped(a), self.starts)

    def min(self, a):
        return np.minimum.reduceat(self.grouped(a), self.starts)


def _tile_stats(z, tiles, stats):
    # The map is put in tile order once; every statistic is elementwise on it and then a
    # reduceat, which gives the values of reducing each quantity gathered on its own
    # (elementwise operations commute with the permutation) at one gather instead of six.
    zg = tiles.grouped(z)
    ok = np.isfinite(zg)
    starts = tiles.starts
    cnt = np.add.reduceat(ok.astype(np.float64), starts)
    vz = np.where(ok, zg, 0.0)
    out = {}
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.add.reduceat(vz, starts) / cnt
        for s in stats:
            if s == "mean":
                out[s] = mean
            elif s == "std":
                out[s] = np.sqrt(np.maximum(np.add.reduceat(vz * vz, starts) / cnt - mean * mean, 0.0))
            elif s == "max":
                out[s] = np.maximum.reduceat(np.where(ok, zg, -np.inf), starts)
            elif s == "min":
                out[s] = np.minimum.reduceat(np.where(ok, zg, np.inf), starts)
            elif s == "absmax":
                out[s] = np.maximum.reduceat(np.where(ok, np.abs(zg), -np.inf), starts)
    for s in out:
        out[s] = np.where(cnt > 0, out[s], 0.0)
    return out


def part_reference(X, valid_fraction) -> np.ndarray:
    """The part's own level of each tile feature: the mean over its judged tiles.

    Parameters
    ----------
    X : (n_tiles, n_features) array
    valid_fraction : (n_tiles,) array
        Valid share of each tile's pixels.

    Returns
    -------
    (n_features,) array
        Mean over the tiles at least ``REFERENCE_VALID_FRACTION`` valid, each weighted
        by its valid fraction (over every tile with a valid pixel where none is; zeros
        where no tile has one): the part's texture as its pixels give it. A defect moves
        it by its share of the part's area. The median was measured too: on the
        texture-transfer row (200 + 200 parts) both read the unseen peel without a false
        call, but on small parts (a few tiles, where the median follows a defect tile)
        the mean kept more recall (issue 15's note of stop 18).
    """
    ok = valid_fraction >= REFERENCE_VALID_FRACTION
    if not ok.any():
        ok = valid_fraction > 0
    if not ok.any():
        return np.zeros(X.shape[1])
    w = valid_fraction[ok]
    return (w[:, None] * X[ok]).sum(axis=0) / w.sum()


def tile_features(fmaps: FeatureMaps, *, spec: FeatureSpec | None = None) -> TileFeatures:
    """Per-tile statistics of the maps, LBP histograms and GLCM properties.

    The families of ``spec.relative_to_part`` are returned as differences from the part's
    mean tile (:func:`part_reference`), so they need the whole part's tiles: a window
    of the part would have another reference.
    """
    spec = spec or FeatureSpec()
    t = spec.tile_px
    H, W = fmaps.mask.shape
    if H < t or W < t:
        where = "" if fmaps.grid is None or fmaps.grid.identity else \
            f" (the {spec.grid_mm:g} mm feature grid of a field of {fmaps.grid.footprint_mm:.3g} mm per pixel)"
        raise InputError("spec", "tile_px", f"tiles of {t} px do not fit a {W} x {H} field{where}")
    gm = fmaps.grid if fmaps.grid is not None else grid_map((H, W), float("nan"), None)
    gidx, cidx, grid, boxes = tile_layout(gm, t)
    tiles = _Tiles(gidx, grid)
    tile_area = float(t * t * gm.scale[0] * gm.scale[1])
    cols, names, family = [], [], []

    def add(key, stats, fam_name):
        st = _tile_stats(fmaps.maps[key], tiles, stats)
        for s in stats:
            cols.append(st[s])
            names.append(f"{key}_{s}")
            family.append(fam_name)

    fam = set(spec.families)
    if "inclination" in fam:
        add("incl_dev", ("mean", "max"), "inclination")
    if "curvature" in fam:
        for s in spec.scales_mm:
            add(f"curv_s{_scale_key(s)}", ("min", "max", "std"), "curvature")
            add(f"curvedness_s{_scale_key(s)}", ("max",), "curvature")
    if "ar" in fam:
        add("ar_energy", ("mean", "max"), "ar")
        add("contrast", ("max",), "ar")
    base_key = f"curv_s{_scale_key(spec.scales_mm[0])}"
    if "lbp" in fam:
        h, n = lbp_histograms(fmaps.maps[base_key], fmaps.mask, t, radii=spec.lbp_radii)
        cols += list(h.T)
        names += n
        family += ["lbp"] * len(n)
    if "glcm" in fam:
        r = spec.glcm_range_z
        q = quantize(fmaps.maps[base_key], fmaps.mask, spec.glcm_levels, lo=-r, hi=r)
        # The whole (n_tiles, L, L, nd, na) stack at once: its properties are then a few
        # large matrix products, where one set per offset costs a BLAS call (and its
        # threads' wake-up) per 4096 x 256 product.
        P = glcm_tiles(q, t, spec.glcm_levels, distances=spec.glcm_distances,
                       angles=tuple(np.deg2rad(spec.glcm_angles_deg)))
        props = glcm_properties(P)
        for p in GLCM_PROPERTIES:
            for di, d in enumerate(spec.glcm_distances):
                cols.append(props[p][:, di, :].mean(axis=1))   # mean over angles: rotation-robust
                names.append(f"glcm_{p}_d{d}")
                family.append("glcm")
    if "reflectance" in fam:
        add("reflectance", ("mean", "min"), "reflectance")
        add("modulation", ("mean", "min"), "reflectance")
    if "matched" in fam:
        add("matched", ("max", "mean"), "matched")
    X = np.stack(cols, axis=1) if cols else np.zeros((grid[0] * grid[1], 0))
    X = np.nan_to_num(X, nan=0.0, posinf=0.0, neginf=0.0)
    vf = tiles.sum(fmaps.mask.astype(np.float64)) / tiles.counts
    rel = [i for i, f in enumerate(family) if f in spec.relative_to_part]
    if rel:
        X[:, rel] -= part_reference(X[:, rel], vf)
    return TileFeatures(X=X, names=tuple(names), boxes=boxes, grid=grid, valid_fraction=vf, spec=spec,
                        index=cidx, tile_area_px=tile_area)


def extract(decoded, normals, *, spec: FeatureSpec | None = None) -> TileFeatures:
    """Tile feature matrix of one capture (``feature_maps`` then ``tile_features``)."""
    spec = spec or FeatureSpec()
    return tile_features(feature_maps(decoded, normals, spec=spec), spec=spec)
