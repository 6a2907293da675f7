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
           "min_judged_fraction", "MIN_JUDGED_BY_CLASS"]

NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Fraction = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]

#: Least share of a zone's part pixels that must be judged before it may pass, by class,
#: where the zone does not set ``min_judged_fraction``: a visible class-A surface may leave
#: at most 2 % unjudged, a hidden one more.
MIN_JUDGED_BY_CLASS = {"A": 0.98, "B": 0.95, "C": 0.90}
_MIN_JUDGED_OTHER = 0.90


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


def load_zones(path) -> ZonesFile:
    """Read a zones file; mask paths are resolved beside it. Errors name file and field."""
    src = str(path)
    z = load_document(path, ZonesFile)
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


def rasterize_zones(zones: ZonesFile, capture) -> tuple[np.ndarray, list]:
    """Zone index per pixel (0 = default, k = zones[k-1]) and the zone list in that order."""
    H, W = capture.shape
    label = np.zeros((H, W), np.int32)
    for k, z in enumerate(zones.zones, start=1):
        if z.mask is not None:
            m = cv2.imread(z.mask, cv2.IMREAD_GRAYSCALE)
            if m is None or m.shape != (H, W):
                raise InputError(str(z.mask), "", f"mask must be a {W} x {H} grey image")
            label[m > 127] = k
            continue
        poly = np.asarray(z.polygon_px, float) if z.polygon_px is not None else polygon_mm_to_px(capture, z.polygon_mm)
        if not np.isfinite(poly).all():
            raise InputError("zones", f"zones[{k - 1}].polygon_mm", "a vertex does not project into the camera")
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
