"""Inline inspection: one capture in, ``pass``, ``fail`` or ``error`` out, within a deadline.

read -> capture health -> decode -> normals -> features (only the families the model's
spec names) -> tile scores (ONNX) -> defect regions (with a local reconstruction for the
depth) -> zones -> verdict, timed per stage. Anything that keeps the part from being
judged gives ``error`` with the reason, never ``pass``. This module imports no Mitsuba,
matplotlib or training code.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import time

import numpy as np

from ._errors import DefectkitError, InputError

__all__ = ["Verdict", "inspect", "InspectionTimeout"]

VERDICT_FORMAT = "defectkit.verdict/1"
_DARK_CLASSES = {"dent", "crater", "pore", "scratch"}


class InspectionTimeout(DefectkitError):
    """The deadline passed before a verdict."""


@dataclasses.dataclass(frozen=True)
class Verdict:
    """The result of :func:`inspect` (``to_json`` gives the interfaces.md document).

    ``score_map`` (H, W) holds the per-pixel score (higher = less homogeneous, NaN where
    not judged); it is written by ``--score-map``, not into the JSON.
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

    def to_json(self) -> dict:
        return {"format": VERDICT_FORMAT, "capture": self.capture, "verdict": self.verdict, "reason": self.reason,
                "score": None if not np.isfinite(self.score) else float(self.score),
                "threshold": float(self.threshold), "defects": self.defects, "zones": self.zones,
                "timing_ms": self.timing_ms, "model": self.model, "provenance": self.provenance}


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
    h.update(np.ascontiguousarray(capture.frames).tobytes())
    return h.hexdigest()


def _motion_px(capture) -> float:
    """Largest significant image shift (px) between the mean images of the phase groups.

    Every period of every axis shows the same part at the same mean level (the fringe
    offset), so their mean images must coincide; a camera or part that moved between
    groups shifts them. The global translation is the least-squares (Lucas-Kanade) fit of
    ``A_j - A_0 = grad A_0 . d`` over the field; it counts only when it exceeds five times
    its own standard error, so a field without structure is never called moving.
    """
    groups = {}
    for i, e in enumerate(capture.sequence):
        if e.type == "phase":
            groups.setdefault((e.axis, e.period_px), []).append(i)
    if len(groups) < 2:
        return 0.0
    means = [capture.frames[idx].astype(np.float64).mean(axis=0) for idx in groups.values()]
    ref = means[0]
    if min(ref.shape) < 8:
        return 0.0
    gy, gx = np.gradient(ref)
    core = (slice(2, -2), slice(2, -2))
    gx, gy = gx[core], gy[core]
    M = np.array([[np.sum(gx * gx), np.sum(gx * gy)], [np.sum(gx * gy), np.sum(gy * gy)]])
    if np.linalg.det(M) <= 1e-9 * (np.trace(M) ** 2 + 1e-300):
        return 0.0
    Minv = np.linalg.inv(M)
    worst = 0.0
    for m in means[1:]:
        diff = (m - ref)[core]
        b = np.array([np.sum(gx * diff), np.sum(gy * diff)])
        d = Minv @ b
        resid = diff - gx * d[0] - gy * d[1]
        s2 = np.mean(resid * resid)
        se = np.sqrt(np.maximum(np.diag(Minv) * s2, 0.0))
        if np.all(np.isfinite(d)) and np.any(np.abs(d) > 5 * se):
            worst = max(worst, float(np.hypot(*d)))
    return worst


def _health(capture, dec) -> str | None:
    """Why the capture cannot be judged, or None: exposure, focus, motion."""
    clipped = np.mean(capture.frames.max(axis=0) >= capture.saturation_dn)
    if clipped > 0.5:
        return f"over-exposed: {100 * clipped:.0f} % of pixels clip"
    if dec.info.get("axes") is None:
        return "nothing decoded"
    if np.mean(dec.reason == 1) > 0.8:
        return "under-exposed: most pixels have no signal"
    mod = dec.modulation
    lit = dec.reason != 1
    if np.isfinite(mod).any() and lit.any():
        med = np.nanmedian(mod[lit])
        if np.isfinite(med) and med < 0.05:
            return f"out of focus or diffuse: fine fringes lost (B/A {med:.3f})"
    if np.mean(dec.reason[lit] == 4) > 0.25:
        return "motion or vibration between frames: fringe orders disagree between periods"
    shift = _motion_px(capture)
    if shift > 0.5:
        return f"motion between frames: the periods' mean images are {shift:.1f} px apart"
    return None


def _defect_regions(thr, tf, fm, nf, tile_cls):
    """Connected regions of tiles above threshold, refined to pixels by the curvature map."""
    from scipy import ndimage

    ny, nx = tf.grid
    above = (tile_cls["score"] > thr).reshape(ny, nx)
    lab, n = ndimage.label(above, structure=np.ones((3, 3), bool))
    out = []
    z = None
    for key in fm.maps:
        if key.startswith("curv_s"):
            z = fm.maps[key]
            break
    if z is None:
        z = next(iter(fm.maps.values()))
    px_area_mm2 = _pixel_area(nf)
    for k in range(1, n + 1):
        tiles = np.flatnonzero(lab.ravel() == k)
        region = np.zeros(nf.valid.shape, bool)
        for i in tiles:
            u0, v0, u1, v1 = tf.boxes[i]
            region[v0:v1, u0:u1] = True
        region &= nf.valid
        if not region.any():
            continue
        az = np.where(region, np.abs(np.nan_to_num(z)), 0.0)
        core = region & (az > 3.0)
        if not core.any():
            core = region & (az >= np.max(az) * 0.5)
        w = az * core
        vv, uu = np.nonzero(core)
        ww = w[vv, uu]
        cu, cv = float(np.sum(uu * ww) / np.sum(ww)), float(np.sum(vv * ww) / np.sum(ww))
        best = tiles[np.argmax(tile_cls["score"][tiles])]
        cls = str(tile_cls["cls"][best])
        area_mm2 = float(np.nansum(px_area_mm2[core]))
        out.append({"region": core, "tiles": tiles, "centroid_px": [cu, cv],
                    "bbox_px": [int(uu.min()), int(vv.min()), int(uu.max()) + 1, int(vv.max()) + 1],
                    "area_px": int(core.sum()), "area_mm2": area_mm2 if np.isfinite(area_mm2) else None,
                    "score": float(tile_cls["score"][tiles].max()), "class": cls})
    return out


def local_depth_um(nf, region, cls: str, *, margin_px: int = 6) -> float | None:
    """Defect depth (µm, positive for dents, negative for bumps) from a local reconstruction.

    The slopes in a window around the region (its box grown by ``margin_px`` and by its own
    size) are integrated with their true footprint; a quadratic fitted to the window's
    border, outside the region, is the nominal surface; the extreme of the difference inside
    the region is the depth.
    """
    from scipy import ndimage

    from .geometry import footprint_gradients
    from .reconstruct import integrate

    vv, uu = np.nonzero(region)
    if vv.size == 0:
        return None
    H, W = region.shape
    grow = max(margin_px, int(0.75 * max(np.ptp(vv), np.ptp(uu))))
    v0, v1 = max(0, vv.min() - grow), min(H, vv.max() + grow + 1)
    u0, u1 = max(0, uu.min() - grow), min(W, uu.max() + grow + 1)
    win = (slice(v0, v1), slice(u0, u1))
    valid = nf.valid[win]
    xy = nf.frame.to_part(nf.position[win])[..., :2]
    gu, gv = footprint_gradients(nf.slopes[win], xy, valid)
    ok = valid & np.isfinite(gu) & np.isfinite(gv)
    if ok.sum() < 20:
        return None
    h = integrate(gu, gv, ok, method="lsq")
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
    if cls in _DARK_CLASSES:
        return -lo * 1e3
    if cls in ("bump", "inclusion", "sag"):
        return -hi * 1e3
    return -lo * 1e3 if abs(lo) >= abs(hi) else -hi * 1e3


#: How far (as a factor) a capture's pixel footprint may lie outside the range a model
#: was fitted on: tiles and filter widths are counted in pixels, so a model at another
#: scale sees other features; 1.5 spans the scale spread of one station's parts.
SCALE_MARGIN = 1.5


def _scale_mismatch(card, nf) -> str | None:
    """Why a model cannot judge this capture's scale, or None (also for cards without one)."""
    if card.pixel_mm is None:
        return None
    from .geometry import pixel_footprint_mm

    fp = pixel_footprint_mm(nf)
    lo, hi = card.pixel_mm
    if lo / SCALE_MARGIN <= fp <= hi * SCALE_MARGIN:
        return None
    return (f"model '{card.name}' was fitted at {lo:.3g}-{hi:.3g} mm per pixel; this capture's pixel footprint is "
            f"{fp:.3g} mm (outside x{SCALE_MARGIN:g}): train or teach a model at this scale")


def inspect(capture, *, model=None, zones=None, deadline_ms: float | None = None,
            min_inspectable: float = 0.5) -> Verdict:
    """Judge one capture.

    Parameters
    ----------
    capture : Capture or path
        A capture (from files or built in memory at a station) or its folder.
    model : OnnxModel, path or None
        The classifier; the shipped ``defectkit.models/default`` when None.
    zones : ZonesFile, path or None
        Aesthetic zones; without them the field is one class-A zone tolerating no defect.
    deadline_ms : float, optional
        Give ``error: timeout`` rather than a late answer.
    min_inspectable : float
        Least fraction of the field that must be judged; below it: ``error: not inspectable``.
    """
    clock = _Clock(deadline_ms)
    path = ""
    prov = {"defectkit": _version(), "time": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
    model_info = {"name": None, "sha256": None}
    threshold = float("nan")
    try:
        from .io import read_capture

        if not hasattr(capture, "frames"):
            path = str(capture)
            capture = read_capture(capture)
        else:
            path = capture.path or ""
        prov["capture_sha256"] = capture_sha256(capture)
        if capture.meta.station:
            prov["station"] = capture.meta.station
        clock.lap("read")
        from .classifiers import default_model_dir, load

        mdl = model if hasattr(model, "score") else load(model if model is not None else default_model_dir())
        model_info = {"name": mdl.card.name, "sha256": mdl.sha256}
        threshold = float(mdl.card.threshold)
        from .zones import default_zones, load_zones, rasterize_zones

        zf = default_zones() if zones is None else (zones if hasattr(zones, "zones") else load_zones(zones))
        if capture.prior is None:
            raise InputError(path or "capture", "prior", "missing: normals need a prior (plane or point)")
        from .decoding import decode

        dec = decode(capture)
        clock.lap("decode")
        why = _health(capture, dec)
        if why:
            return _error(why, path, threshold, clock, model_info, prov)
        if dec.valid.mean() < min_inspectable:
            return _error(f"not inspectable: only {100 * dec.valid.mean():.0f} % of the field decoded "
                          f"(need {100 * min_inspectable:.0f} %)", path, threshold, clock, model_info, prov)
        from .geometry import normals_from_decoded

        nf = normals_from_decoded(capture, dec)
        clock.lap("normals")
        why = _scale_mismatch(mdl.card, nf)
        if why:
            return _error(why, path, threshold, clock, model_info, prov)
        from .features import feature_maps, tile_features

        spec = mdl.spec
        fm = feature_maps(dec, nf, spec=spec)
        tf = tile_features(fm, spec=spec)
        mdl.check_names(tf.names)
        clock.lap("features")
        score, cls = mdl.classify(tf.X)
        judged = tf.valid_fraction >= mdl.card.min_valid_fraction
        score = np.where(judged, score, np.nan)
        t = spec.tile_px
        ny, nx = tf.grid
        smap = np.full(nf.valid.shape, np.nan)
        smap[:ny * t, :nx * t] = np.repeat(np.repeat(score.reshape(ny, nx), t, 0), t, 1)
        smap[~nf.valid] = np.nan
        if np.isfinite(smap).mean() < min_inspectable:
            return _error(f"not inspectable: only {100 * np.isfinite(smap).mean():.0f} % of the field judged",
                          path, threshold, clock, model_info, prov, smap)
        clock.lap("classify")
        regions = _defect_regions(threshold, tf, fm, nf, {"score": np.nan_to_num(score, nan=-np.inf), "cls": cls})
        zlab, zlist = rasterize_zones(zf, capture)
        defects, zone_defects = [], {i: [] for i in range(len(zlist))}
        curv_key = next((k for k in fm.raw if k.startswith("curv_s")), None)
        for i, r in enumerate(regions, start=1):
            cu, cv = r["centroid_px"]
            zi = int(zlab[min(int(round(cv)), zlab.shape[0] - 1), min(int(round(cu)), zlab.shape[1] - 1)])
            depth = local_depth_um(nf, r["region"], r["class"])
            contrast = None
            if curv_key is not None:
                zmask = (zlab == zi) & nf.valid & ~r["region"]
                good_rms = float(np.nanstd(fm.raw[curv_key][zmask])) if zmask.any() else float("nan")
                peak = float(np.nanmax(np.abs(fm.raw[curv_key][r["region"]])))
                contrast = peak / good_rms if good_rms > 0 else None
            d = {"id": i, "class": r["class"], "score": r["score"], "centroid_px": [round(cu, 2), round(cv, 2)],
                 "bbox_px": r["bbox_px"], "area_px": r["area_px"],
                 "area_mm2": None if r["area_mm2"] is None else round(r["area_mm2"], 4),
                 "depth_um": None if depth is None else round(depth, 3),
                 "curvature_contrast": None if contrast is None else round(contrast, 2),
                 "zone": zlist[zi].name}
            defects.append(d)
            zone_defects[zi].append(d)
        from .zones import judge_defect

        zones_out = []
        for zi, z in enumerate(zlist):
            ds = zone_defects[zi]
            rules = z.rules
            crowd = False
            if rules.max_defects_per_100cm2 is not None and ds:
                zmm2 = float(np.nansum(_pixel_area(nf)[(zlab == zi) & nf.valid]))
                crowd = len(ds) / max(zmm2 / 1e4, 1e-12) > rules.max_defects_per_100cm2
            for d in ds:
                sev, why = judge_defect(d, rules)
                if crowd:
                    sev, why = "reject", f"more than {rules.max_defects_per_100cm2:g} defects per 100 cm²"
                d["severity"], d["why"] = sev, why
            zones_out.append({"name": z.name, "class": z.cls,
                              "verdict": "fail" if any(d["severity"] == "reject" for d in ds) else "pass",
                              "defects": [d["id"] for d in ds]})
        clock.lap("zones")
        rejected = [d for d in defects if d["severity"] == "reject"]
        top = float(np.nanmax(smap)) if np.isfinite(smap).any() else float("nan")
        verdict = "fail" if rejected else "pass"
        reason = "; ".join(f"defect {d['id']} ({d['class']}) in zone {d['zone']}: {d['why']}" for d in rejected) \
            if rejected else (f"{len(defects)} defect(s), all tolerated by their zones" if defects else "no defect found")
        return Verdict(verdict, reason, top, threshold, defects, zones_out, clock.total(), model_info, prov, path, smap,
                       {"decoded": dec, "normals": nf, "features": fm, "zone_label": zlab, "zones": zlist})
    except InspectionTimeout as exc:
        return _error(f"timeout: {exc}", path, threshold, clock, model_info, prov)
    except DefectkitError as exc:
        return _error(str(exc), path, threshold, clock, model_info, prov)
    except MemoryError:
        return _error("out of memory", path, threshold, clock, model_info, prov)
    except Exception as exc:  # a stage failing unexpectedly must never read as pass
        return _error(f"internal error in inspection: {type(exc).__name__}: {' '.join(str(exc).split())}", path,
                      threshold, clock, model_info, prov)


def _pixel_area(nf):
    """Each valid pixel's footprint on the part, mm²."""
    from ._grid import grid_jacobian, pixel_area_mm2

    xy = nf.frame.to_part(nf.position)[..., :2]
    return pixel_area_mm2(grid_jacobian(np.where(nf.valid[..., None], xy, np.nan)))


def _error(reason, path, threshold, clock, model_info, prov, smap=None) -> Verdict:
    return Verdict("error", reason, float("nan"), threshold if np.isfinite(threshold) else float("nan"), [], [],
                   clock.total(), model_info, prov, path, smap)


def _version() -> str:
    from . import __version__

    return __version__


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
