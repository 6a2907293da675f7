"""Decoding a capture: which screen point each camera pixel sees.

The decoder fits, per pixel and per fringe period, the phase of the sinusoid the screen
showed (any set of at least three shifts, by least squares; equal steps use the DFT form),
after modelling the screen response (``gamma`` or the measured ``response`` table), with
clipped samples left out. Periods are unwrapped temporally from the coarsest (which spans
the screen) or from a Gray code, each step checked against the predicted noise, then fused
by inverse variance. Every pixel gets a reason code (``shared/interfaces.md``); nothing that
fails a check is reported valid.

Noise floor: with N equally spaced shifts, intensity noise sigma_I and fringe amplitude B,
the phase noise is ``sigma_phi = sigma_I * sqrt(2 / N) / B`` (DESIGN.md); the fit reaches it
and ``sigma_xy`` reports it per pixel.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections import defaultdict

import numpy as np

from ._errors import CaptureError
from .capture import Capture, GrayPattern, PhasePattern, UniformPattern
from .patterns import ScreenResponse, gray_to_binary

__all__ = ["Decoded", "decode", "REASONS", "fit_phase"]

#: Reason codes of ``Decoded.reason`` (interfaces.md).
REASONS = {
    0: "ok",
    1: "no signal",
    2: "low modulation",
    3: "saturated",
    4: "fringe order inconsistent",
    5: "off the screen",
    6: "ambiguous",
}
OK, NO_SIGNAL, LOW_MODULATION, SATURATED, ORDER, OFF_SCREEN, AMBIGUOUS = range(7)

_TWO_PI = 2.0 * np.pi


@dataclasses.dataclass(frozen=True)
class Decoded:
    """Decoded screen coordinates of one capture, per camera pixel.

    Attributes
    ----------
    screen_xy : (H, W, 2) float64 array
        Screen coordinate (x, y) seen by each pixel, screen px; NaN where invalid.
    valid : (H, W) bool array
        True where every decoded axis passed all checks.
    reason : (H, W) uint8 array
        0 ok, 1 no signal, 2 low modulation, 3 saturated, 4 fringe order inconsistent,
        5 off the screen, 6 ambiguous (:data:`REASONS`).
    modulation : (H, W, 2) float64 array
        Fringe amplitude over offset (B/A) of the finest period, per axis (NaN for an axis
        without phase frames).
    reflectance : (H, W) float64 array
        Black-corrected mean grey value over the sequence as a fraction of full scale (the
        seed's summed grey values, independent of the frame count).
    sigma_xy : (H, W, 2) float64 array
        Predicted standard deviation of ``screen_xy``, screen px (NaN where invalid).
    offset : (H, W) float64 array
        Black-corrected fringe offset A of the finest period, DN (mean over axes).
    noise_dn : (H, W) float64 array
        Intensity noise sigma_I used for the checks, DN.
    info : dict
        How it was decoded: periods per axis, the unwrapping route, the noise source.
    """

    screen_xy: np.ndarray
    valid: np.ndarray
    reason: np.ndarray
    modulation: np.ndarray
    reflectance: np.ndarray
    sigma_xy: np.ndarray
    offset: np.ndarray
    noise_dn: np.ndarray
    info: dict

    def arrays(self) -> dict:
        """The arrays ``defectkit decode --out`` writes."""
        return {k: getattr(self, k) for k in
                ("screen_xy", "valid", "reason", "modulation", "reflectance", "sigma_xy", "offset")}


# ----------------------------------------------------------------------------- phase fit

@dataclasses.dataclass
class _PhaseFit:
    phase: np.ndarray      # (P,) rad in [0, 2pi): theta with v = 0.5 + 0.5 cos(theta + shift)
    offset: np.ndarray     # (P,) A in DN (not black corrected)
    amplitude: np.ndarray  # (P,) B in DN (first harmonic as the camera sees it)
    var_unit: np.ndarray   # (P,) var(theta) / sigma_I**2, 1/DN**2
    rss: np.ndarray        # (P,) residual sum of squares, DN**2
    dof: int               # samples minus parameters (per pixel, where nothing clipped)
    dof_px: np.ndarray     # (P,) per-pixel degrees of freedom
    saturated: np.ndarray  # (P,) bool: fewer than three usable samples
    linear: "_PhaseFit | None" = None  # the plain-sinusoid fit, kept beside a response-model fit

    _ARRAYS = ("phase", "offset", "amplitude", "var_unit", "rss", "dof_px", "saturated")

    @classmethod
    def empty_like(cls, f: "_PhaseFit", size: int) -> "_PhaseFit":
        # Only the phase needs float64 (screen px = phase * period / 2 pi); the statistics
        # are stored in float32, which halves the memory touched per pixel.
        dtypes = {"phase": np.float64, "dof_px": np.int16, "saturated": bool}
        out = cls(**{k: np.empty(size, dtype=dtypes.get(k, np.float32)) for k in cls._ARRAYS}, dof=f.dof)
        if f.linear is not None:
            out.linear = cls.empty_like(f.linear, size)
        return out

    def store(self, sl: slice, f: "_PhaseFit") -> None:
        for k in self._ARRAYS:
            getattr(self, k)[sl] = getattr(f, k)
        if self.linear is not None:
            self.linear.store(sl, f.linear)

    def view(self, sl: slice) -> "_PhaseFit":
        out = _PhaseFit(**{k: getattr(self, k)[sl] for k in self._ARRAYS}, dof=self.dof)
        out.linear = None if self.linear is None else self.linear.view(sl)
        return out


#: Pixels per block of the elementwise passes: temporaries stay in cache, and memory use is
#: bounded whatever the image size.
_BLOCK = 1 << 15


def _fit_blocks(flat, idx, shifts, **kwargs) -> _PhaseFit:
    """:func:`fit_phase` over column blocks of ``flat[idx]`` without copying the group."""
    P = flat.shape[1]
    out = None
    for start in range(0, P, _BLOCK):
        sl = slice(start, min(P, start + _BLOCK))
        f = fit_phase(flat[idx, sl], shifts, **kwargs)
        if out is None:
            out = _PhaseFit.empty_like(f, P)
        out.store(sl, f)
    return out


def _design(shifts: np.ndarray) -> np.ndarray:
    """Rows ``[1, cos d, -sin d]``: I = A + (B cos t) cos d + (B sin t)(-sin d)."""
    return np.stack([np.ones_like(shifts), np.cos(shifts), -np.sin(shifts)], axis=1)


def _equal_steps(shifts: np.ndarray) -> bool:
    n = len(shifts)
    d = np.sort(np.mod(shifts - shifts[0], _TWO_PI))
    return n >= 3 and bool(np.allclose(d, np.arange(n) * _TWO_PI / n, atol=1e-9))


def _projector(shifts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares projector (3, N) and inverse normal matrix (3, 3) of a shift set.

    Equal steps over 2 pi give the DFT weights ``[1, 2 cos d, -2 sin d] / N`` exactly.
    """
    return _projector_cached(tuple(float(x) for x in shifts))


@functools.lru_cache(maxsize=64)
def _projector_cached(shifts: tuple) -> tuple[np.ndarray, np.ndarray]:
    shifts = np.array(shifts)
    D = _design(shifts)
    if _equal_steps(shifts):
        n = len(shifts)
        proj = np.stack([np.full(n, 1.0 / n), 2.0 * np.cos(shifts) / n, -2.0 * np.sin(shifts) / n])
        minv = np.diag([1.0 / n, 2.0 / n, 2.0 / n])
        return proj, minv
    M = D.T @ D
    if np.linalg.cond(M) > 1e8:
        raise ValueError("phase shifts do not determine a sinusoid (fewer than 3 distinct shifts)")
    minv = np.linalg.inv(M)
    return minv @ D.T, minv


def _inv3_sym(m00, m01, m02, m11, m12, m22):
    """Inverse of stacked symmetric 3x3 matrices by cofactors (vectorised, no Python loop)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        c00 = m11 * m22 - m12 * m12
        c01 = m02 * m12 - m01 * m22
        c02 = m01 * m12 - m02 * m11
        det = m00 * c00 + m01 * c01 + m02 * c02
        inv_det = 1.0 / det
        c11 = m00 * m22 - m02 * m02
        c12 = m01 * m02 - m00 * m12
        c22 = m00 * m11 - m01 * m01
        return det, [c00 * inv_det, c01 * inv_det, c02 * inv_det, c11 * inv_det, c12 * inv_det,
                     c22 * inv_det]


def _weighted_linear_fit(X, D, W):
    """Per-pixel weighted least squares of the linear fringe model.

    X (N, P) samples, D (N, 3) design, W (N, P) 0/1 weights. Returns coefficients (3, P),
    the inverse normal matrices as 6 unique entries and the determinant.
    """
    d0, d1, d2 = D[:, 0:1], D[:, 1:2], D[:, 2:3]
    m = [np.sum(W * a * b, axis=0) for a, b in
         ((d0, d0), (d0, d1), (d0, d2), (d1, d1), (d1, d2), (d2, d2))]
    r = [np.sum(W * d * X, axis=0) for d in (d0, d1, d2)]
    det, inv = _inv3_sym(*m)
    i00, i01, i02, i11, i12, i22 = inv
    coef = np.stack([i00 * r[0] + i01 * r[1] + i02 * r[2],
                     i01 * r[0] + i11 * r[1] + i12 * r[2],
                     i02 * r[0] + i12 * r[1] + i22 * r[2]])
    return coef, inv, det


def fit_phase(samples, shifts, *, response: ScreenResponse | None = None, clip_lo=None, clip_hi=None,
              precision=np.float32, gn_iterations: int = 8, need_rss: bool = True) -> _PhaseFit:
    """Fit ``I_k = a + b r(0.5 + 0.5 cos(theta + shift_k))`` per pixel.

    Parameters
    ----------
    samples : (N, P) array
        Grey values, DN, one row per phase shift.
    shifts : (N,) array
        Phase shifts, rad; any set of at least three distinct values.
    response : ScreenResponse, optional
        Screen response ``r``; a non-linear one is fitted by Gauss-Newton from the linear
        (first-harmonic) solution, so an uncorrected gamma does not bias the phase.
    clip_lo, clip_hi : float, optional
        Samples at or beyond these DN are clipped and left out; the pixel is refitted with
        the remaining samples (saturated when fewer than three remain).
    precision : dtype
        Accumulation type of the linear projection. float32 loses nothing measurable for
        8- to 16-bit data (tests compare it with float64); the phase is then formed in
        float64.
    need_rss : bool
        Compute the residual sum of squares (for noise estimation and model choice); the
        response-model fit always does.
    """
    shifts = np.asarray(shifts, dtype=np.float64)
    n = len(shifts)
    if n < 3:
        raise ValueError("at least three phase shifts are needed per period")
    proj, minv = _projector(shifts)
    D = _design(shifts)
    X = np.asarray(samples)
    P = X.shape[1]
    Xf = X if X.dtype == precision else X.astype(precision)
    coef = proj.astype(precision) @ Xf                      # (3, P): A, B cos t, B sin t
    if need_rss:
        resid = Xf - D.astype(precision) @ coef
        rss = np.einsum("ij,ij->j", resid, resid, dtype=np.float64)
        del resid
    else:
        rss = np.full(P, np.nan)
    del Xf
    dof_px = np.full(P, n - 3, dtype=np.int64)
    saturated = np.zeros(P, dtype=bool)
    A = coef[0].astype(np.float64)
    B2 = (coef[1] * coef[1] + coef[2] * coef[2]).astype(np.float64)
    B = np.sqrt(B2)
    theta = np.arctan2(coef[2], coef[1]).astype(np.float64)
    theta[theta < 0] += _TWO_PI
    if minv[1, 2] == 0.0 and minv[1, 1] == minv[2, 2]:
        var_unit = minv[1, 1] / B2                          # equal steps: 2 / (N B^2)
    else:
        s_, c_ = np.sin(theta), np.cos(theta)
        var_unit = (s_ * s_ * minv[1, 1] - 2 * s_ * c_ * minv[1, 2] + c_ * c_ * minv[2, 2]) / (B * B)

    # Clipped samples: refit only the pixels that have any, with those samples left out.
    clipped = None
    any_clipped = np.zeros(P, dtype=bool)
    xmax = X.max(axis=0) if (clip_hi is not None or clip_lo is not None) else None
    if clip_hi is not None:
        any_clipped |= xmax >= clip_hi
    if clip_lo is not None:
        lo_all = xmax <= clip_lo
        any_clipped |= X.min(axis=0) <= clip_lo
        # Black in every shift: a dark pixel (no signal), not one to refit.
        if lo_all.any():
            any_clipped &= ~lo_all
            for a in (A, B, theta, var_unit):
                a[lo_all] = np.nan
            rss[lo_all] = np.nan
            dof_px[lo_all] = 0
    bad = np.flatnonzero(any_clipped)
    if bad.size:
        Xb = X[:, bad].astype(np.float64)
        cl = np.zeros(Xb.shape, dtype=bool)
        if clip_hi is not None:
            cl |= Xb >= clip_hi
        if clip_lo is not None:
            cl |= Xb <= clip_lo
        W = (~cl).astype(np.float64)
        cb, inv, det = _weighted_linear_fit(Xb, D, W)
        nuse = W.sum(axis=0)
        scale = np.maximum(1.0, np.sum(W * D[:, 1:2] ** 2, axis=0))
        ok = (nuse >= 3) & (np.abs(det) > 1e-6 * scale ** 3) & np.isfinite(det)
        cb = np.where(ok, cb, np.nan)
        rb = W * (Xb - D @ np.nan_to_num(cb))
        rss[bad] = np.sum(rb * rb, axis=0)
        Bb = np.hypot(cb[1], cb[2])
        tb = np.mod(np.arctan2(cb[2], cb[1]), _TWO_PI)
        sb, cbs = np.sin(tb), np.cos(tb)
        A[bad], B[bad], theta[bad] = cb[0], Bb, tb
        var_unit[bad] = np.where(ok, (sb * sb * inv[3] - 2 * sb * cbs * inv[4] + cbs * cbs * inv[5]) / (Bb * Bb),
                                 np.nan)
        dof_px[bad] = np.maximum(nuse - 3, 0).astype(np.int64)
        saturated[bad] = ~ok
        clipped = (bad, cl)

    linear = _PhaseFit(phase=theta, offset=A, amplitude=B, var_unit=var_unit, rss=rss, dof=n - 3,
                       dof_px=dof_px, saturated=saturated)
    if response is None or response.is_linear:
        return linear
    theta, A, B, var_unit, rss = _fit_nonlinear(X, shifts, response, theta, A, B, clipped,
                                                 gn_iterations, var_unit, rss)
    nonlinear = _PhaseFit(phase=theta, offset=A, amplitude=B, var_unit=var_unit, rss=rss, dof=n - 3,
                          dof_px=dof_px, saturated=saturated)
    nonlinear.linear = linear
    return nonlinear


def _profile_at(table, phi):
    """g and dg/dphi at ``phi`` by linear interpolation in ``ScreenResponse.phase_profile``.

    The derivative is the interpolant's own slope, so Gauss-Newton sees a consistent model.
    The table has a power-of-two number of intervals: the period wraps with a bit mask.
    """
    m = len(table) - 1
    t = phi * (m / _TWO_PI)
    i = np.floor(t)
    f = t - i
    i = i.astype(np.int64) & (m - 1)
    g0 = table[i]
    dgi = table[i + 1] - g0
    return g0 + f * dgi, dgi * (m / _TWO_PI)


def _gn_normal_equations(table, x, w, th, a, b, d, lam=0.0):
    """Normal equations of ``x ~ a + b g(th + d)`` in (a, b, th) and the weighted RSS.

    ``w`` None means unit weights (no clipped sample), which skips every multiplication
    by it. Returns ((m00, m01, m02, m11, m12, m22), (r0, r1, r2)), rss.
    """
    g, dg = _profile_at(table, th[None, :] + d)
    r = x - (a + b * g)
    j2 = b * dg                  # d/da is 1, d/db is g
    if w is not None:
        r *= w
        wg, wj2 = w * g, w * j2
        m00 = np.sum(w, axis=0)
    else:
        wg, wj2 = g, j2
        m00 = np.full(x.shape[1], float(x.shape[0]))
    m = (m00 * (1 + lam), np.sum(wg, axis=0), np.sum(wj2, axis=0), np.sum(wg * g, axis=0) * (1 + lam),
         np.sum(wg * j2, axis=0), np.sum(wj2 * j2, axis=0) * (1 + lam))
    rhs = (np.sum(r, axis=0), np.sum(g * r, axis=0), np.sum(j2 * r, axis=0))
    rss = np.einsum("ij,ij->j", r, r)
    return (m, rhs), rss


def _fit_nonlinear(X, shifts, response, theta, A, B, clipped, iterations, var_lin, rss_lin):
    """Gauss-Newton on (a, b, theta) of ``I = a + b g(theta + shift)``, g = r(0.5+0.5cos).

    Starts from the first-harmonic solution; works in pixel blocks to bound memory. Returns
    the camera-domain offset and first-harmonic amplitude for B/A, as the linear model does.
    """
    gbar, h1 = response.fringe_profile()
    table = response.phase_profile()
    P = X.shape[1]
    theta_out = theta.copy()
    var_out = var_lin.copy()
    rss_out = rss_lin.copy()
    b_out = B / h1
    a_out = A - b_out * gbar
    block = 1 << 18
    d = shifts[:, None]
    for start in range(0, P, block):
        sl = slice(start, min(P, start + block))
        xb = X[:, sl].astype(np.float64)
        # Weights only where this block has clipped samples; otherwise every sum is plain.
        w = None
        if clipped is not None:
            bad, cl = clipped
            inside = (bad >= sl.start) & (bad < sl.stop)
            if inside.any():
                w = np.ones_like(xb)
                w[:, bad[inside] - sl.start] = (~cl[:, inside]).astype(np.float64)
        th, a, b = theta[sl].copy(), a_out[sl].copy(), b_out[sl].copy()
        good = np.isfinite(th) & np.isfinite(a) & np.isfinite(b) & (b > 0)
        th, a, b = np.where(good, th, 0.0), np.where(good, a, 0.0), np.where(good, b, 1.0)
        # Iterate only on the pixels still moving: most converge in two or three steps,
        # so later iterations cost a fraction of the first.
        act = np.flatnonzero(good)
        # A step below 1 % of the least noise the phase can have (quantisation alone,
        # 1/12 DN^2, through the linear fit's variance) changes nothing measurable.
        tol = np.maximum(0.01 * np.sqrt(np.abs(var_lin[sl]) / 12.0), 1e-9)
        tol = np.where(np.isfinite(tol), tol, 1e-9)
        for _ in range(iterations):
            if act.size == 0:
                break
            full = act.size == th.size
            xa = xb if full else xb[:, act]
            wa = None if w is None else (w if full else w[:, act])
            ta, aa, ba = th[act], a[act], b[act]
            (m, rhs), _ = _gn_normal_equations(table, xa, wa, ta, aa, ba, d, lam=1e-9)
            det, (i00, i01, i02, i11, i12, i22) = _inv3_sym(*m)
            r0, r1, r2 = rhs
            da = i00 * r0 + i01 * r1 + i02 * r2
            db = i01 * r0 + i11 * r1 + i12 * r2
            dt = i02 * r0 + i12 * r1 + i22 * r2
            step_ok = np.isfinite(da) & np.isfinite(db) & np.isfinite(dt)
            a[act] = np.where(step_ok, aa + da, aa)
            b[act] = np.where(step_ok, ba + db, ba)
            th[act] = np.where(step_ok, ta + np.clip(dt, -0.5, 0.5), ta)
            act = act[step_ok & (np.abs(dt) > tol[act])]
        (m, _), rss = _gn_normal_equations(table, xb, w, th, a, b, d)
        _, inv = _inv3_sym(*m)
        # b < 0 is theta + pi with a positive amplitude.
        flip = b < 0
        th = np.where(flip, th + np.pi, th)
        b = np.abs(b)
        theta_out[sl] = np.where(good, np.mod(th, _TWO_PI), np.nan)
        var_out[sl] = np.where(good, inv[5], np.nan)
        rss_out[sl] = np.where(good, rss, np.nan)
        a_out[sl], b_out[sl] = a, b
    return theta_out, a_out + b_out * gbar, b_out * h1, var_out, rss_out


# ------------------------------------------------------------------------------ noise

def _chi2_median_ratio(dof: np.ndarray) -> np.ndarray:
    """median(chi2_k) / k, for turning a median of residual variances into sigma**2.

    median(chi2_k) = 2 P^-1(k/2, 1/2) (the regularised incomplete gamma's inverse):
    scipy.special, not scipy.stats, whose import alone costs an inline process ~0.5 s.
    """
    from scipy.special import gammaincinv

    dof = np.maximum(np.asarray(dof, dtype=np.float64), 1.0)
    return 2.0 * gammaincinv(dof / 2.0, 0.5) / dof


def _noise_from_residuals(level, rss, dof, usable):
    """sigma_I(level) from pooled residuals: medians in level bins, interpolated (DN)."""
    sel = usable & (dof > 0) & np.isfinite(rss) & np.isfinite(level)
    if np.count_nonzero(sel) < 16:
        return None
    s2 = rss[sel] / dof[sel] / _chi2_median_ratio(dof[sel])
    lv = level[sel]
    nb = int(min(16, max(1, np.count_nonzero(sel) // 2000)))
    edges = np.unique(np.quantile(lv, np.linspace(0, 1, nb + 1)))
    if len(edges) < 2:
        med = float(np.median(s2))
        return lambda x: np.full(np.shape(x), med)
    idx = np.clip(np.searchsorted(edges, lv, side="right") - 1, 0, len(edges) - 2)
    centres, meds = [], []
    for i in range(len(edges) - 1):
        m = idx == i
        if np.count_nonzero(m) >= 8:
            centres.append(float(np.median(lv[m])))
            meds.append(float(np.median(s2[m])))
    if not centres:
        med = float(np.median(s2))
        return lambda x: np.full(np.shape(x), med)
    # Shot noise makes variance grow with level; keep the fit monotone so a noisy bin
    # cannot make bright pixels look quieter than dark ones.
    meds = np.maximum.accumulate(np.array(meds))
    centres = np.array(centres)
    return lambda x: np.interp(x, centres, meds)


def _noise_spatial(frames) -> float:
    """sigma_I from one frame's high-pass (MAD of pixel minus its 4-neighbour mean), DN."""
    f = frames[0].astype(np.float64)
    if f.shape[0] < 3 or f.shape[1] < 3:
        return 0.0
    lap = f[1:-1, 1:-1] - 0.25 * (f[:-2, 1:-1] + f[2:, 1:-1] + f[1:-1, :-2] + f[1:-1, 2:])
    mad = np.median(np.abs(lap - np.median(lap)))
    return float(1.4826 * mad / math.sqrt(1.25))


# ------------------------------------------------------------------------------ decode

@dataclasses.dataclass
class _AxisPlan:
    phases: list            # [(period, [frame idx], [shift])], coarsest first
    gray: dict | None       # {"stripe": s, "bits": {bit: (idx, idx_inv or None)}}


def _plan(capture: Capture) -> tuple[dict, list]:
    src = capture.path or "capture"
    phase = defaultdict(list)
    gray = defaultdict(dict)
    uniform = []
    for i, e in enumerate(capture.sequence):
        if isinstance(e, PhasePattern):
            phase[(e.axis, e.period_px)].append((i, e.shift_rad))
        elif isinstance(e, GrayPattern):
            slot = gray[(e.axis, e.stripe_px)].setdefault(e.bit, [None, None])
            k = 1 if e.inverted else 0
            if slot[k] is not None:
                raise CaptureError(src, f"sequence[{i}]", f"repeats gray bit {e.bit} of axis {e.axis}")
            slot[k] = i
        elif isinstance(e, UniformPattern):
            uniform.append((i, e.level))
    plans = {}
    for axis in ("x", "y"):
        periods = sorted({p for (a, p) in phase if a == axis}, reverse=True)
        plist = []
        for p in periods:
            items = phase[(axis, p)]
            shifts = np.array([s for _, s in items])
            if len(items) < 3:
                raise CaptureError(src, "sequence", f"axis {axis} period {p:g} has {len(items)} phase frames; at least 3 are needed")
            try:
                _projector(shifts)
            except ValueError as exc:
                raise CaptureError(src, "sequence", f"axis {axis} period {p:g}: {exc}") from None
            plist.append((float(p), [i for i, _ in items], shifts))
        stripes = [s for (a, s) in gray if a == axis]
        if len(stripes) > 1:
            raise CaptureError(src, "sequence", f"axis {axis} has Gray codes of several stripe widths {sorted(stripes)}")
        g = None
        if stripes:
            bits = gray[(axis, stripes[0])]
            for b, (i0, i1) in bits.items():
                if i0 is None:
                    raise CaptureError(src, "sequence", f"axis {axis} gray bit {b} has only its inverted frame")
            levels = {lv for _, lv in uniform}
            if any(i1 is None for i0, i1 in bits.values()) and not ({0.0, 1.0} <= levels):
                raise CaptureError(src, "sequence",
                                   f"axis {axis}: gray bits need their inverted frames or white and black uniform frames")
            present = sorted(bits)
            if present != list(range(present[0], present[0] + len(present))):
                raise CaptureError(src, "sequence", f"axis {axis} gray bits {present} are not contiguous")
            g = {"stripe": float(stripes[0]), "bits": {b: tuple(v) for b, v in bits.items()}}
        if plist or g:
            plans[axis] = _AxisPlan(plist, g)
    if not plans:
        raise CaptureError(src, "sequence", "holds no phase or gray frames: nothing to decode")
    return plans, uniform


def decode(capture: Capture, *, noise_dn=None, min_snr: float = 5.0, min_signal_snr: float = 5.0,
           z_order: float = 5.0, fuse: bool = True, linearize: bool = True,
           max_periods: int | None = None, precision=np.float32, min_snr_unwrap: float = 3.0) -> Decoded:
    """Decode a capture into screen coordinates per camera pixel.

    Parameters
    ----------
    capture : Capture
        Frames and sequence (``read_capture`` or built in memory).
    noise_dn : float or (H, W) array, optional
        Intensity noise sigma_I, DN. Default: from ``camera.radiometry`` (read, shot and
        quantisation noise), else estimated from the fit residuals (or spatially when no
        period has more than three shifts).
    min_snr : float
        Least fringe amplitude over noise, B / sigma_I, of the finest period (reason 2).
    min_signal_snr : float
        Least black-corrected offset over noise, A / sigma_I (reason 1).
    min_snr_unwrap : float
        Least B / sigma_I of every period used (reason 2): below it a period's phase errors
        are no longer Gaussian and fringe orders through it cannot be trusted.
    z_order : float
        Unwrapping is trusted only while the reference's predicted error is below
        ``period / (2 z_order)``, and a step whose residual exceeds ``z_order`` predicted
        standard deviations is inconsistent (reason 4).
    fuse : bool
        Inverse-variance fusion of all unwrapped periods (else the finest alone).
    linearize : bool
        Model the screen response (``gamma`` / ``response``); False fits a plain sinusoid.
    max_periods : int, optional
        Use only this many periods per axis: the coarsest (needed for unwrapping) and the
        finest ones after it.
    precision : dtype
        Accumulation type of the phase projection.

    Returns
    -------
    Decoded
    """
    # Degenerate pixels (dark, clipped) give NaN on purpose; every check below treats NaN
    # as a failure (``~(x >= threshold)``), so the floating-point warnings carry no news.
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return _decode(capture, noise_dn=noise_dn, min_snr=min_snr, min_signal_snr=min_signal_snr,
                       z_order=z_order, fuse=fuse, linearize=linearize, max_periods=max_periods,
                       precision=precision, min_snr_unwrap=min_snr_unwrap)


def _decode(capture, *, noise_dn, min_snr, min_signal_snr, z_order, fuse, linearize, max_periods,
            precision, min_snr_unwrap):
    plans, uniform = _plan(capture)
    frames = capture.frames
    F, H, W = frames.shape
    P = H * W
    flat = frames.reshape(F, P)
    meta = capture.meta
    rad = meta.camera.radiometry
    black = float(rad.black_dn) if rad is not None else 0.0
    full = capture.full_scale
    response = ScreenResponse.from_screen(meta.screen) if linearize else ScreenResponse()
    screen_size = {"x": meta.screen.size_px[0], "y": meta.screen.size_px[1]}
    for plan in plans.values():
        if max_periods is not None and len(plan.phases) > max_periods:
            # Keep the coarsest (it makes the coordinate absolute) and the finest others.
            ph = plan.phases
            plan.phases = [ph[0]] + ph[len(ph) - (max_periods - 1):] if max_periods > 1 else [ph[-1]]

    have_radiometry = rad is not None and (rad.read_noise_dn > 0 or bool(rad.e_per_dn))
    # Residuals are needed only to estimate the noise or to choose the response model; then
    # the fits are kept for a second pass, else each block is fitted and judged at once.
    two_pass = (noise_dn is None and not have_radiometry) or not response.is_linear
    fit_kwargs = dict(response=response, clip_lo=0 if black > 0.5 else None,  # 0 below black: clipped
                      clip_hi=capture.saturation_dn, precision=precision, need_rss=two_pass)

    def fit_block(sl):
        return {(axis, p): fit_phase(flat[idx, sl], shifts, **fit_kwargs)
                for axis, plan in plans.items() for p, idx, shifts in plan.phases}

    q2 = 1.0 / 12.0
    noise_source = "given" if noise_dn is not None else "radiometry" if have_radiometry else None
    given = None
    if noise_dn is not None:
        given = np.broadcast_to(np.asarray(noise_dn, dtype=np.float64), (H, W)).reshape(P)
    response_model = "linear" if response.is_linear else "response"
    level_model = None
    fits_all = None
    if two_pass:
        fits_all = {}
        for start in range(0, P, _BLOCK):
            sl = slice(start, min(P, start + _BLOCK))
            for k, f in fit_block(sl).items():
                if k not in fits_all:
                    fits_all[k] = _PhaseFit.empty_like(f, P)
                fits_all[k].store(sl, f)
        if not response.is_linear and _prefers_linear(fits_all):
            response_model = "linear (frames are sinusoidal: the stated response does not fit them)"
            fits_all = {k: (f.linear if f.linear is not None else f) for k, f in fits_all.items()}
        if noise_source is None:
            level = _level(fits_all, black, P)
            rss = np.zeros(P)
            dof = np.zeros(P)
            for f in fits_all.values():
                ok = np.isfinite(f.rss)
                rss += np.where(ok, f.rss, 0.0)
                dof += np.where(ok, f.dof_px, 0)
            level_model = _noise_from_residuals(level, rss, dof, level > 0)
            noise_source = "residuals" if level_model is not None else "spatial"
            spatial = math.hypot(_noise_spatial(frames), math.sqrt(q2)) if level_model is None else None
            if level_model is None:
                level_model = lambda x: np.full(np.shape(x), spatial ** 2)  # noqa: E731

    # The stated radiometry is a floor, not a promise: flicker, vibration or model misfit
    # add noise the sensor model does not know. Check it against the fit residuals on a
    # sample of lit pixels and inflate it when the data are noisier.
    noise_factor = 1.0
    if noise_source == "radiometry" and not two_pass:
        noise_factor = _radiometry_check(flat, plans, fit_kwargs, rad, black, q2)
        if noise_factor > 1.0:
            noise_source = f"radiometry x {noise_factor:.2f} (residuals exceed it)"

    def sigma_block(fb, sl):
        if given is not None:
            sig = given[sl].astype(np.float64)
        else:
            level = _level(fb, black, sl.stop - sl.start)
            if noise_source.startswith("radiometry"):
                shot = np.maximum(level, 0.0) / rad.e_per_dn if rad.e_per_dn else 0.0
                sig = np.sqrt(rad.read_noise_dn ** 2 + shot + q2) * noise_factor
            else:
                sig = np.sqrt(np.maximum(level_model(level), 0.0) + q2)
        return np.maximum(sig, math.sqrt(q2))

    # Reflectance over the whole sequence; float32 sums of up to 256 16-bit frames are exact.
    mean = np.sum(flat, axis=0, dtype=np.float32 if F <= 256 else np.float64).astype(np.float64) / F
    reflectance = (mean - black) / max(full - black, 1.0)

    reason = np.zeros(P, dtype=np.uint8)
    screen_xy = np.full((P, 2), np.nan)
    sigma_xy = np.full((P, 2), np.nan)
    modulation = np.full((P, 2), np.nan)
    offset = np.zeros(P)
    sigma = np.zeros(P)
    opts = dict(black=black, min_snr=min_snr, min_signal_snr=min_signal_snr, z_order=z_order, fuse=fuse,
                screen_size=screen_size, min_snr_unwrap=min_snr_unwrap)

    def run_block(start):
        sl = slice(start, min(P, start + _BLOCK))
        fb = fit_block(sl) if fits_all is None else {k: f.view(sl) for k, f in fits_all.items()}
        sigma[sl] = sigma_block(fb, sl)
        _judge_block(plans, fb, flat[:, sl], uniform, sigma[sl], mean[sl],
                     out=(reason[sl], screen_xy[sl], sigma_xy[sl], modulation[sl], offset[sl]), **opts)

    for start in range(0, P, _BLOCK):
        run_block(start)

    info = {"axes": {axis: {"periods": [p for p, _, _ in plan.phases], "route": _route(plan, screen_size[axis])}
                     for axis, plan in plans.items()},
            "noise": noise_source, "black_dn": black, "response_model": response_model}
    valid = reason == 0
    return Decoded(
        screen_xy=screen_xy.reshape(H, W, 2),
        valid=valid.reshape(H, W),
        reason=reason.reshape(H, W),
        modulation=modulation.reshape(H, W, 2),
        reflectance=reflectance.reshape(H, W),
        sigma_xy=sigma_xy.reshape(H, W, 2),
        offset=offset.reshape(H, W),
        noise_dn=sigma.reshape(H, W),
        info=info,
    )


def _radiometry_check(flat, plans, fit_kwargs, rad, black, q2, runs: int = 8, run: int = 512) -> float:
    """Ratio (>= 1) by which the fit residuals exceed the radiometric noise model.

    Fitted on ``runs`` contiguous runs of ``run`` pixels spread over the field (contiguous
    runs are cheap to gather from a large stack); only pixels with fringes count, and only
    a clear excess (above 1.3 in standard deviation) changes anything.
    """
    P = flat.shape[1]
    if not any(len(idx) > 3 for plan in plans.values() for _, idx, _ in plan.phases):
        return 1.0
    starts = np.linspace(0, max(P - run, 0), runs).astype(np.int64)
    cols = np.unique(np.concatenate([np.arange(s0, min(P, s0 + run)) for s0 in starts]))
    kw = dict(fit_kwargs, need_rss=True)
    ratios = []
    for plan in plans.values():
        for _, idx, shifts in plan.phases:
            if len(idx) <= 3:
                continue
            f = fit_phase(flat[np.ix_(idx, cols)], shifts, **kw)
            level = np.maximum(f.offset - black, 0.0)
            pred = rad.read_noise_dn ** 2 + (level / rad.e_per_dn if rad.e_per_dn else 0.0 * level) + q2
            lit = np.isfinite(f.rss) & (f.dof_px > 0) & (f.amplitude > 3.0 * np.sqrt(pred)) & ~f.saturated
            if np.count_nonzero(lit) >= 32:
                r = f.rss[lit] / f.dof_px[lit] / pred[lit] / _chi2_median_ratio(f.dof_px[lit])
                ratios.append(float(np.median(r)))
    if not ratios:
        return 1.0
    k = float(np.sqrt(np.median(ratios)))
    return k if k > 1.3 else 1.0


def _level(fits, black, size):
    """Mean black-corrected fringe offset over all periods, DN: the level noise depends on."""
    level = np.zeros(size)
    for f in fits.values():
        level += np.nan_to_num(f.offset - black)
    return level / max(len(fits), 1)


def _prefers_linear(fits) -> bool:
    """True when plain sinusoids fit the frames better than the stated screen response.

    A station that shows patterns pre-compensated for its screen's response delivers plain
    sinusoids, whose residuals under the response model are far larger than under the
    linear one. Judged on pixels with fringes (dark background fits either model); with no
    residual degrees of freedom (three shifts) the stated response is kept.
    """
    rss_resp = rss_lin = 0.0
    judged = False
    for f in fits.values():
        if f.linear is None or f.dof <= 0:
            continue
        amp = f.linear.amplitude
        lit = np.isfinite(amp) & (amp > 0.2 * np.nanpercentile(amp, 99)) & np.isfinite(f.rss)
        if np.count_nonzero(lit):
            rss_resp += float(np.median(f.rss[lit]))
            rss_lin += float(np.median(f.linear.rss[lit]))
            judged = True
    return judged and rss_lin < rss_resp


def _route(plan: _AxisPlan, S: int) -> str:
    """How an axis is made absolute, for ``Decoded.info``."""
    phases = plan.phases
    gray_spans = plan.gray is not None and _gray_span(plan.gray) >= S
    phase_spans = bool(phases) and phases[0][0] >= S
    if plan.gray is not None and (gray_spans or not phase_spans):
        r = f"gray (stripe {plan.gray['stripe']:g} px, bits {sorted(plan.gray['bits'])})"
        return r if gray_spans else f"ambiguous: {r} spans {_gray_span(plan.gray):g} px < screen {S} px"
    if phase_spans:
        return f"temporal unwrapping from period {phases[0][0]:g} px"
    return f"ambiguous: coarsest period {phases[0][0]:g} px < screen {S} px and no Gray code"


def _judge_block(plans, fits, flat, uniform, sigma, mean, *, out, black, min_snr, min_signal_snr, z_order,
                 fuse, screen_size, min_snr_unwrap):
    """Checks, unwrapping and fusion for one block of pixels, written into ``out`` views."""
    reason, screen_xy, sigma_xy, modulation, offset = out
    P = sigma.shape[0]

    def flag(mask, code):
        m = mask & (reason == 0)
        reason[m] = code

    signal_level = np.full(P, np.inf)
    for f in fits.values():
        signal_level = np.minimum(signal_level, f.offset - black)
    if not fits:
        signal_level = mean - black
    # A pixel clipped in most shifts has plenty of light: call it saturated, not dark.
    for f in fits.values():
        flag(f.saturated, SATURATED)
    flag(~(signal_level >= min_signal_snr * sigma), NO_SIGNAL)

    offsets = []
    for axis, plan in plans.items():
        j = {"x": 0, "y": 1}[axis]
        S = screen_size[axis]
        if plan.phases:
            finest = fits[(axis, plan.phases[-1][0])]
            modulation[:, j] = finest.amplitude / (finest.offset - black)
            offsets.append(finest.offset - black)
            flag(~(finest.amplitude >= min_snr * sigma), LOW_MODULATION)

        c_ref, s_ref, fused_num, fused_den = None, None, None, None
        phases = list(plan.phases)
        gray_spans = plan.gray is not None and _gray_span(plan.gray) >= S
        phase_spans = bool(phases) and phases[0][0] >= S
        if plan.gray is not None and (gray_spans or not phase_spans):
            code = _gray_decode(plan.gray, flat, uniform, sigma)
            c_ref, s_ref = _gray_reference(code)
            if not gray_spans:
                flag(np.ones(P, dtype=bool), AMBIGUOUS)
            if phases:
                p0 = phases[0][0]
                f0 = fits[(axis, p0)]
                c0, s0, bad = _gray_to_phase(code, f0, p0, sigma, z_order)
                flag(bad, ORDER)
                phases = phases[1:]
                c_ref, s_ref = c0, s0
                fused_num, fused_den = c0 / s0 ** 2, 1.0 / s0 ** 2
        else:
            p0 = phases[0][0]
            if p0 < S:
                flag(np.ones(P, dtype=bool), AMBIGUOUS)
            f0 = fits[(axis, p0)]
            lo = (S - 1) / 2.0 - p0 / 2.0
            c0 = f0.phase * (p0 / _TWO_PI)                 # in [0, p0): wrap into [lo, lo + p0)
            c_ref = np.where(c0 >= lo + p0, c0 - p0, c0)
            s_ref = np.sqrt(f0.var_unit) * sigma * (p0 / _TWO_PI)
            fused_den = 1.0 / s_ref ** 2
            fused_num = c_ref * fused_den
            phases = phases[1:]

        for p, _, _ in plan.phases:
            # A period too weak to carry its own phase cannot carry the fringe order either:
            # its errors are not the Gaussian ones the order checks assume.
            flag(~(fits[(axis, p)].amplitude >= min_snr_unwrap * sigma), LOW_MODULATION)
        for p, _, _ in phases:
            f = fits[(axis, p)]
            s_i = np.sqrt(f.var_unit) * sigma * (p / _TWO_PI)
            c_wr = f.phase * (p / _TWO_PI)
            c_i = c_wr + np.rint((c_ref - c_wr) / p) * p
            # A reference too uncertain to place this period's fringe order, or a step that
            # disagrees with it beyond the predicted noise: the order cannot be trusted.
            d = c_i - c_ref
            v_ref = s_ref * s_ref
            bad = ~(v_ref < (p / (2.0 * z_order)) ** 2) | ~(d * d <= (z_order * z_order) * (v_ref + s_i * s_i))
            flag(bad, ORDER)
            if fuse:
                w = 1.0 / (s_i * s_i)
                fused_num = fused_num + c_i * w
                fused_den = fused_den + w
                c_ref = fused_num / fused_den
                s_ref = 1.0 / np.sqrt(fused_den)
            else:
                c_ref, s_ref = c_i, s_i

        flag(~np.isfinite(c_ref) | ~np.isfinite(s_ref), LOW_MODULATION)
        flag(~((c_ref >= -0.5) & (c_ref <= S - 0.5)), OFF_SCREEN)
        screen_xy[:, j] = c_ref
        sigma_xy[:, j] = s_ref

    offset[:] = (sum(offsets) / len(offsets)) if offsets else mean - black
    bad = reason != 0
    screen_xy[bad] = np.nan
    sigma_xy[bad] = np.nan


# ------------------------------------------------------------------------------ Gray code

def _gray_margins(gray, flat, uniform, sigma):
    """Per bit: signed margin (bit 1 positive) in units of its noise, (n_bits, P)."""
    bits = sorted(gray["bits"])
    white = [i for i, lv in uniform if lv == 1.0]
    black = [i for i, lv in uniform if lv == 0.0]
    thr = None
    if white and black:
        thr = 0.5 * (flat[white].astype(np.float64).mean(0) + flat[black].astype(np.float64).mean(0))
    margins = []
    for b in bits:
        i0, i1 = gray["bits"][b]
        x0 = flat[i0].astype(np.float64)
        if i1 is not None:
            margins.append((x0 - flat[i1]) / (np.sqrt(2.0) * sigma))
        else:
            margins.append((x0 - thr) / sigma)
    return bits, np.array(margins)


def _gray_code_index(bits, margins, stripe):
    """Code index and effective stripe from the (contiguous) bits present."""
    b_lo = bits[0]
    if bits != list(range(b_lo, b_lo + len(bits))):
        raise ValueError(f"gray bits {bits} are not contiguous")
    g = np.zeros(margins.shape[1], dtype=np.int64)
    for k, b in enumerate(bits):
        g |= (margins[k] > 0).astype(np.int64) << (b - b_lo)
    return gray_to_binary(g), stripe * 2 ** b_lo


def _gray_span(gray) -> float:
    """Screen extent the Gray code numbers uniquely, px."""
    bits = sorted(gray["bits"])
    return gray["stripe"] * 2 ** bits[0] * 2 ** len(bits)


def _gray_decode(gray, flat, uniform, sigma):
    """Bits present, their margins, the code index and the effective stripe, once per block."""
    bits, margins = _gray_margins(gray, flat, uniform, sigma)
    k, s_eff = _gray_code_index(bits, margins, gray["stripe"])
    return bits, margins, k, s_eff


def _gray_reference(code):
    """Stripe centres and their uniform-distribution standard deviation, screen px."""
    _, _, k, s_eff = code
    c = (k + 0.5) * s_eff
    return c, np.full(c.shape, s_eff / math.sqrt(12.0))


def _gray_to_phase(code, f0, p0, sigma, z_order):
    """Unwrap the coarsest phase period from the Gray code.

    Stripes of at most half the period: rounding from the stripe centre (the error bound
    s/2 plus the blur at a boundary stays below p/2). Stripes equal to the period (code
    boundaries at the phase wraps, the common design): the phase gives the position within
    the period; near a wrap the boundary whose flipping bit is weaker is the one the pixel
    is at, and the phase picks the side.
    """
    bits, margins, k, s_eff = code
    c_ref = (k + 0.5) * s_eff
    s0 = np.sqrt(f0.var_unit) * sigma * p0 / _TWO_PI
    cw = f0.phase * p0 / _TWO_PI
    bad = np.zeros(k.size, dtype=bool)
    if s_eff <= p0 / 2.0 * (1 + 1e-9):
        m = np.rint((c_ref - cw) / p0)
        c = cw + m * p0
        with np.errstate(invalid="ignore"):
            bad |= ~(np.abs(c - c_ref) <= s_eff / 2.0 + z_order * s0 + 0.25 * (p0 - s_eff))
        return c, s0, bad
    if abs(s_eff - p0) <= 1e-9 * p0:
        absm = np.abs(margins)

        def boundary_bit_margin(code):
            # Bit that flips between code-1 and code: its lowest set bit (Gray property).
            code = np.maximum(code, 1)
            low = (code & -code).astype(np.int64)
            bit = np.log2(low).astype(np.int64)
            bit = np.clip(bit, 0, len(bits) - 1)
            return absm[bit, np.arange(code.size)]

        mL = boundary_bit_margin(k)           # left boundary of stripe k
        mR = boundary_bit_margin(k + 1)       # right boundary of stripe k
        strongest = absm.max(axis=0)
        f = cw / p0                            # in [0, 1)
        m = k.astype(np.float64).copy()
        near_left = f < 0.25
        near_right = f > 0.75
        weakR = (mR < mL) & (mR < 0.5 * strongest)
        weakL = (mL < mR) & (mL < 0.5 * strongest)
        m = np.where(near_left & weakR, k + 1, m)
        m = np.where(near_right & weakL, k - 1, m)
        return cw + m * p0, s0, bad
    bad[:] = True
    return np.full(k.size, np.nan), s0, bad
