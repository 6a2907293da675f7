"""Compiled per-pixel kernels of the decoder (numba): the phase projection of every period
in one pass over the frames, temporal unwrapping and fusion.

The projection reads each frame once per block of pixels and accumulates every period's
``A, B cos t, B sin t`` (the least-squares projector's rows), each period's extreme
samples (for clipping) and the sum of all frames; numpy's per-period matrix products read
the stack once per period, in float32 copies.

The decoder's unwrapping (:mod:`defectkit._unwrap`) is a chain of a dozen pointwise steps
per period; written as whole-field numpy expressions it made some 300 passes over float64
fields at 1 MP, 13x the float32 floor on its own. These kernels run each step once per
pixel with the temporaries in registers. They compute exactly what the module text of
:mod:`defectkit._unwrap` describes; ``tests/test_unwrap_kernels.py`` holds the vectorised
numpy formulation they replaced and compares the two.

Kernels with whole-field outputs come in two forms: ``name_into(..., outputs)`` writes
into arrays the caller allocates with numpy (the decoder's use: numpy puts large arrays on
transparent huge pages where the system offers them, while numba's own allocations fault
in every 4 kB page, at 1 MP as much system time as the arithmetic), and ``name(...)``
allocates them and calls it (the tests' and the reference's form).

Compiled on first use and cached on disk (``cache=True``), so a station pays the compile
once per installation, not once per process. Nothing here is imported until a capture is
decoded: a refused capture never loads numba.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_BIG = 1e29


@njit(cache=True, error_model="numpy", nogil=True)
def _project_into(frames, start, group, weights, coef, hi, lo, total):
    """:func:`project_block` of pixels ``start : start + n`` into ``coef`` (G, 3, n), ``hi,
    lo`` (G, n) and ``total`` (n,), which it initialises."""
    F = frames.shape[0]
    n = total.shape[0]
    coef[:] = 0.0
    hi[:] = -np.inf
    lo[:] = np.inf
    total[:] = 0.0
    k = 0
    while k < F:
        row = frames[k, start:start + n]
        g = group[k]
        if g < 0:
            for i in range(n):
                total[i] += np.float32(row[i])
            k += 1
            continue
        if k + 1 < F and group[k + 1] == g:
            # two frames of one period in one pass: the accumulators are read and written
            # once for both, the sums formed in the same order as frame by frame
            row2 = frames[k + 1, start:start + n]
            w0 = weights[k, 0]
            w1 = weights[k, 1]
            w2 = weights[k, 2]
            u0 = weights[k + 1, 0]
            u1 = weights[k + 1, 1]
            u2 = weights[k + 1, 2]
            a0 = coef[g, 0]
            a1 = coef[g, 1]
            a2 = coef[g, 2]
            h = hi[g]
            m = lo[g]
            for i in range(n):
                x = np.float32(row[i])
                y = np.float32(row2[i])
                a0[i] = (a0[i] + w0 * x) + u0 * y
                a1[i] = (a1[i] + w1 * x) + u1 * y
                a2[i] = (a2[i] + w2 * x) + u2 * y
                total[i] = (total[i] + x) + y
                hv = h[i]
                mv = m[i]
                hv = x if x > hv else hv
                mv = x if x < mv else mv
                h[i] = y if y > hv else hv
                m[i] = y if y < mv else mv
            k += 2
            continue
        w0 = weights[k, 0]
        w1 = weights[k, 1]
        w2 = weights[k, 2]
        a0 = coef[g, 0]
        a1 = coef[g, 1]
        a2 = coef[g, 2]
        h = hi[g]
        m = lo[g]
        for i in range(n):
            x = np.float32(row[i])
            a0[i] += w0 * x
            a1[i] += w1 * x
            a2[i] += w2 * x
            total[i] += x
            # selects, not conditional stores: the loop then vectorises (NaN never wins,
            # as before)
            hv = h[i]
            mv = m[i]
            h[i] = x if x > hv else hv
            m[i] = x if x < mv else mv
        k += 1


@njit(cache=True, error_model="numpy", nogil=True)
def project_block(frames, start, stop, group, weights, n_groups):
    """Least-squares projections of every period over pixels ``start:stop``.

    ``frames`` (F, P) any real dtype; ``group`` (F,) int64: the period each frame belongs
    to (-1: none); ``weights`` (F, 3) float32: the frame's column of its period's projector.
    Returns ``coef`` (G, 3, n) float32 (A, B cos t, B sin t), the largest and smallest
    sample of each period ``hi, lo`` (G, n) float32, and the sum of all F frames (n,)
    float32.
    """
    n = stop - start
    coef = np.empty((n_groups, 3, n), np.float32)
    hi = np.empty((n_groups, n), np.float32)
    lo = np.empty((n_groups, n), np.float32)
    total = np.empty(n, np.float32)
    _project_into(frames, start, group, weights, coef, hi, lo, total)
    return coef, hi, lo, total


# atan(a) ~ a * sum_k _ATAN_C[k] a^(2k) on [0, 1]: the minimax polynomial of degree 17 in
# absolute error (Lawson's algorithm on 6000 Chebyshev-spaced points), max |error| 5.8e-9
# rad, checked on a million points in tests/test_decode_kernel_math.py. Degree 17 on the octant
# needs no second range reduction (a degree-15 fit errs by 3.7e-8, degree 13 by 2.5e-7).
_ATAN_C = (0.9999998863829139, -0.3333259702776178, 0.19985906760561975, -0.14161229150057025,
           0.10498945896258638, -0.07234856950037562, 0.03978121818925928, -0.01440135432137177,
           0.00245672361295471)
_ATAN_C0, _ATAN_C1, _ATAN_C2, _ATAN_C3, _ATAN_C4, _ATAN_C5, _ATAN_C6, _ATAN_C7, _ATAN_C8 = _ATAN_C
_HALF_PI = 0.5 * math.pi


@njit(cache=True, error_model="numpy", inline="always")
def fast_atan2(y, x):
    """``arctan2(y, x)`` in float64 by octant reduction and :data:`_ATAN_C`; max error 6e-9 rad.

    Written without calls or data-dependent branches (the selects become blends), so a
    loop over pixels vectorises: glibc's ``atan2f`` is a call per element, at 1 MP and six
    periods some 150 ms, more than the rest of the fit. Signs follow ``np.arctan2``: a
    signed zero ``y`` gives a signed result, ``x = -0`` counts as negative (``(+-0, -0)``
    gives ``+-pi``). NaN in, NaN out; two infinities give NaN (numpy gives an odd multiple
    of pi/4: the decoder's projections are finite).
    """
    ax = abs(x)
    ay = abs(y)
    swap = ay > ax
    mx = ay if swap else ax
    mn = ax if swap else ay
    a = mn / mx if mx > 0.0 else 0.0
    s = a * a
    p = _ATAN_C8
    p = p * s + _ATAN_C7
    p = p * s + _ATAN_C6
    p = p * s + _ATAN_C5
    p = p * s + _ATAN_C4
    p = p * s + _ATAN_C3
    p = p * s + _ATAN_C2
    p = p * s + _ATAN_C1
    p = p * s + _ATAN_C0
    r = a * p
    r = _HALF_PI - r if swap else r
    r = math.pi - r if math.copysign(1.0, x) < 0.0 else r
    r = math.copysign(r, y)
    return r if (x == x and y == y) else math.nan


@njit(cache=True, error_model="numpy", inline="always")
def _wrap_to(e, p):
    return e - p * math.floor(e / p + 0.5)


@njit(cache=True, error_model="numpy", inline="always")
def _nanmax2(a, b):
    # np.maximum: NaN wins
    if a != a or b != b:
        return math.nan
    return a if a >= b else b


@njit(cache=True, error_model="numpy", nogil=True)
def linear_fit_block(coef, theta, hi, lo, clip_lo, clip_hi, minv, equal_steps, start,
                     phase, offset, amplitude, var_unit, saturated, refit, r0):
    """The linear fit's per-pixel statistics from a block's projection, written at ``start``.

    ``coef`` (3, n) float32 from :func:`project_block`, ``theta`` (n,) its ``arctan2``
    (float32 or float64); ``hi, lo`` (n,) the period's extreme samples and
    ``clip_lo, clip_hi`` the clipping limits (NaN: none). Writes phase (rad in [0, 2 pi)),
    offset A, amplitude B, the phase variance per unit noise variance (``minv`` the
    inverse normal matrix), and marks in ``refit[r0:r0 + n]`` the pixels with a clipped
    sample (black in every shift: dark, NaN, not refitted). Returns their count. The
    residual and degrees of freedom of the whole field are not formed (nothing reads them;
    their stores were a sixth of the fit's time).
    """
    n = coef.shape[1]
    m11 = minv[1, 1]
    m12 = minv[1, 2]
    m22 = minv[2, 2]
    has_lo = clip_lo == clip_lo
    has_hi = clip_hi == clip_hi
    nref = 0
    # Selects and bitwise logic instead of branches: the loop then vectorises.
    for i in range(n):
        j = start + i
        c1 = coef[1, i]
        c2 = coef[2, i]
        B2 = np.float64(c1 * c1 + c2 * c2)
        B = math.sqrt(B2)
        A = np.float64(coef[0, i])
        th = np.float64(theta[i])
        th = th + 2.0 * math.pi if th < 0 else th
        if equal_steps:
            vu = m11 / B2
        else:
            s_ = c2 / B
            c_ = c1 / B
            vu = (s_ * s_ * m11 - 2 * s_ * c_ * m12 + c_ * c_ * m22) / (B * B)
        h = hi[i]
        m = lo[i]
        dark = has_lo & (h <= clip_lo)
        clip = ((has_hi & (h >= clip_hi)) | (has_lo & (m <= clip_lo))) & (not dark)
        phase[j] = math.nan if dark else th
        offset[j] = math.nan if dark else A
        amplitude[j] = math.nan if dark else B
        var_unit[j] = math.nan if dark else vu
        saturated[j] = False
        refit[r0 + i] = clip
        nref += np.int64(clip)
    return nref


#: Pixels per chunk of :func:`fit_block`: every period's accumulators of a chunk (G x 5
#: rows of float32) stay in L2 while the frames stream through; at 32 k pixels they were
#: 2.3 MB, read and written once per frame from L3.
_FIT_CHUNK = 4096


@njit(cache=True, error_model="numpy", nogil=True)
def fit_block(frames, start, stop, group, weights, n_groups, clip_lo, clip_hi, minvs, equal_steps,
              phase, offset, amplitude, var_unit, saturated, frame_sum, refit):
    """Projection and linear fit of every period over pixels ``start:stop`` in one call.

    Chunk by chunk of :data:`_FIT_CHUNK` pixels: :func:`project_block` then, per period
    ``g``, the phase (:func:`fast_atan2` of the float32 projections, in float64) and
    :func:`linear_fit_block`, written into row ``g`` of the fit arrays ((G, P) arrays, or
    tuples of G (P,) rows);
    ``frame_sum`` (P,) gets the sum of all frames and ``refit`` (G, n) marks the pixels to
    refit. Returns their count per period (G,).
    """
    ch = min(_FIT_CHUNK, stop - start)
    coef = np.empty((n_groups, 3, ch), np.float32)
    hi = np.empty((n_groups, ch), np.float32)
    lo = np.empty((n_groups, ch), np.float32)
    total = np.empty(ch, np.float32)
    theta = np.empty(ch)
    counts = np.zeros(n_groups, np.int64)
    for c0 in range(start, stop, ch):
        n = min(ch, stop - c0)
        if n < ch:
            # the ragged last chunk gets arrays of its own size (slices of the scratch would
            # not be contiguous to numba, and the loops would not vectorise)
            coef = np.empty((n_groups, 3, n), np.float32)
            hi = np.empty((n_groups, n), np.float32)
            lo = np.empty((n_groups, n), np.float32)
            total = np.empty(n, np.float32)
            theta = np.empty(n)
        _project_into(frames, c0, group, weights, coef, hi, lo, total)
        for i in range(n):
            frame_sum[c0 + i] = total[i]
        for g in range(n_groups):
            s_row = coef[g, 2]
            c_row = coef[g, 1]
            for i in range(n):
                theta[i] = fast_atan2(np.float64(s_row[i]), np.float64(c_row[i]))
            counts[g] += linear_fit_block(coef[g], theta, hi[g], lo[g], clip_lo, clip_hi, minvs[g], equal_steps[g],
                                          c0, phase[g], offset[g], amplitude[g], var_unit[g], saturated[g],
                                          refit[g], c0 - start)
    return counts


@njit(cache=True, error_model="numpy", nogil=True)
def add_offset_level(level, offset, black):
    """``level += np.nan_to_num(offset - black)`` in one pass (the difference in the offset's
    own precision, as numpy forms it with a Python float)."""
    b = offset.dtype.type(black)
    big = np.finfo(offset.dtype).max
    for i in range(level.shape[0]):
        v = offset[i] - b
        if v != v:
            v = 0.0
        elif v == np.inf:
            v = big
        elif v == -np.inf:
            v = -big
        level[i] += v


@njit(cache=True, error_model="numpy", nogil=True)
def mean_offset_level_into(offsets, black, out):
    """``decoding._level``'s mean black-corrected offset over the periods in one pass:
    per pixel ``sum_k nan_to_num(offset_k - black) / n`` (``offsets`` a tuple of the
    periods' (P,) arrays; each difference in the offset's precision, the sum in float64 in
    period order, as :func:`add_offset_level` period by period then the division)."""
    n = len(offsets)
    b = offsets[0].dtype.type(black)
    big = np.finfo(offsets[0].dtype).max
    nn = np.float64(max(n, 1))
    for i in range(out.shape[0]):
        lv = 0.0
        for k in range(n):
            v = offsets[k][i] - b
            if v != v:
                v = 0.0
            elif v == np.inf:
                v = big
            elif v == -np.inf:
                v = -big
            lv += v
        out[i] = lv / nn


@njit(cache=True, error_model="numpy", inline="always")
def _interp_interval(x, xp, j):
    """The knot interval of ``x`` for :func:`_interp_value` from the guess ``j`` (the
    previous pixel's: the level is smooth): the last knot at or below ``x``, as numpy's
    search finds it, ties included; ``j`` unchanged where ``x`` is NaN or off the knots."""
    n = xp.shape[0]
    if not (x >= xp[0] and x <= xp[n - 1]):
        return j
    while j + 1 < n and x >= xp[j + 1]:
        j += 1
    while j > 0 and x < xp[j]:
        j -= 1
    return j


@njit(cache=True, error_model="numpy", inline="always")
def _interp_value(x, xp, fp, slopes, j):
    """``np.interp(x, xp, fp)`` of one value, ``j`` from :func:`_interp_interval`, as numpy's
    C loop forms it (slopes precomputed, the knot's own value at a knot, the other end where
    the slope gives NaN; one knot: ``fp[0]`` for every ``x``, NaN included)."""
    n = xp.shape[0]
    if n == 1:
        return fp[0]
    if x != x:
        return x
    if x > xp[n - 1]:
        return fp[n - 1]
    if x < xp[0]:
        return fp[0]
    if j == n - 1 or xp[j] == x:
        return fp[j]
    # numpy: r = slope (x - xp[j]) + fp[j]; where NaN, from the other end; where still
    # NaN and the ends are equal, fp[j]. As selects (a branch on the NaN test made the
    # pass three times slower).
    s = slopes[j]
    r = s * (x - xp[j]) + fp[j]
    r2 = s * (x - xp[j + 1]) + fp[j + 1]
    r3 = fp[j] if fp[j] == fp[j + 1] else r2
    r2 = r2 if r2 == r2 else r3
    return r if r == r else r2


@njit(cache=True, error_model="numpy", nogil=True)
def _slopes(xp, fp):
    n = xp.shape[0]
    slopes = np.empty(max(n - 1, 0))
    for k in range(n - 1):
        slopes[k] = (fp[k + 1] - fp[k]) / (xp[k + 1] - xp[k])
    return slopes


@njit(cache=True, error_model="numpy", nogil=True)
def interp(x, xp, fp):
    """``np.interp(x, xp, fp)`` (the tests' form of :func:`_interp_value`)."""
    slopes = _slopes(xp, fp)
    out = np.empty(x.shape[0])
    j = 0
    for i in range(x.shape[0]):
        j = _interp_interval(x[i], xp, j)
        out[i] = _interp_value(x[i], xp, fp, slopes, j)
    return out


@njit(cache=True, error_model="numpy", nogil=True)
def sigma_from_level_into(level, xp, fp, constant, q2, floor, out):
    """Intensity noise sigma_I (P,) from the level by a residual noise model, in one pass:
    ``max(sqrt(max(model(level), 0) + q2), floor)`` with ``model`` ``np.interp(., xp, fp)``
    (``fp[0]`` everywhere where ``constant``), NaN propagating as numpy's maxima."""
    slopes = _slopes(xp, fp)
    j = 0
    for i in range(out.shape[0]):
        x = level[i]
        if constant:
            v = fp[0]
        else:
            j = _interp_interval(x, xp, j)
            v = _interp_value(x, xp, fp, slopes, j)
        v = v if (v != v or v >= 0.0) else 0.0
        s = math.sqrt(v + q2)
        out[i] = s if (s != s or not (s < floor)) else floor


@njit(cache=True, error_model="numpy", nogil=True)
def sigma_radiometry_into(level, r2, e_per_dn, q2, factor, floor, out):
    """Intensity noise sigma_I (P,) from the level by the stated radiometry, in one pass:
    ``max(sqrt(r2 + max(level, 0) / e_per_dn + q2) * factor, floor)`` (no shot term where
    ``e_per_dn`` is 0), the sums in numpy's order."""
    shot_on = e_per_dn != 0.0
    for i in range(out.shape[0]):
        lv = level[i]
        if shot_on:
            m = lv if (lv != lv or lv >= 0.0) else 0.0
            t = r2 + m / e_per_dn
        else:
            t = r2 + 0.0
        s = math.sqrt(t + q2) * factor
        out[i] = s if (s != s or not (s < floor)) else floor


@njit(cache=True, error_model="numpy", nogil=True)
def signal_flags(offsets, saturated, black, sigma, min_snr, reason, saturated_code, no_signal_code):
    """Reasons 3 (saturated in any period) and 1 (no signal) in one pass, where ``reason``
    is still 0: the smallest black-corrected offset over the periods (NaN where any is
    NaN, as ``np.minimum``) below ``min_snr * sigma``. ``offsets, saturated``: tuples of
    the periods' (P,) arrays."""
    n = len(offsets)
    for i in range(reason.shape[0]):
        if reason[i] != 0:
            continue
        sat = False
        for k in range(n):
            if saturated[k][i]:
                sat = True
        if sat:
            reason[i] = saturated_code
            continue
        lv = math.inf
        for k in range(n):
            off = offsets[k]
            v = np.float64(off[i] - off.dtype.type(black))
            if v != v or lv != lv:
                lv = math.nan
            elif v < lv:
                lv = v
        if not (lv >= min_snr * sigma[i]):
            reason[i] = no_signal_code


@njit(cache=True, error_model="numpy", nogil=True)
def period_power_into(amplitude, s2, c_noise, out):
    """``period_power`` into the outputs ``out`` the caller allocated."""
    P = amplitude.shape[0]
    low = 0
    for i in range(P):
        a = amplitude[i]
        n2 = s2[i] * c_noise
        b = a * a - n2
        out[i] = b
        if b < np.float32(100.0) * n2:
            low += 1
    return low


@njit(cache=True, error_model="numpy", nogil=True)
def period_power(amplitude, s2, c_noise):
    """Noise-corrected fringe power ``B^2 - c sigma^2`` (P,) float32 and the count of pixels
    where it is below 100 x the noise power (low modulation)."""
    out = np.empty(amplitude.shape[0], np.float32)
    low = period_power_into(amplitude, s2, c_noise, out)
    return out, low


@njit(cache=True, error_model="numpy", inline="always")
def _finite32(x):
    # np.isfinite: NaN and +-inf are not
    return x == x and x != np.inf and x != -np.inf


@njit(cache=True, error_model="numpy", nogil=True)
def _box3_line(src, n, out):
    """scipy.ndimage's ``uniform_filter1d(size=3, mode='constant', cval=0)`` of one line, as
    its C loop forms it: a running float64 sum over the zero-padded line, started as
    ``((0 + e0) + e1) + e2`` and moved by ``+ (e[l+2] - e[l-1])``, each output the sum over
    3.0 rounded to float32."""
    x0 = np.float64(src[0])
    x1 = np.float64(src[1]) if n > 1 else 0.0
    t = 0.0
    t += 0.0
    t += x0
    t += x1
    out[0] = np.float32(t / 3.0)
    for i in range(1, n):
        add = np.float64(src[i + 1]) if i + 1 < n else 0.0
        sub = np.float64(src[i - 2]) if i >= 2 else 0.0
        t += add - sub
        out[i] = np.float32(t / 3.0)


@njit(cache=True, error_model="numpy", nogil=True)
def local_power_into(B2u, H, W, out):
    """``decoding``'s 3 x 3 local fringe power (see ``_local_power`` in
    ``tests/test_decode_kernel_math.py``, the numpy and scipy formulation it replaced) into
    ``out`` (P,) float32, row by row with line buffers only, bit for bit the same.

    Over the finite values of ``B2u`` (P,) float32 (the others count as 0, with weight 0):
    the 3 x 3 box mean of the values over the box mean of the weights, each formed as
    scipy's ``uniform_filter(..., 3, mode='constant')`` forms it (axis 0, rounded to float32,
    then axis 1); where a pixel's own value is below a tenth of that mean it is kept; NaN
    where it is not finite.
    """
    # running sums down the columns (scipy's axis-0 pass), float64 as in its line buffers
    ta = np.zeros(W)
    tn = np.zeros(W)
    va = np.empty(W, np.float32)
    vn = np.empty(W, np.float32)
    ha = np.empty(W, np.float32)
    hn = np.empty(W, np.float32)
    ra = np.empty(W)
    rn = np.empty(W)
    for r in range(H):
        base = r * W
        if r == 0:
            for j in range(W):
                x0 = B2u[j]
                ok0 = _finite32(x0)
                a0 = np.float64(x0) if ok0 else 0.0
                n0 = 1.0 if ok0 else 0.0
                a1 = 0.0
                n1 = 0.0
                if H > 1:
                    x1 = B2u[W + j]
                    if _finite32(x1):
                        a1 = np.float64(x1)
                        n1 = 1.0
                t = 0.0
                t += 0.0
                t += a0
                t += a1
                ta[j] = t
                t = 0.0
                t += 0.0
                t += n0
                t += n1
                tn[j] = t
        else:
            # the rows entering and leaving the column windows (none beyond the field);
            # selects, not branches: the loops then vectorise
            if r + 1 < H:
                for j in range(W):
                    x = B2u[base + W + j]
                    f = _finite32(x)
                    ra[j] = np.float64(x) if f else 0.0
                    rn[j] = 1.0 if f else 0.0
            else:
                ra[:] = 0.0
                rn[:] = 0.0
            if r >= 2:
                for j in range(W):
                    x = B2u[base - 2 * W + j]
                    f = _finite32(x)
                    ta[j] += ra[j] - (np.float64(x) if f else 0.0)
                    tn[j] += rn[j] - (1.0 if f else 0.0)
            else:
                for j in range(W):
                    ta[j] += ra[j] - 0.0
                    tn[j] += rn[j] - 0.0
        for j in range(W):
            va[j] = np.float32(ta[j] / 3.0)
            vn[j] = np.float32(tn[j] / 3.0)
        _box3_line(va, W, ha)
        _box3_line(vn, W, hn)
        for j in range(W):
            # selects, not branches: the loop then vectorises
            x = B2u[base + j]
            nn = hn[j]
            nn = nn if nn >= np.float32(1e-6) else np.float32(1e-6)
            loc = np.float32(ha[j] / nn)
            o = x if np.float64(x) < 0.1 * np.float64(loc) else loc
            out[base + j] = o if _finite32(x) else np.float32(np.nan)


@njit(cache=True, error_model="numpy", nogil=True)
def period_variance_into(amplitude, var_unit, phase, s2, B2e, c_noise, c_var, scale, uninformative, c, v):
    """``period_variance`` into the outputs ``c, v`` the caller allocated."""
    P = amplitude.shape[0]
    for i in range(P):
        a = amplitude[i]
        B2 = a * a
        n2 = s2[i] * c_noise
        e = B2e[i]
        if e >= np.float32(3.5) * n2:
            v[i] = var_unit[i] * s2[i] * c_var * (B2 / e)
        else:
            v[i] = uninformative
        c[i] = phase[i] * scale


@njit(cache=True, error_model="numpy", nogil=True)
def period_variance(amplitude, var_unit, phase, s2, B2e, c_noise, c_var, scale, uninformative):
    """A period's wrapped coordinate (P,) px and its predicted variance (P,) px^2 float32.

    ``var_unit * sigma^2 * (period / 2 pi)^2 * B^2 / B^2_e``, and ``uninformative`` where the
    amplitude is not detected at 3 sigma (``B^2_e < 3.5`` x its noise power).
    """
    c = np.empty(amplitude.shape[0])
    v = np.empty(amplitude.shape[0], np.float32)
    period_variance_into(amplitude, var_unit, phase, s2, B2e, c_noise, c_var, scale, uninformative, c, v)
    return c, v


@njit(cache=True, error_model="numpy", nogil=True)
def chain_differences_into(c0, v0, C, Vv, periods, lo, hi, D, fin):
    """``chain_differences`` of pixels ``lo:hi`` into the outputs ``D, fin`` the caller allocated.

    Block by block of :data:`_ML_BLOCK` pixels with the level loop outside the pixel loop,
    as :func:`ml_orders_into` (:func:`_chain_step` without offsets or excess variances).
    """
    L, P = C.shape
    nb = _ML_BLOCK
    x = np.empty(nb)
    V = np.empty(nb)
    a = np.empty((L + 1, nb))
    for b0 in range(lo, hi, nb):
        n = min(nb, hi - b0)
        a0 = a[0]
        for j in range(n):
            x[j] = c0[b0 + j]
            V[j] = np.float64(v0[b0 + j])
            a0[j] = x[j]
        for k in range(L):
            p = periods[k]
            ak = a[k + 1]
            Ck = C[k]
            Vk = Vv[k]
            for j in range(n):
                ak[j], _, _, x[j], V[j] = _chain_step(x[j], V[j], Ck[b0 + j], np.float64(Vk[b0 + j]), p)
        aL = a[L]
        for k in range(L):
            ak = a[k]
            Dk = D[k]
            for j in range(n):
                Dk[b0 + j] = ak[j] - aL[j]
        for j in range(n):
            fin[b0 + j] = aL[j]


@njit(cache=True, error_model="numpy", nogil=True)
def chain_differences(c0, v0, C, Vv, periods):
    """Pass 1: greedy rounding with the predicted variances, level by level.

    ``c0, v0`` (P,) reference and its variance; ``C, Vv`` (L, P) the finer levels'
    wrapped coordinates and variances, coarsest first; ``periods`` (L,). Returns ``D``
    (L, P): each coarser level's coordinate minus the finest's (level 0 is the reference),
    and the finest's coordinate (P,).
    """
    D = np.empty(C.shape)
    fin = np.empty(C.shape[1])
    chain_differences_into(c0, v0, C, Vv, periods, 0, C.shape[1], D, fin)
    return D, fin


@njit(cache=True, error_model="numpy", nogil=True)
def _median_inplace(a, n):
    """``np.median(a[:n])`` of finite values, reordering ``a[:n]`` in place (no copy).

    Quickselect of the upper middle element (Hoare partition, middle pivot): every element
    before it is then no larger, so for even ``n`` the lower middle one is the largest of
    them and the result ``(lower + upper) / 2`` as numpy and numba form it. np.median copies
    its argument per call, which at 16 px tiles was most of the tile statistics' time.
    """
    if n == 0:
        return math.nan
    k = n >> 1
    lo = 0
    hi = n - 1
    while lo < hi:
        pivot = a[(lo + hi) >> 1]
        i = lo
        j = hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                t = a[i]
                a[i] = a[j]
                a[j] = t
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    upper = a[k]
    if n & 1:
        return upper
    lower = a[0]
    for q in range(1, k):
        lower = a[q] if a[q] > lower else lower
    return (lower + upper) / 2


@njit(cache=True, error_model="numpy", nogil=True)
def field_median_sigma(d, sel, limit, target):
    """Median and 1.4826 MAD of the finite ``d`` over ``sel``, and their count.

    Beyond ``limit`` values every ``(count // target)``-th of them in pixel order, as
    ``v = d[sel & isfinite(d)]; v[::n // target]`` takes them: two passes over the field
    and no field-sized temporaries (the mask, the gathered copy and ``|v - median|``).
    """
    P = d.shape[0]
    n = 0
    for i in range(P):
        v = d[i]
        n += np.int64(sel[i] & (abs(v) < math.inf))
    if n == 0:
        return math.nan, math.nan, 0
    step = n // target if n > limit else 1
    m = (n + step - 1) // step
    buf = np.empty(m)
    q = 0
    left = 0        # values to skip before the next one taken (no modulo per pixel)
    for i in range(P):
        v = d[i]
        if sel[i] and abs(v) < math.inf:
            if left == 0:
                buf[q] = v
                q += 1
                left = step
            left -= 1
    g_med = _median_inplace(buf, m)
    for k in range(m):
        buf[k] = abs(buf[k] - g_med)
    return g_med, 1.4826 * _median_inplace(buf, m), n


@njit(cache=True, error_model="numpy", nogil=True)
def tile_median_sigma(d, sel, H, W, t, s, min_count, g_med, g_sig):
    """Per-tile median and 1.4826 MAD of ``d`` over ``sel`` on a stride-``s`` subsample.

    ``d`` (P,) float64, ``sel`` (P,) bool, row-major (H, W); tiles of ``t x t`` px, the
    last ones ragged. A tile with fewer than ``min_count`` samples takes the field's
    ``g_med, g_sig``.
    """
    nty = -(-H // t)
    ntx = -(-W // t)
    med = np.empty((nty, ntx))
    sig = np.empty((nty, ntx))
    nb = ((t + s - 1) // s) ** 2
    for ty in range(nty):
        buf = np.empty(nb)
        dev = np.empty(nb)
        for tx in range(ntx):
            n = 0
            for r in range(ty * t, min(H, (ty + 1) * t), s):
                base = r * W
                for c in range(tx * t, min(W, (tx + 1) * t), s):
                    i = base + c
                    if sel[i]:
                        v = d[i]
                        if v == v and abs(v) != math.inf:
                            buf[n] = v
                            n += 1
            if n < min_count or n == 0:
                med[ty, tx] = g_med
                sig[ty, tx] = g_sig
                continue
            m = _median_inplace(buf, n)
            for k in range(n):
                dev[k] = abs(buf[k] - m)
            med[ty, tx] = m
            sig[ty, tx] = 1.4826 * _median_inplace(dev, n)
    return med, sig


@njit(cache=True, error_model="numpy", nogil=True)
def tile_mean(a, b, ok, H, W, t, min_count):
    """Per-tile mean of the float32 sum ``a + b`` where ``ok`` and the sum is finite and
    below 1e29 (the field's mean where a tile has too few); returns (tiles, field mean).

    Each row's pixels tile by tile (no division per pixel for the tile index: at 1 MP that
    was most of the pass); every tile's sum in the same order as pixel by pixel, so the
    result is bit for bit the same (``tests/test_unwrap_kernels.py`` keeps that form).
    """
    nty = -(-H // t)
    ntx = -(-W // t)
    sa = np.zeros((nty, ntx))
    sn = np.zeros((nty, ntx))
    for ty in range(nty):
        for r in range(ty * t, min(H, (ty + 1) * t)):
            base = r * W
            for tx in range(ntx):
                s_a = sa[ty, tx]
                s_n = sn[ty, tx]
                for c in range(tx * t, min(W, (tx + 1) * t)):
                    i = base + c
                    if ok[i]:
                        v = np.float64(a[i] + b[i])
                        if abs(v) < 1e29:
                            s_a += v
                            s_n += 1.0
                sa[ty, tx] = s_a
                sn[ty, tx] = s_n
    cnt = sn.sum()
    out = np.empty((nty, ntx))
    if cnt == 0:
        out[:] = math.nan
        return out, math.nan
    g = sa.sum() / cnt
    for ty in range(nty):
        for tx in range(ntx):
            out[ty, tx] = sa[ty, tx] / sn[ty, tx] if sn[ty, tx] >= min_count else g
    return out, g


@njit(cache=True, error_model="numpy", nogil=True)
def upsample_into(m, H, W, t, out):
    """``upsample`` into the outputs ``out`` the caller allocated.

    Per row, the two tile rows it lies between are blended once per tile column (the
    values every pixel of the row then reads: ``m[r0, i] (1 - fr) + m[r1, i] fr``, the same
    products and sums as per pixel), then each pixel blends its two tile columns: bit for
    bit the per-pixel form ``tests/test_unwrap_kernels.py`` keeps, with half its gathers.
    """
    nty, ntx = m.shape
    c0 = np.empty(W, np.int64)
    c1 = np.empty(W, np.int64)
    fc = np.empty(W)
    for c in range(W):
        cc = (c + 0.5) / t - 0.5
        i0 = min(max(int(math.floor(cc)), 0), ntx - 1)
        i1 = min(i0 + 1, ntx - 1)
        f = min(max(cc - i0, 0.0), 1.0)
        c0[c], c1[c], fc[c] = i0, i1, (0.0 if i1 == i0 else f)
    row = np.empty(ntx)
    for r in range(H):
        rr = (r + 0.5) / t - 0.5
        r0 = min(max(int(math.floor(rr)), 0), nty - 1)
        r1 = min(r0 + 1, nty - 1)
        fr = min(max(rr - r0, 0.0), 1.0)
        if r1 == r0:
            fr = 0.0
        for i in range(ntx):
            row[i] = m[r0, i] * (1 - fr) + m[r1, i] * fr
        base = r * W
        for c in range(W):
            out[base + c] = row[c0[c]] * (1 - fc[c]) + row[c1[c]] * fc[c]


@njit(cache=True, error_model="numpy", nogil=True)
def upsample(m, H, W, t):
    """Bilinear interpolation of a tile map (nty, ntx) to (H * W,), tile centres as nodes."""
    out = np.empty(H * W)
    upsample_into(m, H, W, t, out)
    return out


@njit(cache=True, error_model="numpy", inline="always")
def _level_at(k, i, L, c0, v0, C, Vv, bias, extra):
    """Level ``k`` (0: the reference) of pixel ``i`` as :func:`ml_orders` rounds it: the
    coordinate less its measured offset to the finest and the variance plus its excess
    (the finest, ``k = L``, has neither). Returns ``(coordinate, variance)``."""
    if k == 0:
        return c0[i] - bias[0, i], np.float64(v0[i]) + extra[0, i]
    if k < L:
        return C[k - 1, i] - bias[k, i], np.float64(Vv[k - 1, i]) + extra[k, i]
    return C[k - 1, i], np.float64(Vv[k - 1, i])


@njit(cache=True, error_model="numpy", inline="always")
def _chain_step(x, V, c, v, p):
    """One greedy rounding step of the estimate ``x, V`` to a level ``c, v`` of period ``p``.

    Returns the level's unwrapped coordinate, its cost ``r^2 / s`` and its margin to the
    neighbouring order ``p (p - 2 |r|) / s`` (``s = V + v``), and the updated ``x, V``.
    """
    r = _wrap_to(c - x, p)
    s = V + v
    g = V / s
    return x + r, r * r / s, p * (p - 2.0 * abs(r)) / s, x + r * g, V * (1.0 - g)


@njit(cache=True, error_model="numpy", nogil=True)
def _ml_orders_at(idx, c0, v0, C, Vv, periods, bias, extra, threshold, out, xo, Vo, do, dxo):
    """:func:`ml_orders`'s whole computation (the alternatives included) at the pixels
    ``idx``, written into its outputs."""
    L, P = C.shape
    K = L + 1
    cc = np.empty(K)
    vv = np.empty(K)
    best = np.empty(K)
    alt = np.empty(K)
    costs = np.empty(L)
    margins = np.empty(L)
    for q in range(idx.shape[0]):
        i = idx[q]
        for k in range(K):
            cc[k], vv[k] = _level_at(k, i, L, c0, v0, C, Vv, bias, extra)
        # greedy chain with each level's margin to its neighbouring order
        best[0] = cc[0]
        x = cc[0]
        V = vv[0]
        cost = 0.0
        for k in range(1, K):
            best[k], ck, margins[k - 1], x, V = _chain_step(x, V, cc[k], vv[k], periods[k - 1])
            costs[k - 1] = ck
            cost = cost + ck
        rest = 0.0
        bound = math.inf
        arg = 0
        for k in range(K - 2, -1, -1):
            bk = margins[k] - rest
            if bk < bound:
                bound = bk
                arg = k
            rest = rest + costs[k]
        dchi2 = bound
        dx = periods[arg]
        if not (bound >= threshold):
            # every level's other neighbouring order, the finer levels re-rounded
            px = cc[0]
            pV = vv[0]
            pcost = 0.0
            second = math.inf
            second_x = x
            for k in range(1, K):
                p = periods[k - 1]
                r = _wrap_to(cc[k] - px, p)
                r_alt = r - (p if r >= 0 else -p)
                for j in range(K):
                    alt[j] = best[j]
                alt[k] = px + r_alt
                s = pV + vv[k]
                g = pV / s
                ax = px + r_alt * g
                aV = pV * (1.0 - g)
                acost = pcost + r_alt * r_alt / s
                for kk in range(k + 1, K):
                    alt[kk], ck, _, ax, aV = _chain_step(ax, aV, cc[kk], vv[kk], periods[kk - 1])
                    acost = acost + ck
                better = acost < cost
                material = abs(ax - x) > math.sqrt(_nanmax2(V, aV))
                cand_cost = cost if better else acost
                cand_x = x if better else ax
                if material and cand_cost < second:
                    second = cand_cost
                    second_x = cand_x
                if better:
                    for j in range(K):
                        best[j] = alt[j]
                    x = ax
                    V = aV
                    cost = acost
                rb = best[k] - px
                pcost = pcost + rb * rb / s
                px = px + rb * g
                pV = pV * (1.0 - g)
            dchi2 = second - cost
            dx = abs(second_x - x)
        for k in range(K):
            out[k, i] = best[k] + bias[k, i] if k < L else best[k]
        xo[i] = x
        Vo[i] = V
        do[i] = dchi2
        dxo[i] = dx


#: Pixels per block of :func:`ml_orders_into`'s greedy pass: its per-pixel state (estimate,
#: costs and margins per level) lives in block arrays that stay in L1.
_ML_BLOCK = 256


@njit(cache=True, error_model="numpy", nogil=True)
def ml_orders_into(c0, v0, C, Vv, periods, bias, extra, threshold, lo, hi, out, xo, Vo, do, dxo):
    """``ml_orders`` of pixels ``lo:hi`` into the outputs ``out, xo, Vo, do, dxo`` the caller allocated.

    The greedy chain and its margins everywhere, block by block with the level loop
    outside the pixel loop (each level's step is then a plain elementwise loop, which
    vectorises); the pixels of a block whose margin is below the threshold (a few, as a
    rule) are done again with the alternatives by :func:`_ml_orders_at`.
    """
    L, P = C.shape
    K = L + 1
    nb = _ML_BLOCK
    x = np.empty(nb)
    V = np.empty(nb)
    costs = np.empty((L, nb))
    margins = np.empty((L, nb))
    rest = np.empty(nb)
    bound = np.empty(nb)
    arg = np.empty(nb, np.int64)
    pending = np.empty(nb, np.int64)
    for b0 in range(lo, hi, nb):
        n = min(nb, hi - b0)
        for j in range(n):
            c, v = _level_at(0, b0 + j, L, c0, v0, C, Vv, bias, extra)
            out[0, b0 + j] = c + bias[0, b0 + j]
            x[j] = c
            V[j] = v
        for k in range(1, K):
            p = periods[k - 1]
            ck_row = costs[k - 1]
            mk_row = margins[k - 1]
            for j in range(n):
                c, v = _level_at(k, b0 + j, L, c0, v0, C, Vv, bias, extra)
                bk, ck_row[j], mk_row[j], x[j], V[j] = _chain_step(x[j], V[j], c, v, p)
                out[k, b0 + j] = bk + bias[k, b0 + j] if k < L else bk
        for j in range(n):
            rest[j] = 0.0
            bound[j] = math.inf
            arg[j] = 0
        for k in range(K - 2, -1, -1):
            for j in range(n):
                bk = margins[k, j] - rest[j]
                if bk < bound[j]:
                    bound[j] = bk
                    arg[j] = k
                rest[j] = rest[j] + costs[k, j]
        n_pending = 0
        for j in range(n):
            i = b0 + j
            if not (bound[j] >= threshold):
                pending[n_pending] = i
                n_pending += 1
            xo[i] = x[j]
            Vo[i] = V[j]
            do[i] = bound[j]
            dxo[i] = periods[arg[j]]
        if n_pending:
            _ml_orders_at(pending[:n_pending], c0, v0, C, Vv, periods, bias, extra, threshold, out, xo, Vo, do, dxo)


@njit(cache=True, error_model="numpy", nogil=True)
def ml_orders(c0, v0, C, Vv, periods, bias, extra, threshold):
    """Pass 2: joint maximum-likelihood fringe orders of one axis.

    Level 0 is the reference ``c0, v0``; ``C, Vv`` (L, P) the finer levels. ``bias`` and
    ``extra`` (L, P) hold the measured offset to the finest level and the excess variance
    of levels 0..L-1 (the finest has neither): they are taken out of the coordinate and
    added to the variance before rounding, and the offset is put back into each level's
    unwrapped coordinate.

    Returns ``abs_raw`` (L + 1, P), each level's coordinate with its order, and ``x, V,
    dchi2, dx`` (P,) as :func:`defectkit._unwrap.ml_orders` describes.
    """
    L, P = C.shape
    out = np.empty((L + 1, P))
    xo = np.empty(P)
    Vo = np.empty(P)
    do = np.empty(P)
    dxo = np.empty(P)
    ml_orders_into(c0, v0, C, Vv, periods, bias, extra, threshold, 0, P, out, xo, Vo, do, dxo)
    return out, xo, Vo, do, dxo


@njit(cache=True, error_model="numpy", nogil=True)
def variances_and_anchor_into(Vpred, extra, abs_raw, okf, lo, hi, vp, vmin, xa):
    """``variances_and_anchor`` of pixels ``lo:hi`` into the outputs ``vp, vmin, xa`` the caller
    allocated (the maxima and ``fin_all`` over those pixels).

    Block by block of :data:`_ML_BLOCK` pixels with the level loops outside the pixel
    loops (selects, no branches: they vectorise); the maxima over ``okf`` per pixel.
    """
    K, P = Vpred.shape
    f = K - 1
    rmax = np.zeros(K)
    fin_all = True
    nb = _ML_BLOCK
    m = np.empty(nb)
    vpf = vp[f]
    af = abs_raw[f]
    for b0 in range(lo, hi, nb):
        n = min(nb, hi - b0)
        for j in range(n):
            m[j] = math.inf
        for k in range(K):
            Vk = Vpred[k]
            vpk = vp[k]
            if k < f:
                ek = extra[k]
                for j in range(n):
                    v = np.float64(Vk[b0 + j])
                    v = (v if abs(v) < math.inf else _BIG) + ek[b0 + j]
                    vpk[b0 + j] = v
                    m[j] = v if v < m[j] else m[j]
            else:
                for j in range(n):
                    v = np.float64(Vk[b0 + j])
                    v = v if abs(v) < math.inf else _BIG
                    vpk[b0 + j] = v
                    m[j] = v if v < m[j] else m[j]
        for j in range(n):
            vmin[b0 + j] = m[j]
            xa[b0 + j] = af[b0 + j]
        # the anchor: the most precise level, the finest where tied (the coarsest of the
        # others where several tie below it)
        for k in range(f - 1, -1, -1):
            vpk = vp[k]
            ak = abs_raw[k]
            for j in range(n):
                i = b0 + j
                xa[i] = ak[i] if ((vpk[i] <= m[j]) & (vpf[i] > m[j])) else xa[i]
        for j in range(n):
            i = b0 + j
            if okf[i]:
                mm = m[j]
                for k in range(K):
                    r = mm / vp[k, i]
                    if r > rmax[k]:
                        rmax[k] = r
                if not (vpf[i] <= mm):
                    fin_all = False
    return rmax, fin_all


@njit(cache=True, error_model="numpy", nogil=True)
def variances_and_anchor(Vpred, extra, abs_raw, okf):
    """Fusion's variances per level (non-finite -> _BIG, plus the excess of the coarser
    ones), their minimum and the anchor's coordinate (the most precise level, the finest
    where tied). Returns ``vp`` (K, P), ``v_min`` (P,), ``x_anchor`` (P,) and, per level,
    the largest ``v_min / vp`` over ``okf`` and whether the finest is the anchor on all of
    ``okf``."""
    K, P = Vpred.shape
    vp = np.empty((K, P))
    vmin = np.empty(P)
    xa = np.empty(P)
    rmax, fin_all = variances_and_anchor_into(Vpred, extra, abs_raw, okf, 0, P, vp, vmin, xa)
    return vp, vmin, xa, rmax, fin_all


@njit(cache=True, error_model="numpy", nogil=True)
def _row_sums(a, h):
    """Sums of ``a`` (H, W) over ``2 h + 1`` pixels along each row, zero outside."""
    H, W = a.shape
    out = np.empty((H, W))
    for r in range(H):
        s = 0.0
        for c in range(min(h, W)):
            s += a[r, c]
        for c in range(W):
            if c + h < W:
                s += a[r, c + h]
            if c - h - 1 >= 0:
                s -= a[r, c - h - 1]
            out[r, c] = s
    return out


@njit(cache=True, error_model="numpy", nogil=True)
def _column_sums(a, h):
    """Sums of ``a`` (H, W) over ``2 h + 1`` pixels down each column, zero outside (row-major passes)."""
    H, W = a.shape
    out = np.empty((H, W))
    acc = np.zeros(W)
    for r in range(min(h, H)):
        for c in range(W):
            acc[c] += a[r, c]
    for r in range(H):
        if r + h < H:
            for c in range(W):
                acc[c] += a[r + h, c]
        if r - h - 1 >= 0:
            for c in range(W):
                acc[c] -= a[r - h - 1, c]
        for c in range(W):
            out[r, c] = acc[c]
    return out


@njit(cache=True, error_model="numpy", nogil=True)
def _sums_along_row(d, h, out):
    """:func:`_row_sums` of one row ``d`` (W,) into ``out`` (W,)."""
    W = d.shape[0]
    s = 0.0
    for c in range(min(h, W)):
        s += d[c]
    for c in range(W):
        if c + h < W:
            s += d[c + h]
        if c - h - 1 >= 0:
            s -= d[c - h - 1]
        out[c] = s


@njit(cache=True, error_model="numpy", nogil=True)
def local_offset_power_into(abs_j, xa, vp_j, vmin, okf, H, W, all_valid, b2):
    """:func:`local_offset_power` into ``b2`` (P,), one row at a time.

    The window sums are those of :func:`_row_sums` and :func:`_column_sums`, the column
    sums' running totals updated in the same order, from a ring of the last 16 rows of the
    differences and their row sums: no whole-field temporaries.
    """
    R = 16          # rows r - 8 .. r + 7 of the 15-row column window
    d = np.zeros((R, W))
    m = np.zeros((R, W))
    rs2 = np.zeros((R, W))      # row sums over 5 px (the box's first stage)
    rs7 = np.zeros((R, W))      # row sums over 15 px (the horizontal line)
    rm2 = np.zeros((R, W))
    rm7 = np.zeros((R, W))
    acc_box = np.zeros(W)
    acc_v = np.zeros(W)
    acc_nbox = np.zeros(W)
    acc_nv = np.zeros(W)
    done = 0                    # input rows formed so far
    for r in range(-1, H):
        # the rows the column windows need: up to r + 7 (up to 6 before the first output row)
        need = min(r + 7, H - 1)
        while done <= need:
            k = done % R
            base = done * W
            for c in range(W):
                i = base + c
                if okf[i]:
                    d[k, c] = abs_j[i] - xa[i]
                    m[k, c] = 1.0 if not all_valid else 0.0
                else:
                    d[k, c] = 0.0
                    m[k, c] = 0.0
            _sums_along_row(d[k], 2, rs2[k])
            _sums_along_row(d[k], 7, rs7[k])
            if not all_valid:
                _sums_along_row(m[k], 2, rm2[k])
                _sums_along_row(m[k], 7, rm7[k])
            done += 1
        if r < 0:
            # the running column totals start with the window's first rows
            for q in range(min(2, H)):
                for c in range(W):
                    acc_box[c] += rs2[q % R, c]
                    if not all_valid:
                        acc_nbox[c] += rm2[q % R, c]
            for q in range(min(7, H)):
                for c in range(W):
                    acc_v[c] += d[q % R, c]
                    if not all_valid:
                        acc_nv[c] += m[q % R, c]
            continue
        if r + 2 < H:
            k = (r + 2) % R
            for c in range(W):
                acc_box[c] += rs2[k, c]
                if not all_valid:
                    acc_nbox[c] += rm2[k, c]
        if r - 3 >= 0:
            k = (r - 3) % R
            for c in range(W):
                acc_box[c] -= rs2[k, c]
                if not all_valid:
                    acc_nbox[c] -= rm2[k, c]
        if r + 7 < H:
            k = (r + 7) % R
            for c in range(W):
                acc_v[c] += d[k, c]
                if not all_valid:
                    acc_nv[c] += m[k, c]
        if r - 8 >= 0:
            k = (r - 8) % R
            for c in range(W):
                acc_v[c] -= d[k, c]
                if not all_valid:
                    acc_nv[c] -= m[k, c]
        kr = r % R
        ry = min(r + 2, H - 1) - max(r - 2, 0) + 1
        ry7 = min(r + 7, H - 1) - max(r - 7, 0) + 1
        for c in range(W):
            i = r * W + c
            pv = 4.0 * (vp_j[i] + vmin[i])
            if all_valid:
                cx = min(c + 2, W - 1) - max(c - 2, 0) + 1
                cx7 = min(c + 7, W - 1) - max(c - 7, 0) + 1
                nb, nh, nv = np.float64(ry * cx), np.float64(cx7), np.float64(ry7)
            else:
                nb, nh, nv = acc_nbox[c], rm7[kr, c], acc_nv[c]
            best = 0.0
            if nb >= 3:
                loc = acc_box[c] / nb
                best = max(best, loc * loc - pv / nb)
            if nh >= 3:
                loc = rs7[kr, c] / nh
                best = max(best, loc * loc - pv / nh)
            if nv >= 3:
                loc = acc_v[c] / nv
                best = max(best, loc * loc - pv / nv)
            b2[i] = best


@njit(cache=True, error_model="numpy", nogil=True)
def local_offset_power(abs_j, xa, vp_j, vmin, okf, H, W, all_valid):
    """Squared local offset of a level to the anchor, less twice its standard error.

    The mean of ``abs_j - xa`` over the ``okf`` pixels of a 5 x 5 box and of 1 x 15 and
    15 x 1 lines around each pixel, squared, less 4 x its predicted variance; the largest
    of the three, and 0 where no window holds 3 pixels. ``all_valid``: every pixel is in
    ``okf`` (the counts are then the windows' overlap with the field). Returns (P,).
    """
    b2 = np.zeros(H * W)
    local_offset_power_into(abs_j, xa, vp_j, vmin, okf, H, W, all_valid, b2)
    return b2


@njit(cache=True, error_model="numpy", nogil=True)
def fuse_into(abs_raw, vp, vmin, bias, b_loc2, has_loc, zz, lo, hi, xf, den):
    """``fuse`` of pixels ``lo:hi`` into the outputs ``xf, den`` the caller allocated (the
    levels' weights, which only ``info`` reads on a sample, come from :func:`fuse_weights_at`).

    Block by block of :data:`_ML_BLOCK` pixels with the level loops outside the pixel
    loops (selects, no branches: they vectorise); the levels are summed in the same order.
    """
    K, P = abs_raw.shape
    f = K - 1
    nb = _ML_BLOCK
    anc = np.empty(nb, np.int64)
    xa = np.empty(nb)
    ba = np.empty(nb)
    num = np.empty(nb)
    dn = np.empty(nb)
    vpf = vp[f]
    for b0 in range(lo, hi, nb):
        n = min(nb, hi - b0)
        for j in range(n):
            anc[j] = f
            xa[j] = abs_raw[f, b0 + j]
            ba[j] = 0.0
            num[j] = 0.0
            dn[j] = 0.0
        for k in range(f - 1, -1, -1):
            vpk = vp[k]
            ak = abs_raw[k]
            bk = bias[k]
            for j in range(n):
                i = b0 + j
                sel = (vpk[i] <= vmin[i]) & (vpf[i] > vmin[i])
                anc[j] = k if sel else anc[j]
                xa[j] = ak[i] if sel else xa[j]
                ba[j] = bk[i] if sel else ba[j]
        for k in range(K):
            vpk = vp[k]
            ak = abs_raw[k]
            lk = b_loc2[k]
            loc = has_loc[k]
            coarse = k < f
            for j in range(n):
                i = b0 + j
                vb = vpk[i]
                bj = bias[k, i] if coarse else 0.0
                dev = ak[i] - xa[j] - (bj - ba[j])
                is_a = anc[j] == k
                keep = is_a | (dev * dev <= zz * (vb + vmin[i]))
                vj = vb + lk[i] if (loc & (not is_a)) else vb
                w = 1.0 / vj if (keep & (vb < _BIG)) else 0.0
                num[j] = num[j] + ak[i] * w if w > 0 else num[j]
                dn[j] = dn[j] + w
        for j in range(n):
            xf[b0 + j] = num[j] / dn[j]
            den[b0 + j] = dn[j]


@njit(cache=True, error_model="numpy", nogil=True)
def fuse(abs_raw, vp, vmin, bias, b_loc2, has_loc, zz):
    """Empirical-weight fusion around each pixel's anchor; see :mod:`defectkit._unwrap`.

    ``abs_raw, vp`` (K, P); ``bias`` (K - 1, P) (the finest has none); ``b_loc2`` (K, P)
    local offset powers, used for the levels where ``has_loc``. Returns the fused
    coordinate, the sum of weights (P,) and each level's weight (K, P) float32.
    """
    K, P = abs_raw.shape
    xf = np.empty(P)
    den = np.empty(P)
    fuse_into(abs_raw, vp, vmin, bias, b_loc2, has_loc, zz, 0, P, xf, den)
    return xf, den, fuse_weights_at(np.arange(P), abs_raw, vp, vmin, bias, b_loc2, has_loc, zz)


@njit(cache=True, error_model="numpy", nogil=True)
def fuse_weights_at(idx, abs_raw, vp, vmin, bias, b_loc2, has_loc, zz):
    """Each level's weight in :func:`fuse_into` at the pixels ``idx``, (K, n) float32: its
    computation pixel by pixel, the anchor and the selects as there."""
    K = abs_raw.shape[0]
    f = K - 1
    out = np.empty((K, idx.shape[0]), np.float32)
    for q in range(idx.shape[0]):
        i = idx[q]
        anc = f
        xa = abs_raw[f, i]
        ba = 0.0
        for k in range(f - 1, -1, -1):
            if (vp[k, i] <= vmin[i]) & (vp[f, i] > vmin[i]):
                anc = k
                xa = abs_raw[k, i]
                ba = bias[k, i]
        for k in range(K):
            vb = vp[k, i]
            bj = bias[k, i] if k < f else 0.0
            dev = abs_raw[k, i] - xa - (bj - ba)
            is_a = anc == k
            keep = is_a | (dev * dev <= zz * (vb + vmin[i]))
            vj = vb + b_loc2[k, i] if (has_loc[k] & (not is_a)) else vb
            out[k, q] = 1.0 / vj if (keep & (vb < _BIG)) else 0.0
    return out


# ----------------------------------------------------------------------------- Gray code
# What defectkit._graycode's numpy formulation computes (it stays there, as the reference
# the tests compare with and for the rare forms these do not cover), one pass per pixel
# instead of a dozen whole-field float64 passes per bit.

@njit(cache=True, error_model="numpy", inline="always")
def _gray_to_binary(g):
    b = g
    s = g >> 1
    while s != 0:
        b ^= s
        s >>= 1
    return b


@njit(cache=True, error_model="numpy", nogil=True)
def gray_code_into(flat, i0, i1, thr, sigma, lo, hi, margins, code):
    """Bit margins and code index of pixels ``lo:hi``, as ``_graycode._gray_decode``.

    ``flat`` (F, P) frames; ``i0, i1`` (n_bits,) int64 frame of each bit (lowest bit first)
    and of its inverse (-1: none, then ``thr`` (P,) the white-black midpoint is the
    reference). ``margins`` (n_bits, P) float64 ``(x - x_inv) / (sqrt 2 sigma)`` or
    ``(x - thr) / sigma``; ``code`` (P,) int64 the binary index of the Gray code.
    """
    nb = i0.shape[0]
    s2 = math.sqrt(2.0)
    # blocks with the bit loop outside the pixel loop: each step is a plain elementwise
    # loop, which vectorises (per pixel over the bits it did not, and ran 2x numpy's time)
    blk = _ML_BLOCK * 4
    g = np.empty(blk, np.int64)
    for b0 in range(lo, hi, blk):
        n = min(blk, hi - b0)
        for j in range(n):
            g[j] = 0
        for k in range(nb):
            x = flat[i0[k], b0:b0 + n]
            mk = margins[k, b0:b0 + n]
            one = np.int64(1) << k
            if i1[k] >= 0:
                y = flat[i1[k], b0:b0 + n]
                for j in range(n):
                    m = (np.float64(x[j]) - np.float64(y[j])) / (s2 * sigma[b0 + j])
                    mk[j] = m
                    g[j] |= one if m > 0 else 0
            else:
                for j in range(n):
                    m = (np.float64(x[j]) - thr[b0 + j]) / sigma[b0 + j]
                    mk[j] = m
                    g[j] |= one if m > 0 else 0
        for j in range(n):
            code[b0 + j] = _gray_to_binary(g[j])


@njit(cache=True, error_model="numpy", nogil=True)
def gray_to_phase_into(code, s_eff, cw, v0, p0, z, lo, hi, c, bad):
    """``_graycode._gray_to_phase`` for stripes of at most half the period, pixels ``lo:hi``:
    the coarsest period's coordinate ``c`` rounded from the stripe centre, and ``bad``
    where it lands farther from it than the stripe, the noise and the blur allow."""
    half = np.float32(s_eff / 2.0)
    zf = np.float32(z)
    blur = np.float32(0.25 * (p0 - s_eff))
    for i in range(lo, hi):
        c_ref = (code[i] + 0.5) * s_eff
        m = np.rint((c_ref - cw[i]) / p0)
        ci = cw[i] + m * p0
        c[i] = ci
        # the tolerance in float32, as numpy forms it from sqrt(v0) float32
        tol = half + zf * np.sqrt(v0[i]) + blur
        bad[i] = not (abs(ci - c_ref) <= np.float64(tol))


@njit(cache=True, error_model="numpy", nogil=True)
def weak_bits_into(margins, code, s_eff, x, H, W, z, lo, hi, bad):
    """``_graycode.weak_bits`` with ``phase_resolves`` over pixels ``lo:hi`` into ``bad``.

    The footprint (:func:`defectkit._graycode._footprint`) and the median of the strong
    bits are formed only where exactly one bit is weak.
    """
    nb = margins.shape[0]
    strong = np.empty(max(nb, 1))
    for i in range(lo, hi):
        n_weak = 0
        b_idx = 0
        for k in range(nb):
            if not (abs(margins[k, i]) >= z):
                if n_weak == 0:
                    b_idx = k
                n_weak += 1
        if n_weak != 1:
            bad[i] = n_weak > 1
            continue
        k0 = code[i]
        g = k0 ^ (k0 >> 1)
        k_alt = _gray_to_binary(g ^ (np.int64(1) << b_idx))
        adjacent = abs(k_alt - k0) == 1
        boundary = max(k0, k_alt) * s_eff
        m_w = abs(margins[b_idx, i])
        if nb > 1:
            n = 0
            for k in range(nb):
                if k != b_idx:
                    v = abs(margins[k, i])
                    j = n
                    while j > 0 and strong[j - 1] > v:
                        strong[j] = strong[j - 1]
                        j -= 1
                    strong[j] = v
                    n += 1
            m_full = strong[(nb - 2) // 2]
        else:
            m_full = math.inf
        r = i // W
        col = i - r * W
        gu = math.nan
        gv = math.nan
        if W > 2 and 0 < col < W - 1:
            gu = abs(x[i + 1] - x[i - 1]) / 2
        if H > 2 and 0 < r < H - 1:
            gv = abs(x[i + W] - x[i - W]) / 2
        # np.fmax: NaN only where both are
        step = gv if gu != gu else (gu if gv != gv else (gu if gu >= gv else gv))
        step = 0.0 if step != step else (1.7976931348623157e308 if step == math.inf else step)
        foot = 0.5 * step + 0.5
        m_w = 0.0 if m_w != m_w else m_w
        reach = foot * (m_w + z) / m_full + 0.5
        q = 0.25 * s_eff
        reach = math.nan if reach != reach else (reach if reach <= q else q)
        reach = 0.0 if reach != reach else reach
        near = abs(x[i] - boundary) <= reach
        bad[i] = not (adjacent and near)


@njit(cache=True, error_model="numpy", nogil=True)
def every_nth_true(mask, step):
    """``np.flatnonzero(mask)[::step]`` (a copy) without the full index array, which at 5 MP
    is 40 MB at the decoder's peak."""
    n = 0
    for i in range(mask.shape[0]):
        n += np.int64(mask[i])
    out = np.empty((n + step - 1) // step, np.int64)
    q = 0
    left = 0
    for i in range(mask.shape[0]):
        if mask[i]:
            if left == 0:
                out[q] = i
                q += 1
                left = step
            left -= 1
    return out
