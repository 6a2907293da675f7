"""Inline inspection: one capture in, ``pass``, ``fail`` or ``error`` out, within a deadline.

This module orchestrates and nothing more; one inspection passes each stage once, in the
order of the chain:

read -> capture checks (K, zones inside the image, scale, exposure over the part, motion)
-> decode -> decode checks (the screen region's size and spread, signal and focus over the
part) -> normals -> geometry checks -> features (only the families the model's spec names)
-> classify (ONNX tile scores) -> measure (defect regions, depths) -> zones -> verdict,

each timed under its own ``timing_ms`` key. Anything that keeps the part from being judged
gives ``error`` with the reason and its category (:data:`defectkit._errors.CATEGORIES`),
never ``pass``. This module imports no Mitsuba, matplotlib or training code.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
from scipy import ndimage

from . import checks, measure
from ._errors import CannotJudge, DefectkitError, InputError
from ._version import __version__
from .classifiers import default_model_dir, load
from .decoding import NO_SIGNAL, decode
from .features import feature_maps, localised_score_map, tile_features
from .geometry import INLINE_BLOCK_MM, normals_from_decoded
from .io import read_capture
from .zones import default_zones, judge_defect, load_zones, min_judged_fraction, rasterize_zones, zones_sha256

__all__ = ["Verdict", "inspect", "InspectionTimeout", "verdict_json", "capture_sha256"]

VERDICT_FORMAT = "defectkit.verdict/1"
SCALE_MARGIN = checks.SCALE_MARGIN


class InspectionTimeout(DefectkitError):
    """The deadline passed before a verdict."""


@dataclasses.dataclass(frozen=True)
class Verdict:
    """The result of :func:`inspect` (``to_json`` gives the interfaces.md document).

    ``category`` says why a part could not be judged (``error`` only; one of
    :data:`defectkit._errors.CATEGORIES`). ``judged_fraction`` is the share of the part's
    pixels that were judged. ``score_map`` (H, W) holds the per-pixel score (higher = less
    homogeneous, NaN where not judged): the tile's score times the pixel's surface anomaly
    (``features.localised_score_map``), so it falls to the defect's own pixels within a
    tile and never exceeds the tile's score, whose largest is ``score``. It is written by
    ``--score-map``, not into the JSON.
    """

    verdict: str
    reason: str
    score: float
    threshold: float
    defects: list
    zones: list
    timing_ms: dict
    model: dict
    provenance: dict
    capture: str = ""
    score_map: np.ndarray | None = None
    extras: dict = dataclasses.field(default_factory=dict)
    category: str | None = None
    judged_fraction: float | None = None

    def to_json(self) -> dict:
        return {"format": VERDICT_FORMAT, "capture": self.capture, "verdict": self.verdict, "reason": self.reason,
                "category": self.category,
                "score": None if not np.isfinite(self.score) else float(self.score),
                "threshold": float(self.threshold), "defects": self.defects,
                "judged_fraction": None if self.judged_fraction is None else round(float(self.judged_fraction), 5),
                "zones": self.zones, "timing_ms": self.timing_ms, "model": self.model, "provenance": self.provenance}


class _Clock:
    def __init__(self, deadline_ms):
        self.t0 = time.perf_counter()
        self.last = self.t0
        self.deadline = None if deadline_ms is None else self.t0 + deadline_ms / 1e3
        self.ms = {}

    def lap(self, name):
        now = time.perf_counter()
        self.ms[name] = round((now - self.last) * 1e3, 2)
        self.last = now
        if self.deadline is not None and now > self.deadline:
            raise InspectionTimeout(f"timeout after stage '{name}'")

    def total(self):
        self.ms["total"] = round((time.perf_counter() - self.t0) * 1e3, 2)
        return self.ms


def capture_sha256(capture) -> str:
    h = hashlib.sha256(capture.meta.model_dump_json().encode())
    # The buffer itself, not a tobytes() copy of the stack: the same bytes, half the time.
    h.update(memoryview(np.ascontiguousarray(capture.frames)).cast("B"))
    if capture.part_mask is not None:
        h.update(np.packbits(capture.part_mask).tobytes())
    return h.hexdigest()


def _traceability(meta) -> dict:
    """capture.json's part id, time, station, user and description, unchanged (only those given)."""
    out = {"station": meta.station, "part_id": None if meta.part is None else meta.part.id,
           "captured_at": meta.captured_at, "user": meta.user, "description": meta.description}
    return {k: v for k, v in out.items() if v is not None}


def _read_part_mask(part_mask):
    """An (H, W) array, or a PNG path (nonzero on the part), or None."""
    if part_mask is None or hasattr(part_mask, "shape"):
        return part_mask, "part_mask"
    m = cv2.imread(str(part_mask), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise DefectkitError(f"{part_mask}: cannot be read as a grey image")
    return m > 0, str(part_mask)


def _without_hole_rims(fm, spec, nf):
    """The feature maps with the smoothed curvature (scales above 0) dropped (NaN) within
    its kernel's reach of an interior hole of the features' mask (``whole_support``).

    Beside an undecodable pocket the smoothing averages one side's texture and the map
    reads curvature the surface lacks (at the 1.2 mm scale, 0.9-2.1 robust z became
    5.0-7.1 at the rims of 1.4 mm pockets and lifted good tiles from 0.04 to 0.37 over a
    0.358 threshold, issue 17); the tiles there are judged on what was measured, the
    unsmoothed maps and the other families. Returns ``fm`` itself where the mask has no
    interior hole.
    """
    from .features._curvature import whole_support

    scales = [s for s in spec.scales_mm if s > 0] if "curvature" in spec.families else []
    if not scales:
        return fm
    mask = fm.mask
    if fm.grid is not None and fm.grid.grid_mm is not None:
        density = 1.0 / fm.grid.grid_mm             # the canonical grid's pixels are grid_mm on the part
    else:
        from .features._canonical import camera_density

        density = camera_density(nf.frame.to_part(nf.position)[..., :2], mask)
    maps, raw = dict(fm.maps), dict(fm.raw)
    changed = False
    for sc in scales:
        keep = whole_support(mask, sc * density)
        if keep.all():
            continue                                 # no interior hole its kernel would notice
        changed = True
        for key in (f"curv_s{sc:g}", f"curvedness_s{sc:g}"):
            for d in (maps, raw):
                if key in d:
                    d[key] = np.where(keep, d[key], np.nan)
    return dataclasses.replace(fm, maps=maps, raw=raw) if changed else fm


def _judged_tiles(tf, part, valid, card):
    """Tiles with enough decoded pixels of the part to be judged, and the part's slivers.

    A tile is judged when its decoded share of the part's pixels in it reaches the card's
    ``min_valid_fraction`` (a tile on the part's edge is judged on its part pixels; the
    background beside it does not count against it) and it holds at least a tenth of a
    full tile's pixels. A sliver is a tile that decodes as well but holds fewer part
    pixels than that (the part's rim crossing a tile's corner): its own statistics are
    those of almost nothing, so it takes its neighbours' verdict (:func:`_slivers_join`).

    Returns (judged, sliver), two (n_tiles,) bool arrays.
    """
    n = tf.grid[0] * tf.grid[1]
    # One bincount of each pixel's (tile, class) with class 0 off the part, 1 on it but
    # not decoded, 2 decoded: both per-tile counts from one pass, as exact integers.
    part = np.asarray(part, bool)
    key = tf.index.ravel() * 3 + part.ravel() + (part & valid).ravel()
    c = np.bincount(key, minlength=3 * n).reshape(n, 3).astype(np.float64)
    part_px, good_px = c[:, 1] + c[:, 2], c[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(part_px > 0, good_px / part_px, 0.0)
    decodes = (share >= card.min_valid_fraction) & (good_px > 0)
    enough = good_px >= 0.1 * tf.tile_area_px
    return decodes & enough, decodes & ~enough


def _slivers_join(score, cls, sliver, grid):
    """Each sliver tile takes the largest score (and its class) among its judged 8-neighbours,
    as the frame's ragged border joins the last tiles; NaN where no neighbour is judged.

    A part's rim crosses tiles wherever it lies, so some tile always holds a sliver of
    it; leaving those unjudged would make a part "not inspectable" by where the camera's
    tile lattice happens to fall.
    """
    if not sliver.any():
        return score, cls
    ny, nx = grid
    s = np.where(np.isnan(score), -np.inf, score).reshape(ny, nx)
    pad = np.pad(s, 1, constant_values=-np.inf)
    idx = np.pad(np.arange(ny * nx).reshape(ny, nx), 1, constant_values=-1)
    best, arg = np.full((ny, nx), -np.inf), np.full((ny, nx), -1)
    for dv in (0, 1, 2):
        for du in (0, 1, 2):
            if dv == du == 1:
                continue
            nb = pad[dv:dv + ny, du:du + nx]
            take = nb > best
            best, arg = np.where(take, nb, best), np.where(take, idx[dv:dv + ny, du:du + nx], arg)
    best, arg = best.ravel(), arg.ravel()
    join = sliver & (best > -np.inf)             # a judged neighbour, +inf (out of range) included
    score, cls = score.copy(), cls.copy()
    score[join] = best[join]
    cls[join] = cls[arg[join]]
    return score, cls


def inspect(capture, *, model=None, zones=None, part_mask=None, deadline_ms: float | None = None) -> Verdict:
    """Judge one capture.

    Parameters
    ----------
    capture : Capture or path
        A capture (from files or built in memory at a station) or its folder.
    model : OnnxModel, path or None
        The classifier; the shipped ``defectkit.models/default`` when None.
    zones : ZonesFile, path or None
        Aesthetic zones; without them the field is one class-A zone tolerating no defect.
    part_mask : (H, W) bool array or path to a PNG, optional
        The part's pixels (nonzero on the part); it wins over the capture's own
        ``part.mask`` (``Capture.part_mask``). Without either the part is what decodes,
        with its interior holes filled. ``provenance.part_mask`` says which: ``option``,
        ``capture`` or ``automatic``. Health (``provenance.health``), coverage and
        ``judged_fraction`` count the part's pixels only; where the part is known before
        decoding and a check refuses before the decode (the model's scale, exposure,
        motion), its health is measured from the frames (``checks.frame_health``), so
        the refusal still reports it; otherwise the decode's figures are reported.
        Part pixels without any signal (dust, a dead area) are unjudged, not defects:
        ``judged_fraction`` and each zone's share leave them out, and
        ``provenance.unjudged`` counts them.
    deadline_ms : float, optional
        Give ``error: timeout`` rather than a late answer.

    Returns
    -------
    Verdict
        ``pass`` or ``fail`` with the defects; ``error`` with the reason and its category
        when the part could not be judged, including when a zone judged less than its
        ``min_judged_fraction`` of the part (``defectkit.zones``).
    """
    clock = _Clock(deadline_ms)
    run = {"path": "", "threshold": float("nan"), "model": {"name": None, "sha256": None},
           "prov": {"defectkit": __version__,
                    "time": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}}
    try:
        return _inspect(capture, model, zones, part_mask, clock, run)
    except InspectionTimeout as exc:
        return _error(f"timeout: {exc}", "timeout", clock, run)
    except CannotJudge as exc:
        return _error(str(exc), exc.category, clock, run, run.get("score_map"), run.get("judged_fraction"))
    except DefectkitError as exc:
        return _error(str(exc), "input", clock, run)
    except MemoryError:
        return _error("out of memory", "memory", clock, run)
    except Exception as exc:  # a stage failing unexpectedly must never read as pass
        return _error(f"internal error in inspection: {type(exc).__name__}: {' '.join(str(exc).split())}",
                      "internal", clock, run)


def _inspect(capture, model, zones, part_mask, clock, run) -> Verdict:
    prov = run["prov"]
    if not hasattr(capture, "frames"):
        run["path"] = str(capture)
        capture = read_capture(capture)
    else:
        run["path"] = capture.path or ""
    # The hash in a thread beside the chain (hashlib releases the GIL on large buffers):
    # 33 ms of a 1 MP stack that no stage waits for; the verdict does (_hash_done), and
    # its key keeps its place in the provenance.
    prov["capture_sha256"] = None
    pool = ThreadPoolExecutor(max_workers=1)
    run["sha256"] = pool.submit(capture_sha256, capture)
    pool.shutdown(wait=False)
    prov.update(_traceability(capture.meta))
    mdl = model if hasattr(model, "score") else load(model if model is not None else default_model_dir())
    run["model"] = {"name": mdl.card.name, "sha256": mdl.sha256}
    run["threshold"] = threshold = float(mdl.card.threshold)
    # zones_sha256: of the file's bytes, of an in-memory document's canonical JSON, None
    # for the default zone (provenance "zones" says which).
    if zones is None:
        zf, prov["zones"], prov["zones_sha256"], zsrc = default_zones(), "default", None, "zones"
    elif hasattr(zones, "zones"):
        zf, prov["zones"], prov["zones_sha256"], zsrc = zones, "in memory", zones_sha256(zones), "zones"
    else:
        zf, prov["zones"], zsrc = load_zones(zones), str(zones), str(zones)
        prov["zones_sha256"] = zones_sha256(zf, zones)
    given_mask, mask_source = _read_part_mask(part_mask)
    mask_kind = "option"
    if capture.part_mask is None and capture.meta.part is not None and capture.meta.part.mask is not None:
        raise InputError(run["path"] or "capture", "part.mask",
                         f"names {capture.meta.part.mask} but the capture holds no part mask (Capture(part_mask=...))")
    if given_mask is None and capture.part_mask is not None:
        given_mask, mask_source, mask_kind = capture.part_mask, "part.mask", "capture"
    prov["part_mask"] = "automatic" if given_mask is None else mask_kind
    clock.lap("read")

    checks.check_camera(capture)
    zlab, zlist = rasterize_zones(zf, capture, source=zsrc)
    footprint = checks.prior_footprint_mm(capture)
    prov["pixel_footprint_mm"] = round(footprint, 6)
    known = np.asarray(given_mask, bool) if given_mask is not None and np.shape(given_mask) == capture.shape \
        else None
    try:
        checks.check_scale(mdl.card, footprint)
        checks.check_frames(capture, known)
    except CannotJudge:
        # The part is known before decoding: its health is reported even when a check
        # here refuses (the model's scale, exposure, motion) before the decode would
        # measure it. Only then: a capture that goes on gets the decode's figures, and
        # the scale check needs none, so a refusal costs no fit of the stack.
        if known is not None:
            prov["health"] = checks.frame_health(capture, known)
        raise
    clock.lap("checks")

    dec = decode(capture)
    clock.lap("decode")
    part, prov["part_mask"] = checks.part_mask(dec, given_mask, source=mask_source, kind=mask_kind)
    prov["health"] = checks.decoded_health(dec, part)
    checks.check_screen_region(capture, dec, part if given_mask is not None else None)
    checks.check_decoded(dec, part)
    clock.lap("decode_checks")

    nf = normals_from_decoded(capture, dec, coarse_block_mm=INLINE_BLOCK_MM)
    prov["normals"] = {"refinement": f"blocks of {nf.block_px} px ({INLINE_BLOCK_MM:g} mm)" if nf.block_px > 1
                       else "full resolution", "iterations": nf.iterations,
                       "final_change_mm": float(nf.final_change_mm)}
    clock.lap("normals")
    checks.check_normals(nf)
    clock.lap("geometry_checks")

    spec = mdl.spec
    fm = _without_hole_rims(feature_maps(dec, dataclasses.replace(nf, valid=nf.valid & checks.part_core(part)),
                                         spec=spec), spec, nf)
    tf = tile_features(fm, spec=spec)
    mdl.check_names(tf.names)
    clock.lap("features")

    # The fitted-range guard applies to tiles whose statistics rest on at least half a tile
    # of pixels: a sliver of the part's rim in a corner tile has extreme statistics of
    # nothing, not a defect.
    # A tile's camera pixel count is its box's area (tile boxes partition the frame).
    tile_px = (tf.boxes[:, 2] - tf.boxes[:, 0]) * (tf.boxes[:, 3] - tf.boxes[:, 1])
    full = tf.valid_fraction * tile_px >= 0.5 * tf.tile_area_px
    score, cls = mdl.classify(tf.X, guard=full)
    judged_t, sliver_t = _judged_tiles(tf, part, nf.valid, mdl.card)
    # The part's score is its largest tile's, and the largest of n grows with n: the
    # threshold is the card's for this part's count of tiles (ModelCard.threshold_at), counted
    # as the law was fitted (tiles at least min_valid_fraction valid, training.part_score);
    # the rim tiles judged on their part pixels alone do not add to it.
    prov["judged_tiles"] = n_judged = int(np.sum(judged_t & (tf.valid_fraction >= mdl.card.min_valid_fraction)))
    run["threshold"] = threshold = mdl.card.threshold_at(n_judged)
    score, cls = _slivers_join(np.where(judged_t, score, np.nan), np.asarray(cls), sliver_t & ~judged_t, tf.grid)
    # Where no light comes back at all (dust on the optics, a dead area of the sensor, a
    # shadow) the capture holds nothing of the surface: unjudged, not a defect, and it
    # counts against the part's judged share (zone rules: coverage). Pixels that return
    # light without a fringe (scattered by a scratch, a pore) are evidence, and stay
    # judged as the pockets measure.scatter_regions reports.
    dark = part & (dec.reason == NO_SIGNAL)
    tmap = np.where(part & ~dark, score[tf.index], np.nan)
    judged = ~np.isnan(tmap)            # +inf: a tile beyond the model's fitted range, judged a defect
    top = float(np.nanmax(tmap)) if judged.any() else float("nan")
    # Within a tile the map falls to the defect's own pixels; it never rises above its tile
    # (the verdict's score and every decision stay the tiles').
    smap = run["score_map"] = localised_score_map(tmap, fm)
    del tmap
    judged_fraction = run["judged_fraction"] = float(judged.sum() / part.sum())
    prov["unjudged"] = _unjudged(part, judged, dark)
    clock.lap("classify")

    tile_score = np.nan_to_num(score, nan=-np.inf)
    # Footprints on demand, per window (measure.Footprints): a good part costs the measure
    # stage nothing, a defect its own window.
    area = measure.Footprints(nf)
    if np.any(tile_score > threshold) or (part & judged & ~nf.valid).any():
        regions = measure.defect_regions(threshold, tf, tile_score, cls, fm, nf, area)
        regions += measure.scatter_regions(part & judged, nf, area)
        # One physical defect, one record: regions whose measured extents touch are
        # joined, and each is measured from its height profile (measure.measure_regions).
        regions = measure.measure_regions(regions, nf, area)
    else:
        regions = []
    curv_key = next((k for k in fm.raw if k.startswith("curv_s")), None)
    in_zone = [zlab == zi for zi in range(len(zlist))]       # once: defects and zones both use them
    defects = []
    for i, r in enumerate(regions, start=1):
        cu, cv = r["centroid_px"]
        zi = int(zlab[min(int(round(cv)), zlab.shape[0] - 1), min(int(round(cu)), zlab.shape[1] - 1)])
        prof = r["profile"]
        depth = None if prof is None else prof["depth_um"]
        contrast = None if curv_key is None else measure.region_curvature_contrast(fm, curv_key, r["region"],
                                                                                   in_zone[zi])
        defects.append({"id": i, "class": r["class"], "score": r["score"],
                        "centroid_px": [round(cu, 2), round(cv, 2)],
                        "centroid_mm": None if r["centroid_mm"] is None else [round(x, 4) for x in r["centroid_mm"]],
                        "bbox_px": r["bbox_px"], "area_px": r["area_px"],
                        "area_mm2": None if r["area_mm2"] is None else round(r["area_mm2"], 4),
                        "depth_um": None if depth is None else round(depth, 3),
                        "curvature_contrast": None if contrast is None else round(contrast, 2),
                        **_extent_fields(r),
                        "zone": zlist[zi].name, "_zone_index": zi})
    clock.lap("measure")

    zones_out, unjudged = [], []
    for zi, z in enumerate(zlist):
        zpart = part & in_zone[zi]
        share = float(judged[zpart].mean()) if zpart.any() else None
        need = min_judged_fraction(z)
        if share is not None and share < need:
            unjudged.append(f"zone {z.name} judged {100 * share:.1f} % of its part (needs {100 * need:g} %)")
        ds = [d for d in defects if d["_zone_index"] == zi]
        rules = z.rules
        crowd = False
        if rules.max_defects_per_100cm2 is not None and ds:
            zmm2 = float(np.nansum(area.whole()[in_zone[zi] & nf.valid]))
            crowd = len(ds) / max(zmm2 / 1e4, 1e-12) > rules.max_defects_per_100cm2
        for d in ds:
            sev, why = judge_defect(d, rules)
            if crowd:
                sev, why = "reject", f"more than {rules.max_defects_per_100cm2:g} defects per 100 cm²"
            d["severity"], d["why"] = sev, why
        zones_out.append({"name": z.name, "class": z.cls, "judged_fraction": None if share is None else round(share, 5),
                          "verdict": "fail" if any(d["severity"] == "reject" for d in ds) else "pass",
                          "defects": [d["id"] for d in ds]})
    for d in defects:
        del d["_zone_index"]
    clock.lap("zones")

    rejected = [d for d in defects if d["severity"] == "reject"]
    extras = {"decoded": dec, "normals": nf, "features": fm, "zone_label": zlab, "zones": zlist, "part": part}
    if unjudged and not rejected:
        # A defect found is a fail whatever else went unjudged; without one, a part with a
        # zone judged too thinly cannot pass.
        raise CannotJudge("coverage", "not inspectable: " + "; ".join(unjudged))
    verdict = "fail" if rejected else "pass"
    reason = "; ".join(f"defect {d['id']} ({d['class']}) in zone {d['zone']}: {d['why']}" for d in rejected) \
        if rejected else (f"{len(defects)} defect(s), all tolerated by their zones" if defects else "no defect found")
    u = prov["unjudged"]
    if not rejected and u["share"] > 0:
        # Unjudged area is never passed silently: a pass says how much of the part it
        # could not see (the zones' coverage rules bound it).
        reason += f"; {100 * u['share']:.2f} % of the part unjudged" + (
            f" ({u['no_signal_areas']} area(s) without signal, {100 * u['no_signal_share']:.2f} %)"
            if u["no_signal_areas"] else "")
    _hash_done(run)
    return Verdict(verdict, reason, top, threshold, defects, zones_out, clock.total(), run["model"], prov,
                   run["path"], smap, extras, None, judged_fraction)


def _hash_done(run) -> None:
    """The capture's SHA-256 into the provenance, once its thread has finished (a hash
    that failed raises here, as it would have where it was computed inline)."""
    fut = run.pop("sha256", None)
    if fut is not None:
        run["prov"]["capture_sha256"] = fut.result()


def _unjudged(part, judged, dark) -> dict:
    """What of the part went unjudged, for ``provenance.unjudged``: its share of the part,
    and the share and number of connected areas without signal (``dark``) inside it."""
    n_part = max(int(part.sum()), 1)
    n_dark = int(dark.sum())
    areas = int(ndimage.label(dark, structure=np.ones((3, 3), bool))[1]) if n_dark else 0
    return {"share": round(float(1.0 - judged.sum() / n_part), 6), "no_signal_share": round(n_dark / n_part, 6),
            "no_signal_areas": areas}


def _extent_fields(r) -> dict:
    """``length_mm`` and ``width_mm`` of a scratch: its measured extent along and across
    (measure.measure_regions), mm."""
    if r["class"] != "scratch" or r.get("length_mm") is None:
        return {}
    return {"length_mm": round(r["length_mm"], 3), "width_mm": round(r["width_mm"], 3)}


def _error(reason, category, clock, run, smap=None, judged_fraction=None) -> Verdict:
    try:
        _hash_done(run)
    except Exception:               # the refusal stands; the hash is then unknown
        pass
    thr = run["threshold"]
    return Verdict("error", reason, float("nan"), thr if np.isfinite(thr) else float("nan"), [], [],
                   clock.total(), run["model"], run["prov"], run["path"], smap, {}, category, judged_fraction)


def verdict_json(v: Verdict) -> str:
    def clean(o):
        if isinstance(o, float) and not np.isfinite(o):
            return None
        if isinstance(o, dict):
            return {k: clean(x) for k, x in o.items()}
        if isinstance(o, list):
            return [clean(x) for x in o]
        if isinstance(o, (np.floating, np.integer)):
            return clean(o.item())
        return o

    return json.dumps(clean(v.to_json()), indent=1)
