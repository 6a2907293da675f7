"""Aesthetic zones: a defect is judged by where it lies, as the customer would (seed §4.1).

A zones file (JSON, validated with ``extra="forbid"``) lists zones as polygons in part
coordinates (mm on the prior plane), in image pixels, or a mask image; each has a class
(A visible, B, C hidden, ...) and acceptance rules; a default zone covers the rest.
Polygons in mm are carried into the image through the capture's geometry (prior plane ->
camera -> lens distortion), so the customer's drawing lands where the part is.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Optional

import cv2
import numpy as np
from pydantic import ConfigDict, Field, model_validator

from ._errors import InputError
from ._validation import StrictModel, load_document
from .geometry import part_frame, project_points

__all__ = ["Rules", "Zone", "ZonesFile", "load_zones", "default_zones", "rasterize_zones", "judge_defect",
           "min_judged_fraction", "check_zones", "zones_sha256", "MIN_JUDGED_BY_CLASS", "MAX_OUTSIDE_PX2"]

NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Fraction = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]

#: Least share of a zone's part pixels that must be judged before it may pass, by class,
#: where the zone does not set ``min_judged_fraction``: a visible class-A surface may leave
#: at most 2 % unjudged, a hidden one more.
MIN_JUDGED_BY_CLASS = {"A": 0.98, "B": 0.95, "C": 0.90}
_MIN_JUDGED_OTHER = 0.90

#: Area of a zone's polygon (image px²) that may lie outside the image before the zone is
#: refused: the slack of a drawing that follows the image border (pixel edges at -0.5 and
#: W - 0.5), plus 0.1 % of the zone's area for the projection's chords.
MAX_OUTSIDE_PX2 = 1.0


class Rules(StrictModel):
    """Acceptance rules of a zone; a defect violating any of them is rejected.

    ``max_area_mm2``, ``max_depth_um``: the largest tolerated defect. ``min_score``: a
    defect whose score stays below it is tolerated. ``max_defects_per_100cm2``: more
    defects than this per 100 cm² of zone reject them all. ``perceptibility``: a defect
    whose curvature contrast (its peak |mean curvature| over the zone's good-texture RMS)
    is below this is imperceptible and tolerated.
    """

    max_area_mm2: NonNeg = 0.0
    max_depth_um: NonNeg = 0.0
    min_score: Optional[NonNeg] = None
    max_defects_per_100cm2: Optional[NonNeg] = None
    perceptibility: NonNeg = 0.0


class Zone(StrictModel):
    name: str
    cls: str = Field("A", alias="class")
    polygon_mm: Optional[list[tuple[float, float]]] = None
    polygon_px: Optional[list[tuple[float, float]]] = None
    mask: Optional[str] = None
    rules: Rules = Rules()
    min_judged_fraction: Optional[Fraction] = None

    model_config = ConfigDict(populate_by_name=True)

    @model_validator(mode="after")
    def _one_shape(self):
        given = [x is not None for x in (self.polygon_mm, self.polygon_px, self.mask)]
        if sum(given) != 1:
            raise ValueError("give exactly one of polygon_mm, polygon_px or mask")
        poly = self.polygon_mm or self.polygon_px
        if poly is not None and len(poly) < 3:
            raise ValueError("a polygon needs at least 3 vertices")
        return self


class DefaultZone(StrictModel):
    name: str = "default"
    cls: str = Field("A", alias="class")
    rules: Rules = Rules()
    min_judged_fraction: Optional[Fraction] = None

    model_config = ConfigDict(populate_by_name=True)


class ZonesFile(StrictModel):
    """The zones file. Later zones win where zones overlap."""

    format: Literal["defectkit.zones/1"] = "defectkit.zones/1"
    zones: list[Zone] = []
    default: DefaultZone = DefaultZone()


def default_zones() -> ZonesFile:
    """Without a zones file the whole field is one class-A zone that tolerates no defect."""
    return ZonesFile(zones=[], default=DefaultZone(name="A", cls="A", rules=Rules()))


def _segments_cross(poly: np.ndarray) -> tuple[int, int] | None:
    """The first pair of non-adjacent edges of a closed polygon that meet, or None."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    n = len(a)

    def orient(p, q, r):
        return np.sign((q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0]))

    def on_seg(p, q, r):   # r on segment pq, given collinear
        return ((np.minimum(p[..., 0], q[..., 0]) <= r[..., 0]) & (r[..., 0] <= np.maximum(p[..., 0], q[..., 0]))
                & (np.minimum(p[..., 1], q[..., 1]) <= r[..., 1]) & (r[..., 1] <= np.maximum(p[..., 1], q[..., 1])))

    i, j = np.triu_indices(n, k=2)
    keep = ~((i == 0) & (j == n - 1))           # the first and last edges share a vertex
    i, j = i[keep], j[keep]
    p1, q1, p2, q2 = a[i], b[i], a[j], b[j]
    o1, o2, o3, o4 = orient(p1, q1, p2), orient(p1, q1, q2), orient(p2, q2, p1), orient(p2, q2, q1)
    hit = ((o1 != o2) & (o3 != o4)) | ((o1 == 0) & on_seg(p1, q1, p2)) | ((o2 == 0) & on_seg(p1, q1, q2)) \
        | ((o3 == 0) & on_seg(p2, q2, p1)) | ((o4 == 0) & on_seg(p2, q2, q1))
    if not hit.any():
        return None
    k = int(np.argmax(hit))
    return int(i[k]), int(j[k])


def _polygon_field(zone) -> str:
    return "polygon_mm" if zone.polygon_mm is not None else "polygon_px"


def _check_shapes(zones: ZonesFile, src: str) -> None:
    """Duplicate names and self-intersecting polygons, as one InputError naming the field."""
    seen = {zones.default.name: "default.name"}
    for i, z in enumerate(zones.zones):
        if z.name in seen:
            raise InputError(src, f"zones[{i}].name", f"{z.name!r} is also the name of {seen[z.name]}: zone names "
                                                      "must differ")
        seen[z.name] = f"zones[{i}].name"
        poly = z.polygon_mm if z.polygon_mm is not None else z.polygon_px
        if poly is None:
            continue
        if not np.isfinite(np.asarray(poly, float)).all():
            raise InputError(src, f"zones[{i}].{_polygon_field(z)}", "vertices must be finite numbers")
        cross = _segments_cross(np.asarray(poly, np.float64))
        if cross is not None:
            e1, e2 = cross
            raise InputError(src, f"zones[{i}].{_polygon_field(z)}",
                             f"zone {z.name!r} intersects itself (edges {e1} and {e2} meet): list the vertices "
                             "in order around its outline")


def zones_sha256(zones, path=None) -> str:
    """sha256 of the zones file's bytes (``path``), or of an in-memory zones document's
    canonical JSON (keys sorted, no spaces, by alias)."""
    import hashlib
    import json

    if path is not None:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    doc = zones.model_dump(mode="json", by_alias=True)
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def load_zones(path) -> ZonesFile:
    """Read a zones file; mask paths are resolved beside it. Errors name file and field:
    a duplicate zone name (``zones[i].name``) or a self-intersecting polygon
    (``zones[i].polygon_mm``) is refused here, a zone outside the image by
    :func:`rasterize_zones`."""
    src = str(path)
    z = load_document(path, ZonesFile)
    _check_shapes(z, src)
    base = Path(path).parent
    zones = []
    for i, zone in enumerate(z.zones):
        if zone.mask is not None:
            mp = (base / zone.mask)
            if not mp.is_file():
                raise InputError(src, f"zones[{i}].mask", f"{mp} does not exist")
            zones.append(zone.model_copy(update={"mask": str(mp)}))
        else:
            zones.append(zone)
    return z.model_copy(update={"zones": zones})


def polygon_mm_to_px(capture, polygon_mm) -> np.ndarray:
    """Part-frame polygon vertices (mm, on the prior plane) -> image pixels (u, v).

    Edges are subdivided before projection so lens distortion bends them as it bends the
    part's own edges.
    """
    frame = part_frame(capture.prior, capture.camera)
    poly = np.asarray(polygon_mm, dtype=np.float64)
    dense = []
    for a, b in zip(poly, np.roll(poly, -1, axis=0)):
        for t in np.linspace(0, 1, 16, endpoint=False):
            dense.append(a + t * (b - a))
    pts = np.concatenate([np.asarray(dense), np.zeros((len(dense), 1))], axis=1)
    return project_points(capture.camera, frame.to_camera(pts))


def _area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _clip_to_rect(poly: np.ndarray, x0, y0, x1, y1) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon to an axis-aligned rectangle (its area is exact
    for any simple polygon)."""
    out = [tuple(p) for p in poly]
    for axis, bound, keep_below in ((0, x0, False), (0, x1, True), (1, y0, False), (1, y1, True)):
        if not out:
            break
        pts, out = out, []
        inside = (lambda p: p[axis] <= bound) if keep_below else (lambda p: p[axis] >= bound)
        for cur, prev in zip(pts, pts[-1:] + pts[:-1]):
            if inside(cur) != inside(prev):
                t = (bound - prev[axis]) / (cur[axis] - prev[axis])
                out.append(tuple(prev[i] + t * (cur[i] - prev[i]) for i in range(2)))
            if inside(cur):
                out.append(cur)
    return np.asarray(out, np.float64).reshape(-1, 2)


def check_zones(zones: ZonesFile, capture, *, source: str = "zones") -> None:
    """Refuse zones a verdict cannot rest on, naming ``zones[i].polygon_mm`` (or ``_px``,
    ``.mask``, ``.name``): duplicate names, a self-intersecting polygon, a polygon wholly
    or partly outside the image (more than :data:`MAX_OUTSIDE_PX2` plus 0.1 % of its area,
    said as the share outside), a mask that marks no pixel. A zone outside the image would
    leave its part of the surface to the default zone's rules, however lenient."""
    rasterize_zones(zones, capture, source=source)


def rasterize_zones(zones: ZonesFile, capture, *, source: str = "zones") -> tuple[np.ndarray, list]:
    """Zone index per pixel (0 = default, k = zones[k-1]) and the zone list in that order.

    Raises :class:`InputError` naming ``source`` and the field for the zones
    :func:`check_zones` refuses.
    """
    _check_shapes(zones, source)
    H, W = capture.shape
    label = np.zeros((H, W), np.int32)
    for k, z in enumerate(zones.zones, start=1):
        field = f"zones[{k - 1}]"
        if z.mask is not None:
            m = cv2.imread(z.mask, cv2.IMREAD_GRAYSCALE)
            if m is None or m.shape != (H, W):
                raise InputError(str(z.mask), "", f"mask must be a {W} x {H} grey image")
            if not (m > 127).any():
                raise InputError(source, f"{field}.mask", f"zone {z.name!r}: {z.mask} marks no pixel (none above 127)")
            label[m > 127] = k
            continue
        field += "." + _polygon_field(z)
        poly = np.asarray(z.polygon_px, float) if z.polygon_px is not None else polygon_mm_to_px(capture, z.polygon_mm)
        if not np.isfinite(poly).all():
            raise InputError(source, field, f"zone {z.name!r}: a vertex does not project into the camera")
        total = _area(poly)
        if total <= 0:
            raise InputError(source, field, f"zone {z.name!r} has no area (its vertices lie on one line)")
        inside = _area(_clip_to_rect(poly, -0.5, -0.5, W - 0.5, H - 0.5))
        outside = total - inside
        if inside <= 0:
            raise InputError(source, field, f"zone {z.name!r} lies wholly outside the {W} x {H} px image")
        if outside > MAX_OUTSIDE_PX2 + 1e-3 * total:
            raise InputError(source, field, f"zone {z.name!r} lies {100 * outside / total:.1f} % outside the "
                                            f"{W} x {H} px image ({outside:.0f} of {total:.0f} px²)")
        canvas = np.zeros((H, W), np.uint8)
        shift = 8   # sub-pixel vertices: 1/256 px
        cv2.fillPoly(canvas, [np.round(poly * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)], 1,
                     lineType=cv2.LINE_8, shift=shift)
        label[canvas > 0] = k
    return label, [zones.default] + list(zones.zones)


def min_judged_fraction(zone) -> float:
    """The least judged share of the zone's part pixels: its own, or its class's default."""
    if zone.min_judged_fraction is not None:
        return float(zone.min_judged_fraction)
    return MIN_JUDGED_BY_CLASS.get(zone.cls, _MIN_JUDGED_OTHER)


def judge_defect(defect: dict, rules: Rules) -> tuple[str, str]:
    """``("reject" | "tolerated", why)`` of one defect under a zone's rules.

    A rule that cannot be evaluated (the area or, where the zone limits it, the depth was
    not measured) rejects: a defect is tolerated only on evidence.
    """
    if rules.min_score is not None and defect["score"] < rules.min_score:
        return "tolerated", f"score {defect['score']:.3g} below the zone's minimum {rules.min_score:g}"
    if rules.perceptibility > 0 and defect.get("curvature_contrast") is not None and \
            defect["curvature_contrast"] < rules.perceptibility:
        return "tolerated", (f"imperceptible: curvature contrast {defect['curvature_contrast']:.2f} "
                             f"below {rules.perceptibility:g}")
    if defect.get("area_mm2") is None:
        return "reject", "its area could not be measured"
    if defect["area_mm2"] > rules.max_area_mm2:
        return "reject", f"area {defect['area_mm2']:.3g} mm² above {rules.max_area_mm2:g} mm²"
    if defect.get("depth_um") is None:
        if rules.max_depth_um > 0:
            return "reject", "its depth could not be measured"
    elif abs(defect["depth_um"]) > rules.max_depth_um:
        return "reject", f"depth {abs(defect['depth_um']):.3g} µm above {rules.max_depth_um:g} µm"
    return "tolerated", "within the zone's limits"
