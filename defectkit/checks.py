"""Checks that a capture can be judged, each before the stage it protects.

Inspection runs them in the order of the chain, cheapest first: the capture (camera
intrinsics, the model's scale range, exposure, motion) before anything is decoded; the
decode (signal, focus, coverage over the part) before normals; the normals (consistent
with the stated screen pose, pitch and prior) before features. Each failure raises
:class:`~defectkit._errors.CannotJudge` with a one-line cause and its category, so a part
that cannot be judged answers ``error`` — never ``pass``.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ._errors import CannotJudge, InputError
from .geometry import intersect_plane, part_frame, project_points, sight_rays

__all__ = ["SCALE_MARGIN", "MAX_PRIOR_DEVIATION_DEG", "check_camera", "prior_footprint_mm", "check_scale",
           "check_frames", "part_mask", "check_decoded", "check_normals", "motion_px"]

#: How far (as a factor) a capture's pixel footprint may lie outside the range a model
#: was fitted on: tiles and filter widths are counted in pixels, so a model at another
#: scale sees other features; 1.5 spans the scale spread of one station's parts.
SCALE_MARGIN = 1.5

#: Largest median angle between the measured normals and the prior's normal that a
#: consistent setup gives: parts are near their prior (capture-format.md), so a larger
#: one means the stated screen pose, pitch or prior is wrong.
MAX_PRIOR_DEVIATION_DEG = 20.0


def check_camera(capture) -> None:
    """Raise :class:`InputError` naming ``camera.K`` where the intrinsics are implausible.

    The schema already requires positive focal lengths; here the principal point must lie
    on the sensor and the pixel aspect within 1:2, or every footprint and normal is wrong.
    """
    cam = capture.camera
    K = cam.K_array
    src = capture.path or "capture"
    W, H = cam.width, cam.height
    if not (0 <= K[0, 2] <= W and 0 <= K[1, 2] <= H):
        raise InputError(src, "camera.K", f"principal point ({K[0, 2]:g}, {K[1, 2]:g}) px lies off the "
                                          f"{W} x {H} sensor")
    aspect = K[0, 0] / K[1, 1]
    if not 0.5 <= aspect <= 2.0:
        raise InputError(src, "camera.K", f"focal lengths fx {K[0, 0]:g} and fy {K[1, 1]:g} px differ by more "
                                          "than a factor of 2")
    if capture.prior is None:
        raise InputError(src, "prior", "missing: normals need a prior (plane or point)")


def prior_footprint_mm(capture) -> float:
    """A camera pixel's footprint on the prior surface at the prior's point, mm.

    The geometric mean of the footprint's two axes (the distances on the prior plane
    between the sight rays half a pixel either side along columns and along rows): the
    scale the model's range is stated in, known before anything is decoded.
    """
    frame = part_frame(capture.prior, capture.camera)
    u, v = project_points(capture.camera, frame.origin)
    if not (np.isfinite(u) and np.isfinite(v)):
        raise InputError(capture.path or "capture", "prior", "its point does not project into the camera")
    px = np.array([[u - 0.5, v], [u + 0.5, v], [u, v - 0.5], [u, v + 0.5]])
    pts = intersect_plane(sight_rays(capture.camera, px), frame.origin, frame.normal)
    a = np.linalg.norm(pts[1] - pts[0])
    b = np.linalg.norm(pts[3] - pts[2])
    fp = float(np.sqrt(a * b))
    if not (np.isfinite(fp) and fp > 0):
        raise InputError(capture.path or "capture", "camera.K",
                         "with the prior, the pixels' sight rays do not meet the part: check K and the prior")
    return fp


def check_scale(card, footprint_mm: float) -> None:
    """Refuse a capture whose pixel footprint lies outside the model's fitted range."""
    if card.pixel_mm is None:
        return
    lo, hi = card.pixel_mm
    if lo / SCALE_MARGIN <= footprint_mm <= hi * SCALE_MARGIN:
        return
    raise CannotJudge("model", f"model '{card.name}' was fitted at {lo:.3g}-{hi:.3g} mm per pixel; this capture's "
                               f"pixel footprint is {footprint_mm:.3g} mm (outside x{SCALE_MARGIN:g}): train or "
                               "teach a model at this scale")


def motion_px(capture) -> float:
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
    means = [capture.frames[idx].mean(axis=0, dtype=np.float32).astype(np.float64) for idx in groups.values()]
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


def check_frames(capture) -> None:
    """Exposure and motion, from the frames alone (before decoding)."""
    clipped = np.mean(capture.frames.max(axis=0) >= capture.saturation_dn)
    if clipped > 0.5:
        raise CannotJudge("health", f"over-exposed: {100 * clipped:.0f} % of pixels clip")
    shift = motion_px(capture)
    if shift > 0.5:
        raise CannotJudge("health", f"motion between frames: the periods' mean images are {shift:.1f} px apart")


def part_mask(decoded, given=None, *, source: str = "part_mask") -> tuple[np.ndarray, str]:
    """The pixels that belong to the part, and where that came from.

    ``given`` (an (H, W) array, nonzero on the part) wins; otherwise the part is what
    decodes, with its interior holes filled: a scratch or pore that scatters the light
    inside the part is part of it, judged as evidence (interfaces.md).
    """
    if given is not None:
        m = np.asarray(given)
        if m.shape != decoded.valid.shape:
            raise InputError(source, "", f"a {m.shape[::-1]} mask for a {decoded.valid.shape[::-1]} camera")
        return m.astype(bool), "option"
    return ndimage.binary_fill_holes(np.asarray(decoded.valid, bool)), "automatic"


def check_decoded(decoded, part) -> None:
    """Signal, focus and period agreement over the part's pixels."""
    if decoded.info.get("axes") is None:
        raise CannotJudge("decode", "nothing decoded")
    if not part.any():
        raise CannotJudge("decode", "no pixel of the part decodes")
    reason = decoded.reason[part]
    if np.mean(reason == 1) > 0.8:
        raise CannotJudge("decode", "under-exposed: most pixels of the part have no signal")
    lit = reason != 1
    mod = decoded.modulation[part]
    if np.isfinite(mod).any() and lit.any():
        med = np.nanmedian(np.where(lit[:, None], mod, np.nan))
        if np.isfinite(med) and med < 0.05:
            raise CannotJudge("decode", f"out of focus or diffuse: fine fringes lost over the part (B/A {med:.3f})")
    if lit.any() and np.mean(reason[lit] == 4) > 0.25:
        raise CannotJudge("decode", f"fringe orders disagree between periods on {100 * np.mean(reason[lit] == 4):.0f} "
                                    "% of the part")


def check_normals(normals, *, max_deviation_deg: float = MAX_PRIOR_DEVIATION_DEG) -> None:
    """Normals consistent with the stated setup: near the prior, refinement converged.

    A screen pitch in the wrong unit, a wrong screen pose or prior tilts every measured
    normal far from the prior's; a refinement whose height change does not settle has no
    surface consistent with the data.
    """
    n = normals.normal[normals.valid]
    if n.size == 0:
        raise CannotJudge("geometry", "no valid normal")
    cosang = np.clip(n @ normals.frame.normal, -1.0, 1.0)
    dev = float(np.degrees(np.arccos(np.median(cosang))))
    if dev > max_deviation_deg:
        raise CannotJudge("geometry", f"measured normals deviate {dev:.0f}° (median) from the prior's normal: check "
                                      "the screen pose, pitch and prior")
    if not np.isfinite(normals.final_change_mm) or normals.final_change_mm > 1e-2:
        raise CannotJudge("geometry", f"the normal refinement did not converge (last height change "
                                      f"{normals.final_change_mm:.3g} mm): check the screen pose, pitch and prior")
