"""Phase fit per pixel and period, and the screen response model.

Least squares of ``I_k = A + B cos(theta + shift_k)`` for any set of at least three shifts
(equal steps take the DFT form), with clipped samples left out and refitted; a non-linear
screen response (``gamma`` or a measured table) is fitted by Gauss-Newton from the
first-harmonic solution.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from .patterns import ScreenResponse

_TWO_PI = 2.0 * np.pi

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
    def allocate(cls, size: int, dof: int) -> "_PhaseFit":
        # Only the phase needs float64 (screen px = phase * period / 2 pi); the statistics
        # are stored in float32, which halves the memory touched per pixel.
        dtypes = {"phase": np.float64, "dof_px": np.int16, "saturated": bool}
        return cls(**{k: np.empty(size, dtype=dtypes.get(k, np.float32)) for k in cls._ARRAYS}, dof=dof)

    @classmethod
    def allocate_stacked(cls, size: int, dofs, stats: bool = True) -> tuple[dict, list]:
        """The arrays of ``len(dofs)`` fits stacked, (G, size) each (one compiled call fills
        all rows), and the fits whose arrays are their rows. ``stats=False``: no ``rss`` and
        ``dof_px`` (None), which a whole field's fit never reads."""
        dtypes = {"phase": np.float64, "dof_px": np.int16, "saturated": bool}
        keys = cls._ARRAYS if stats else tuple(k for k in cls._ARRAYS if k not in ("rss", "dof_px"))
        stacked = {k: np.empty((len(dofs), size), dtype=dtypes.get(k, np.float32)) for k in keys}
        stacked.update({k: [None] * len(dofs) for k in cls._ARRAYS if k not in keys})
        return stacked, [cls(**{k: a[g] for k, a in stacked.items()}, dof=d) for g, d in enumerate(dofs)]

    @classmethod
    def empty_like(cls, f: "_PhaseFit", size: int) -> "_PhaseFit":
        out = cls.allocate(size, f.dof)
        if f.linear is not None:
            out.linear = cls.empty_like(f.linear, size)
        return out

    def store(self, sl: slice, f: "_PhaseFit") -> None:
        for k in self._ARRAYS:
            getattr(self, k)[sl] = getattr(f, k)
        if self.linear is not None:
            self.linear.store(sl, f.linear)

    def view(self, sl: slice) -> "_PhaseFit":
        out = _PhaseFit(**{k: None if getattr(self, k) is None else getattr(self, k)[sl] for k in self._ARRAYS},
                        dof=self.dof)
        out.linear = None if self.linear is None else self.linear.view(sl)
        return out


#: Pixels per block of the elementwise passes: temporaries stay in cache, and memory use is
#: bounded whatever the image size.
_BLOCK = 1 << 15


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
              precision=np.float32, gn_iterations: int = 8, need_rss: bool = True, noise_var=None) -> _PhaseFit:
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
    noise_var : callable, optional
        Noise variance of a sample by its grey value (DN -> DN^2); see
        :func:`fit_from_projection`.
    """
    shifts = np.asarray(shifts, dtype=np.float64)
    n = len(shifts)
    if n < 3:
        raise ValueError("at least three phase shifts are needed per period")
    proj, _ = _projector(shifts)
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
    xmax = X.max(axis=0) if (clip_hi is not None or clip_lo is not None) else None
    xmin = X.min(axis=0) if clip_lo is not None else None
    return fit_from_projection(coef, rss, xmax, xmin, lambda: X, shifts, response=response, clip_lo=clip_lo,
                               clip_hi=clip_hi, gn_iterations=gn_iterations, noise_var=noise_var)


def fit_from_projection(coef, rss, xmax, xmin, samples, shifts, *, response=None, clip_lo=None, clip_hi=None,
                        gn_iterations: int = 8, noise_var=None) -> _PhaseFit:
    """The rest of :func:`fit_phase` from the linear projection already made.

    ``coef`` (3, P) the projector's ``A, B cos t, B sin t``; ``rss`` (P,) or NaN; ``xmax``,
    ``xmin`` (P,) each pixel's extreme samples (None where no clipping limit is given);
    ``samples`` a callable returning the (N, P) samples, called only where clipped pixels
    are refitted or a response model is fitted. ``noise_var``, optional: the noise variance
    of a sample as a function of its grey value (DN -> DN^2); with a response model the
    phase variance then weighs each sample by its own noise (see :func:`_fit_nonlinear`).
    """
    n = len(shifts)
    _, minv = _projector(shifts)
    D = _design(shifts)
    P = coef.shape[1]
    rss = np.asarray(rss, dtype=np.float64)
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
    any_clipped = np.zeros(P, dtype=bool)
    if clip_hi is not None:
        any_clipped |= xmax >= clip_hi
    if clip_lo is not None:
        lo_all = xmax <= clip_lo
        any_clipped |= xmin <= clip_lo
        # Black in every shift: a dark pixel (no signal), not one to refit.
        if lo_all.any():
            any_clipped &= ~lo_all
            for a in (A, B, theta, var_unit):
                a[lo_all] = np.nan
            rss[lo_all] = np.nan
            dof_px[lo_all] = 0
    bad = np.flatnonzero(any_clipped)
    X = samples() if (bad.size or not (response is None or response.is_linear)) else None
    clipped = None
    if bad.size:
        clipped = refit_clipped(X, bad, D, clip_lo, clip_hi, A, B, theta, var_unit, rss, dof_px, saturated)

    linear = _PhaseFit(phase=theta, offset=A, amplitude=B, var_unit=var_unit, rss=rss, dof=n - 3,
                       dof_px=dof_px, saturated=saturated)
    if response is None or response.is_linear:
        return linear
    theta, A, B, var_unit, rss = _fit_nonlinear(X, shifts, response, theta, A, B, clipped,
                                                 gn_iterations, var_unit, rss, noise_var=noise_var)
    nonlinear = _PhaseFit(phase=theta, offset=A, amplitude=B, var_unit=var_unit, rss=rss, dof=n - 3,
                          dof_px=dof_px, saturated=saturated)
    nonlinear.linear = linear
    return nonlinear



def refit_clipped(X, bad, D, clip_lo, clip_hi, A, B, theta, var_unit, rss, dof_px, saturated):
    """Refit the pixels ``bad`` with their clipped samples left out, in place.

    ``X`` (N, P) samples, ``D`` (N, 3) design; the per-pixel outputs are written at
    ``bad``: offset, amplitude, phase (rad in [0, 2 pi)), unit variance, RSS, degrees of
    freedom and ``saturated`` (fewer than three usable samples, or a singular fit).
    Returns ``(bad, clipped samples (N, nbad) bool)`` for the response-model fit.
    """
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
    return bad, cl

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


def _fit_nonlinear(X, shifts, response, theta, A, B, clipped, iterations, var_lin, rss_lin, noise_var=None):
    """Gauss-Newton on (a, b, theta) of ``I = a + b g(theta + shift)``, g = r(0.5+0.5cos).

    Starts from the first-harmonic solution; works in pixel blocks to bound memory. Returns
    the camera-domain offset and first-harmonic amplitude for B/A, as the linear model does.

    The phase variance per unit noise variance is ``(J^T J)^-1`` at the solution. Under a
    strong response the samples that carry the phase (steep ``g``) are the bright ones,
    whose shot noise exceeds the mean level's: with ``noise_var`` (DN -> DN^2) the variance
    is the sandwich ``(J^T J)^-1 J^T diag(var_k) J (J^T J)^-1``, expressed per unit of the
    noise variance at the pixel's mean grey value, the unit the decoder multiplies it by.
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
        theta_var = inv[5]
        if noise_var is not None:
            theta_var = _sandwich_theta_variance(table, xb, w, th, a, b, d, inv, noise_var)
        # b < 0 is theta + pi with a positive amplitude.
        flip = b < 0
        th = np.where(flip, th + np.pi, th)
        b = np.abs(b)
        theta_out[sl] = np.where(good, np.mod(th, _TWO_PI), np.nan)
        var_out[sl] = np.where(good, theta_var, np.nan)
        rss_out[sl] = np.where(good, rss, np.nan)
        a_out[sl], b_out[sl] = a, b
    return theta_out, a_out + b_out * gbar, b_out * h1, var_out, rss_out



def _sandwich_theta_variance(table, x, w, th, a, b, d, inv, noise_var):
    """Phase variance per unit of the mean level's noise variance with each sample's own noise.

    ``u`` is the phase row of ``(J^T J)^-1``; the variance is ``sum_k w_k var_k (u . J_k)^2``
    over the samples, divided by the noise variance at the pixel's mean grey value.
    """
    g, dg = _profile_at(table, th[None, :] + d)
    model = a + b * g
    var_k = noise_var(model)
    j2 = b * dg
    i02, i12, i22 = inv[2], inv[4], inv[5]
    proj = i02 + i12 * g + i22 * j2                 # u . J_k, with J_k = (1, g_k, b g'_k)
    wv = var_k if w is None else w * var_k
    s = np.sum(wv * proj * proj, axis=0)
    mean = np.mean(x if w is None else np.where(w > 0, x, model), axis=0)
    return s / noise_var(mean)


def profile_harmonic_ratio(response: ScreenResponse, n: int = 1024, k: int = 2) -> float:
    """k-th over first harmonic of ``r(0.5 + 0.5 cos phi)``: what the frames show of a response."""
    phi = np.arange(n) * (_TWO_PI / n)
    g = response(0.5 + 0.5 * np.cos(phi))
    return float(np.mean(g * np.cos(k * phi)) / np.mean(g * np.cos(phi)))


@functools.lru_cache(maxsize=1)
def _gamma_table():
    gammas = np.geomspace(0.2, 8.0, 600)
    return gammas, np.array([profile_harmonic_ratio(ScreenResponse(gamma=float(g)), 256) for g in gammas])


def gamma_from_ratio(h: float) -> float:
    """The power-law gamma whose fringe profile has second-harmonic ratio ``h``."""
    g, r = _gamma_table()
    return float(np.interp(h, r, g))


def harmonic_evidence(X, shifts, fit, k: int = 2) -> tuple[float, float]:
    """Least-squares second-harmonic ratio B2 / B1 the samples show, and its weight.

    The residual of the first-harmonic fit is regressed, over all pixels given, on the
    second harmonic in phase with each pixel's fundamental (``cos 2(theta + shift)``,
    projected out of the fit's own design): the screen response's even profile puts its
    harmonics in phase with the fundamental. Needs at least four shifts; with three the
    weight is 0.
    """
    shifts = np.asarray(shifts, dtype=np.float64)
    if len(shifts) < 4:
        return math.nan, 0.0
    D = _design(shifts)
    Q, _ = np.linalg.qr(D)
    Pp = np.eye(len(shifts)) - Q @ Q.T
    u = Pp @ np.cos(k * shifts)
    w = Pp @ (-np.sin(k * shifts))
    if u @ u + w @ w < 1e-9 * len(shifts):
        return math.nan, 0.0
    Xf = np.asarray(X, dtype=np.float64)
    xu, xw = u @ Xf, w @ Xf
    c2, s2 = np.cos(k * fit.phase), np.sin(k * fit.phase)
    B = fit.amplitude
    num = B * (c2 * xu + s2 * xw)
    den = B * B * (c2 * c2 * (u @ u) + 2 * c2 * s2 * (u @ w) + s2 * s2 * (w @ w))
    ok = np.isfinite(num) & np.isfinite(den)
    d = float(np.sum(den[ok]))
    if d <= 0:
        return math.nan, 0.0
    return float(np.sum(num[ok]) / d), d


def rss_without_harmonic(X, shifts, fit) -> np.ndarray:
    """Residual sum of squares of a first-harmonic fit with the field's 2nd and 3rd harmonics out.

    An uncorrected or imperfectly stated screen response leaves harmonics in phase with
    the fundamental; with four shifts the second is the whole residual. Their field-wide
    ratios to the fundamental (two numbers for all pixels, fitted jointly by least squares:
    no pixel loses a degree of freedom) are removed before the residual is read as noise.
    Pixels the fit refitted for clipping keep the fit's own RSS. Everything is formed from
    per-pixel projections (the residual never materialises): a handful of passes over the
    pixels.
    """
    shifts = np.asarray(shifts, dtype=np.float64)
    rss = np.asarray(fit.rss, dtype=np.float64)
    n = len(shifts)
    if n < 4:
        return rss.copy()
    D = _design(shifts)
    Q, _ = np.linalg.qr(D)
    Pp = np.eye(n) - Q @ Q.T
    plain = (fit.dof_px == n - 3) & np.isfinite(fit.amplitude) & np.isfinite(fit.phase) & np.isfinite(rss)
    B = np.where(plain, fit.amplitude, 0.0).astype(np.float64)
    th = np.where(plain, fit.phase, 0.0)
    Xf = np.asarray(X, dtype=np.float64)
    basis = []      # per harmonic: (u, w) residual-space vectors
    for k in (2, 3):
        u = Pp @ np.cos(k * shifts)
        w = Pp @ (-np.sin(k * shifts))
        if u @ u + w @ w >= 1e-9 * n:
            basis.append((k, u, w))
    if not basis:
        return rss.copy()
    # r . a_k per pixel, with a_k = B (cos k th u_k + sin k th w_k) and r = Pp X.
    ra, cs = [], []
    for k, u, w in basis:
        c, s_ = np.cos(k * th), np.sin(k * th)
        cs.append((c, s_))
        ra.append(B * (c * (u @ Xf) + s_ * (w @ Xf)))
    m = len(basis)

    def aa(i, j):
        (_, ui, wi), (_, uj, wj) = basis[i], basis[j]
        (ci, si), (cj, sj) = cs[i], cs[j]
        return B * B * (ci * cj * (ui @ uj) + ci * sj * (ui @ wj) + si * cj * (wi @ uj) + si * sj * (wi @ wj))
    A = [[aa(i, j) for j in range(m)] for i in range(m)]
    G = np.array([[float(np.sum(A[i][j])) for j in range(m)] for i in range(m)])
    rhs = np.array([float(np.sum(ra[i])) for i in range(m)])
    try:
        h = np.linalg.lstsq(G, rhs, rcond=1e-10)[0]
    except np.linalg.LinAlgError:
        return rss.copy()
    out = rss.copy()
    for i in range(m):
        out = out - 2.0 * h[i] * ra[i]
        for j in range(m):
            out = out + h[i] * h[j] * A[i][j]
    return np.where(plain, np.maximum(out, 0.0), rss)
