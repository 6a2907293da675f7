"""Checks that a capture can be judged, each before the stage it protects.

Inspection runs them in the order of the chain, cheapest first: the capture (camera
intrinsics, the model's scale range, exposure over the part, motion) before anything is
decoded; the decode (the screen region against the stated screen's size, pitch and pose;
signal, focus, coverage over the part) before normals; the normals (consistent
with the stated screen pose, pitch and prior) before features. Each failure raises
:class:`~defectkit._errors.CannotJudge` with a one-line cause and its category, so a part
that cannot be judged answers ``error`` — never ``pass``.
"""

from __future__ import annotations


import os
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from ._errors import CannotJudge, InputError
from .geometry import intersect_plane, part_frame, project_points, sight_rays

__all__ = ["SCALE_MARGIN", "MAX_GRID_DOWNSAMPLE", "accepted_pixel_mm", "MAX_PRIOR_DEVIATION_DEG", "MAX_FIELD_OF_VIEW_DEG", "MAX_SPREAD_FACTOR",
           "check_camera", "prior_footprint_mm", "check_scale", "check_frames", "part_mask", "part_core", "check_decoded",
           "check_normals", "motion_px", "frame_health", "decoded_health", "predicted_screen_xy",
           "check_screen_region"]

#: How far (as a factor) a capture's pixel footprint may lie outside the range a model
#: was fitted on: tiles and filter widths are counted in pixels, so a model at another
#: scale sees other features; 1.5 spans the scale spread of one station's parts.
SCALE_MARGIN = 1.5

#: How many camera pixels per feature-grid pixel (linear) a canonical-grid model accepts
#: below its training range: a finer camera is area-averaged onto the same grid, which
#: only lowers the noise the model sees. 6.5 covers the finest station the four-scale
#: test checks (0.05 mm against the 0.3 mm grid, a factor 6: tests/test_feature_grid.py).
MAX_GRID_DOWNSAMPLE = 6.5

#: Largest median angle between the measured normals and the prior's normal that a
#: consistent setup gives: parts are near their prior (capture-format.md), so a larger
#: one means the stated screen pose, pitch or prior is wrong.
MAX_PRIOR_DEVIATION_DEG = 20.0

#: Threads of the checks' compiled passes (:func:`motion_px`'s sums by rows, the two
#: axes' medians of :func:`decoded_health`; the kernels release the GIL).
CHECK_THREADS = max(1, min(2, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))

#: Widest field of view (degrees, across the sensor's larger side) a pinhole ``K`` may
#: give: beyond it the focal length is almost surely in mm, not pixels.
MAX_FIELD_OF_VIEW_DEG = 150.0

#: Largest factor between the spread of the decoded screen points over the part and the
#: spread the stated screen pose and pitch predict for a part on its prior plane. A curved
#: part changes the spread (a convex R = 300 mm part 250 mm from the screen: x2.7; the
#: concave SOFAST facet: x0.64); a pitch in the wrong unit changes it by 10 to 1000.
MAX_SPREAD_FACTOR = 8.0

#: Share of the part's lit pixels that may decode beyond the stated screen (noise at its
#: edges); a screen shows nothing beyond its size, so more means ``screen.size_px`` is wrong.
MAX_OFF_SCREEN_SHARE = 0.01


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
    fov = float(np.degrees(2 * np.arctan(0.5 * max(W / K[0, 0], H / K[1, 1]))))
    if fov > MAX_FIELD_OF_VIEW_DEG:
        raise InputError(src, "camera.K", f"focal lengths fx {K[0, 0]:g}, fy {K[1, 1]:g} px give a {fov:.0f}° field "
                                          f"of view on the {W} x {H} sensor: K holds focal lengths in pixels "
                                          "(focal length in mm / pixel pitch in mm)")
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


def accepted_pixel_mm(pixel_mm, grid_mm=None):
    """The pixel footprints (mm) a model fitted over ``pixel_mm`` judges: ``(lo, hi)``.

    ``SCALE_MARGIN`` either side of the fitted range; a model on a canonical feature grid
    of ``grid_mm`` also judges finer cameras, down to ``grid_mm / MAX_GRID_DOWNSAMPLE``.
    """
    lo, hi = (float(x) for x in pixel_mm)
    lo = lo / SCALE_MARGIN
    if grid_mm is not None:
        lo = min(lo, float(grid_mm) / MAX_GRID_DOWNSAMPLE)
    return lo, hi * SCALE_MARGIN


def check_scale(card, footprint_mm: float) -> None:
    """Refuse a capture whose pixel footprint lies outside the range the model judges
    (:func:`accepted_pixel_mm` of the card's fitted range and feature grid)."""
    if card.pixel_mm is None:
        return
    lo, hi = card.pixel_mm
    alo, ahi = accepted_pixel_mm(card.pixel_mm, card.feature_spec.get("grid_mm"))
    if alo <= footprint_mm <= ahi:
        return
    raise CannotJudge("model", f"model '{card.name}' was fitted at {lo:.3g}-{hi:.3g} mm per pixel and judges "
                               f"{alo:.3g}-{ahi:.3g} mm; this capture's pixel footprint is {footprint_mm:.3g} mm: "
                               "train or teach a model at this scale")


def motion_px(capture, *, _means=None) -> float:
    """Largest significant image shift (px) between the mean images of the phase groups.

    Every period of every axis shows the same part at the same mean level (the fringe
    offset), so their mean images must coincide; a camera or part that moved between
    groups shifts them. The global translation is the least-squares (Lucas-Kanade) fit of
    ``A_j - A_0 = grad A_0 . d`` over the field; it counts only when it exceeds five times
    its own standard error, so a field without structure is never called moving.

    The mean images and the fit's sums in compiled passes (:mod:`defectkit._check_kernels`;
    ``_means``: the images :func:`check_frames` read with the clip mask); the same
    figures as the numpy formulation (:func:`_motion_px_numpy`) but for the sums' order.
    """
    from ._check_kernels import shift_normal_sums, shift_residual_sums

    means = _means if _means is not None else _peak_and_means(capture)[1]
    if means is None:
        return 0.0
    G, H, W = means.shape
    if min(H, W) < 8:
        return 0.0
    Mv, B = _row_sums(shift_normal_sums, means)
    M = np.array([[Mv[0], Mv[1]], [Mv[1], Mv[2]]])
    if np.linalg.det(M) <= 1e-9 * (np.trace(M) ** 2 + 1e-300):
        return 0.0
    Minv = np.linalg.inv(M)
    d = B @ Minv.T                                     # each row Minv @ b
    S = _row_sums(shift_residual_sums, means, np.ascontiguousarray(d))
    n_core = (H - 4) * (W - 4)
    worst = 0.0
    for g in range(G - 1):
        se = np.sqrt(np.maximum(np.diag(Minv) * (S[g] / n_core), 0.0))
        if np.all(np.isfinite(d[g])) and np.any(np.abs(d[g]) > 5 * se):
            worst = max(worst, float(np.hypot(*d[g])))
    return worst


def _phase_groups(capture):
    groups = {}
    for i, e in enumerate(capture.sequence):
        if e.type == "phase":
            groups.setdefault((e.axis, e.period_px), []).append(i)
    return list(groups.values())


def _peak_and_means(capture):
    """The stack's clip mask (``frames.max(axis=0) >= saturation``) and, where there are
    two phase groups or more, their mean images (G, H, W) float32 (else None): one
    compiled read of the stack (``_check_kernels.stack_peak_and_means``, rows in
    :data:`CHECK_THREADS` threads), bit for bit :func:`_peak_and_means_numpy`'s."""
    from ._check_kernels import stack_peak_and_means

    frames = capture.frames
    if frames.ndim != 3 or frames.dtype.kind not in "ui" or frames.shape[0] == 0:
        return _peak_and_means_numpy(capture)
    groups = _phase_groups(capture)
    groups = groups if len(groups) >= 2 else []
    N, H, W = frames.shape
    G = len(groups)
    members = np.zeros((G, max([len(g) for g in groups] + [1])), np.int64)
    counts = np.array([len(g) for g in groups], np.int64)
    for k, g in enumerate(groups):
        members[k, :len(g)] = g
    peak, means = np.empty((H, W), bool), np.empty((G, H, W), np.float32)
    fr = np.ascontiguousarray(frames)
    sat = float(capture.saturation_dn)
    _in_row_threads(H, lambda a, b: stack_peak_and_means(fr, members, counts, sat, a, b, peak, means))
    return peak, (means if G else None)


def _peak_and_means_numpy(capture):
    """:func:`_peak_and_means` as numpy reductions (the tests compare the two)."""
    frames = capture.frames
    peak = frames.max(axis=0) >= capture.saturation_dn
    groups = _phase_groups(capture)
    if len(groups) < 2:
        return peak, None
    means = np.empty((len(groups),) + frames.shape[1:], np.float32)
    for k, idx in enumerate(groups):
        _frames_of(frames, idx).mean(axis=0, dtype=np.float32, out=means[k])
    return peak, means


def _in_row_threads(H, fn):
    """``[fn(r0, r1) for each row range]`` over :data:`CHECK_THREADS` ranges of ``0:H``, in
    that many threads (the kernels release the GIL)."""
    edges = np.linspace(0, H, CHECK_THREADS + 1).round().astype(int)
    chunks = [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]
    if len(chunks) <= 1:
        return [fn(*c) for c in chunks]
    with ThreadPoolExecutor(max_workers=len(chunks)) as pool:
        return list(pool.map(lambda c: fn(*c), chunks))


def _row_sums(kernel, means, *args):
    """``kernel(means, *args, r0, r1)`` over the rows in :data:`CHECK_THREADS` threads,
    the partial sums added."""
    parts = _in_row_threads(means.shape[1], lambda a, b: kernel(means, *args, a, b))
    if isinstance(parts[0], tuple):
        return tuple(sum(p[k] for p in parts) for k in range(len(parts[0])))
    return sum(parts)


def _motion_px_numpy(capture) -> float:
    """:func:`motion_px` as numpy expressions (the formulation the compiled passes
    replaced; the tests compare the two)."""
    groups = {}
    for i, e in enumerate(capture.sequence):
        if e.type == "phase":
            groups.setdefault((e.axis, e.period_px), []).append(i)
    if len(groups) < 2:
        return 0.0
    means = [_frames_of(capture.frames, idx).mean(axis=0, dtype=np.float32).astype(np.float64)
             for idx in groups.values()]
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


def _frames_of(frames, idx):
    """``frames[idx]``: a view where the indices are consecutive (a phase group usually
    is), so its mean reads the stack without copying it (the same values)."""
    if len(idx) and all(b == a + 1 for a, b in zip(idx, idx[1:])):
        return frames[idx[0]:idx[-1] + 1]
    return frames[idx]


def check_frames(capture, part=None) -> None:
    """Exposure and motion, from the frames alone (before decoding).

    The over-exposed share counts the part's pixels when ``part`` (an (H, W) bool mask) is
    known, else the field's; motion is one global shift, measured over the field.
    """
    # The clip mask and the groups' mean images from one read of the stack.
    peak, means = _peak_and_means(capture)
    clipped = np.mean(peak if part is None else peak[part])
    if clipped > 0.5:
        where = "pixels" if part is None else "the part's pixels"
        raise CannotJudge("health", f"over-exposed: {100 * clipped:.0f} % of {where} clip")
    shift = motion_px(capture, _means=means) if means is not None else 0.0
    if shift > 0.5:
        raise CannotJudge("health", f"motion between frames: the periods' mean images are {shift:.1f} px apart")


def part_mask(decoded, given=None, *, source: str = "part_mask", kind: str = "option") -> tuple[np.ndarray, str]:
    """The pixels that belong to the part, and where that came from.

    ``given`` (an (H, W) array, nonzero on the part; ``kind`` says whence: ``option`` or
    ``capture``) wins; otherwise the part is what decodes, with its interior holes filled:
    a scratch or pore that scatters the light inside the part is part of it, judged as
    evidence (interfaces.md).
    """
    if given is not None:
        m = np.asarray(given)
        if m.shape != decoded.valid.shape:
            raise InputError(source, "", f"a {m.shape[::-1]} mask for a {decoded.valid.shape[::-1]} camera")
        return m.astype(bool), kind
    return _fill_holes(np.asarray(decoded.valid, bool)), "automatic"


def _fill_holes(mask) -> np.ndarray:
    """``scipy.ndimage.binary_fill_holes(mask)`` (its 4-connected background), as one
    cv2 flood fill of the background from a one-pixel frame around the image (a few
    times faster at 1 MP): every background pixel the frame does not reach is a hole."""
    H, W = mask.shape
    img = np.zeros((H + 2, W + 2), np.uint8)
    img[1:-1, 1:-1] = mask
    cv2.floodFill(img, None, (0, 0), 2, flags=4)
    return img[1:-1, 1:-1] != 2


def part_core(part) -> np.ndarray:
    """The part less its outermost ring of pixels where the part's edge lies in the image.

    A pixel on the part's edge sees the part and the background beside it: its decoded
    point is a mixture, and its slopes are not the surface's. Features leave that ring
    out (its tile is still judged, on its inner pixels); along the image border the part
    continues, and nothing is left out.
    """
    # One erosion by the 4-neighbour cross, the image border counting as part: scipy's
    # binary_erosion(part, border_value=1), as cv2.erode (the same mask, ~10x faster).
    p = np.ascontiguousarray(part, dtype=bool).view(np.uint8)
    return cv2.erode(p, _CROSS, borderType=cv2.BORDER_CONSTANT, borderValue=1).view(bool)


_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def check_decoded(decoded, part) -> None:
    """Signal, focus and period agreement over the part's pixels.

    The shares from one count of the part's reason codes; the focus check's median B/A
    against its limit from a count of the values below it (a median under the limit needs
    more than half of them below), the median itself only where that count can put it
    under the limit. The decisions are those of the medians.
    """
    from ._check_kernels import count_below, reason_counts

    if decoded.info.get("axes") is None:
        raise CannotJudge("decode", "nothing decoded")
    part = np.ascontiguousarray(part, dtype=bool)
    if not part.any():
        raise CannotJudge("decode", "no pixel of the part decodes")
    n, _, counts = reason_counts(np.ascontiguousarray(decoded.reason), np.ascontiguousarray(decoded.valid, bool),
                                 part)
    if counts[1] / n > 0.8:
        raise CannotJudge("decode", "under-exposed: most pixels of the part have no signal")
    n_lit = n - int(counts[1])
    mod = np.ascontiguousarray(decoded.modulation)
    if n_lit:
        lit = part & (decoded.reason != 1)
        below, n_val = count_below(mod, lit, 0.05)
        # Under half of the values below 0.05: the median is at least 0.05.
        if n_val and below >= n_val // 2 and np.isfinite(mod[part]).any():
            sel = decoded.reason[part] != 1
            med = np.nanmedian(np.where(sel[:, None], mod[part], np.nan))
            if np.isfinite(med) and med < 0.05:
                raise CannotJudge("decode", f"out of focus or diffuse: fine fringes lost over the part (B/A {med:.3f})")
        if counts[4] / n_lit > 0.25:
            raise CannotJudge("decode", f"fringe orders disagree between periods on {100 * (counts[4] / n_lit):.0f} "
                                        "% of the part")


def check_normals(normals, *, max_deviation_deg: float = MAX_PRIOR_DEVIATION_DEG) -> None:
    """Normals consistent with the stated setup: near the prior, refinement converged.

    A screen pitch in the wrong unit, a wrong screen pose or prior tilts every measured
    normal far from the prior's; a refinement whose height change does not settle has no
    surface consistent with the data. The median angle is decided from a count of the
    normals' cosines below the limit's (with a margin of 1e-12 against rounding); the
    median itself is taken only where that count can put it beyond the limit.
    """
    from ._check_kernels import cos_to_axis

    valid = np.ascontiguousarray(normals.valid, dtype=bool)
    axis = np.ascontiguousarray(normals.frame.normal, dtype=np.float64)
    n_ok, below, has_nan = cos_to_axis(np.ascontiguousarray(normals.normal), valid, axis,
                                       float(np.cos(np.radians(max_deviation_deg))) + 1e-12)
    if n_ok == 0:
        raise CannotJudge("geometry", "no valid normal")
    if not has_nan and below >= n_ok // 2:
        n = normals.normal[valid]
        cosang = np.clip(n @ normals.frame.normal, -1.0, 1.0)
        dev = float(np.degrees(np.arccos(np.median(cosang))))
        if dev > max_deviation_deg:
            raise CannotJudge("geometry", f"measured normals deviate {dev:.0f}° (median) from the prior's normal: "
                                          "check the screen pose, pitch and prior")
    if not np.isfinite(normals.final_change_mm) or normals.final_change_mm > 1e-2:
        raise CannotJudge("geometry", f"the normal refinement did not converge (last height change "
                                      f"{normals.final_change_mm:.3g} mm): check the screen pose, pitch and prior")


def _finest_groups(capture):
    """Per axis, the frame indices and shifts of the finest phase period (or None)."""
    groups = {}
    for i, e in enumerate(capture.sequence):
        if e.type == "phase":
            groups.setdefault((e.axis, e.period_px), []).append((i, e.shift_rad))
    out = {}
    for axis in ("x", "y"):
        periods = [p for (a, p) in groups if a == axis]
        out[axis] = groups[(axis, min(periods))] if periods else None
    return out


def _median(a) -> float | None:
    """``np.median`` of the finite values in float64, rounded to 4 decimals (None if none).

    Selected in the values' own dtype: converting float32 to float64 is exact and keeps
    the order, so the middle values (and the mean of the two, in float64) are the same,
    without a float64 copy of the field.
    """
    a = np.asarray(a).ravel()
    a = a[np.isfinite(a)]
    n = a.size
    if not n:
        return None
    k = (n - 1) // 2
    if n % 2:
        m = float(np.partition(a, k)[k])
    else:
        p = np.partition(a, [k, k + 1])
        m = (float(p[k]) + float(p[k + 1])) / 2.0
    return round(m, 4)


#: Most part pixels :func:`frame_health` measures (a regular lattice of the part).
HEALTH_SAMPLES = 1 << 14


def frame_health(capture, part) -> dict:
    """Health figures over the part's pixels from the frames alone, before decoding.

    ``modulation_median``: per axis (x, y), the median over the part of the finest phase
    period's fringe amplitude over its black-corrected offset (B/A), fitted per pixel as
    the decoder does (linear response), so a check that refuses before decoding (the
    model's scale) still reports the part's health. ``over_exposed``: the part's share of
    pixels that clip in some frame. ``part_px``: the part's pixels; ``sampled_px``: those
    the figures were measured on, every part pixel of a lattice thinned to at most
    :data:`HEALTH_SAMPLES` of them (a median and a share of 16 384 samples are the whole
    part's to well under the 0.01 the checks read; at 1 MP the lattice is every 8th
    pixel of every 8th row, a sixty-fourth of the fit).
    """
    from .decoding import fit_phase

    rad = capture.meta.camera.radiometry
    black = float(rad.black_dn) if rad is not None else 0.0
    part = np.asarray(part, bool)
    n_all = int(np.count_nonzero(part))
    step = max(1, int(np.ceil(np.sqrt(n_all / HEALTH_SAMPLES))))
    part = part[::step, ::step]
    frames = capture.frames[:, ::step, ::step] if step > 1 else capture.frames
    flat_part = part.ravel()
    n_part = int(np.count_nonzero(flat_part))

    def axis_median(group):
        if group is None or len(group) < 3:
            return None
        idx, shifts = zip(*group)
        # Only the finest period's frames, gathered frame by frame over the part: the
        # same samples as indexing the whole stack by the part, at a sixth of the copying.
        samples = np.empty((len(idx), n_part), dtype=frames.dtype)
        for r, i in enumerate(idx):
            samples[r] = frames[i].ravel()[flat_part]
        try:
            fit = fit_phase(samples, np.array(shifts), clip_hi=capture.saturation_dn, need_rss=False)
        except ValueError:      # shifts the decoder refuses too: it says why
            return None
        with np.errstate(invalid="ignore", divide="ignore"):
            ba = fit.amplitude / (fit.offset - black)
        return _median(np.where(fit.offset - black > 0, ba, np.nan))

    # The two axes one after the other: on at most HEALTH_SAMPLES pixels a fit is a few
    # milliseconds, less than starting and joining a thread pool.
    mod = [axis_median(g) for g in _finest_groups(capture).values()]
    # Each part pixel's brightest sample over every frame: the stack's maximum image, read
    # at the part.
    clipped = float(np.mean(frames.max(axis=0)[part] >= capture.saturation_dn)) if n_part and len(frames) else 0.0
    return {"source": "frames", "part_px": n_all, "sampled_px": n_part, "modulation_median": mod,
            "over_exposed": round(clipped, 5)}


def decoded_health(decoded, part) -> dict:
    """Health figures over the part's pixels from the decode: B/A per axis (median of the
    decode's ``modulation`` over the part's lit pixels), the decoded share, and the share
    of each reason code (interfaces.md) among the part's pixels.

    One pass counts the reason codes; the medians are exact (:mod:`defectkit._check_kernels`),
    without copies of the part's pixels.
    """
    from ._check_kernels import masked_median, reason_counts

    part = np.ascontiguousarray(part, dtype=bool)
    n, nv, counts = reason_counts(np.ascontiguousarray(decoded.reason), np.ascontiguousarray(decoded.valid, bool),
                                  part)
    lit = part & (decoded.reason != 1)
    mod = np.ascontiguousarray(decoded.modulation)

    def med(c):
        m = masked_median(mod, c, lit, True)
        return round(float(m), 4) if np.isfinite(m) else None

    # The two axes' medians in two threads (the kernel releases the GIL): three reads of
    # the field each, some 13 ms a channel at 1 MP.
    if CHECK_THREADS > 1 and mod.shape[-1] == 2:
        with ThreadPoolExecutor(max_workers=2) as pool:
            medians = list(pool.map(med, (0, 1)))
    else:
        medians = [med(0), med(1)]
    return {"source": "decode", "part_px": int(n),
            "modulation_median": medians,
            "decoded": round(float(nv / n), 5) if n else None,
            "reasons": {int(k): round(float(c / max(n, 1)), 5) for k, c in enumerate(counts) if c and k}}


def predicted_screen_xy(capture, pixels) -> np.ndarray:
    """Screen px (N, 2) each camera pixel (N, 2) would see by reflection off the prior
    plane, through the stated screen pose and pitch (NaN where the ray misses)."""
    # The products with 3-vectors and the 3 x 3 screen rotation as einsum, not BLAS
    # (camera_to_screen's matmul): a threaded BLAS call on a (65k, 3) array cost tens of
    # ms of thread wake-ups on a busy two-core station; the values agree to rounding.
    frame = part_frame(capture.prior, capture.camera)
    d = sight_rays(capture.camera, np.asarray(pixels, np.float64))
    d = d / np.sqrt(np.einsum("ij,ij->i", d, d))[:, None]
    n = frame.normal
    dn = np.einsum("ij,j->i", d, n)
    with np.errstate(invalid="ignore", divide="ignore"):
        lam = np.dot(frame.origin, n) / dn
    X = d * np.where(lam > 0, lam, np.nan)[:, None]
    r = d - 2 * dn[:, None] * n
    scr = capture.screen
    sn = scr.R_array[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.einsum("ij,j->i", scr.t_array - X, sn) / np.einsum("ij,j->i", r, sn)
    s = np.where(s > 0, s, np.nan)
    local = np.einsum("ij,jk->ik", X + s[:, None] * r - scr.t_array, scr.R_array)
    return np.stack([local[:, 0] / scr.pitch_mm[0], local[:, 1] / scr.pitch_mm[1]], axis=-1)


def _screen_sample(use, step, screen_xy, n_use):
    """(v, u, screen_xy[v, u]) of every ``step``-th pixel of ``use`` in row-major order:
    :func:`_screen_sample_numpy`'s arrays, from :func:`._check_kernels.every_nth_true`."""
    from ._check_kernels import every_nth_true

    n = -(-n_use // step)
    xy = np.asarray(screen_xy)
    v, u, got = np.empty(n, np.int64), np.empty(n, np.int64), np.empty((n, 2), xy.dtype)
    k = every_nth_true(np.ascontiguousarray(use, dtype=bool), step, xy, v, u, got)
    return v[:k], u[:k], got[:k]


def _screen_sample_numpy(use, step, screen_xy):
    """The formulation :func:`_screen_sample` keeps: ``np.nonzero``, sliced, then indexed."""
    v, u = np.nonzero(use)
    v, u = v[::step], u[::step]
    return v, u, screen_xy[v, u]


def _spread(a):
    """The 10th to 90th percentile span of each column: both percentiles from one
    ``np.percentile`` call (one partition), the values of two calls."""
    lo, hi = np.percentile(a, [10, 90], axis=0)
    return hi - lo


def check_screen_region(capture, decoded, part=None) -> None:
    """The decoded screen region must fit the stated screen's size and pose.

    Two setup mistakes no other check names:

    - **the screen's size** (``screen.size_px``): a screen shows nothing beyond its size,
      so more than :data:`MAX_OFF_SCREEN_SHARE` of the lit pixels (of the part, when
      given) decoding beyond it (reason 5) means the stated size is wrong; such pixels do
      not decode, so without this check they would quietly leave the part unjudged;
    - **the screen's pitch and pose** (``screen.pitch_mm``, ``screen.R``, ``screen.t``):
      the spread (10th to 90th percentile) of the decoded screen points over the part must
      lie within :data:`MAX_SPREAD_FACTOR` of the spread predicted by reflecting each
      pixel's sight ray off the prior plane onto the stated screen.
    """
    from ._check_kernels import reason_counts

    scope = np.ones(decoded.reason.shape, bool) if part is None else np.ascontiguousarray(part, dtype=bool)
    n_px, _, counts = reason_counts(np.ascontiguousarray(decoded.reason), np.ascontiguousarray(decoded.valid, bool),
                                    scope)
    n_lit = int(n_px - counts[1] - counts[2])
    off = int(counts[5])
    if n_lit and off > max(10, MAX_OFF_SCREEN_SHARE * n_lit):
        SW, SH = capture.screen.size_px
        raise CannotJudge("geometry", f"{100 * off / n_lit:.0f} % of the {'part' if part is not None else 'field'}'s "
                                      f"lit pixels decode to screen points beyond the stated {SW} x {SH} px screen: "
                                      "check screen.size_px")
    use = decoded.valid if part is None else decoded.valid & part
    n_use = int(np.count_nonzero(use))
    if n_use < 50 or capture.prior is None:
        return
    # The spread's percentiles from a regular subsample: tracing every sight ray of a
    # 1 MP part cost a third of a second for a check whose tolerance is a factor. Every
    # step-th pixel of ``np.nonzero(use)`` and its decoded point, read in one compiled
    # pass without the frame's index arrays (_screen_sample_numpy's arrays exactly).
    step = max(1, n_use // 65536)
    v, u, got = _screen_sample(use, step, decoded.screen_xy, n_use)
    pred = predicted_screen_xy(capture, np.stack([u, v], axis=-1))
    ok = np.isfinite(pred).all(axis=1)
    if ok.mean() < 0.5:
        raise CannotJudge("geometry", "sight rays reflected off the prior plane miss the stated screen plane: check "
                                      "screen.R and screen.t (and the prior)")
    pred, got = pred[ok], got[ok]
    sp_got, sp_pred = _spread(got), _spread(pred)
    for j, axis in enumerate("xy"):
        if sp_got[j] < 1.0 and sp_pred[j] < 1.0:
            continue      # both under a screen pixel: nothing to compare
        f = (sp_got[j] + 1e-9) / (sp_pred[j] + 1e-9)
        if not (1 / MAX_SPREAD_FACTOR <= f <= MAX_SPREAD_FACTOR):
            raise CannotJudge("geometry", f"the decoded screen points spread {f:.3g} times as far along {axis} as the "
                                          f"stated screen pose and pitch predict ({sp_got[j]:.3g} vs {sp_pred[j]:.3g} "
                                          "screen px): check screen.pitch_mm (mm per screen pixel), screen.R and "
                                          "screen.t")
