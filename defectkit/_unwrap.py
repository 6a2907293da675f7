"""Fringe orders and fusion, judged from what the data show.

Temporal unwrapping chooses the fringe orders of all periods of an axis jointly, by maximum
likelihood over the candidate orders (each level's nearest order and its neighbour, with
the finer levels re-rounded after each alternative), with every period weighted by its
*empirical* error: the predicted noise plus what the period pairs' unwrapping residuals
show beyond it, measured over the field and locally (tiles). A smooth systematic offset
between periods (the diffuse lobe of paint biasing the coarse periods) is measured, taken
out before rounding and reported, never flagged. A pixel is flagged (reason 4) only where
the best and the next-best choice of orders are not separated by ``z_order**2`` in
chi-square and lead to different coordinates.

Fusion weights each period by its empirical error, its measured local offset to the
finest period included, and leaves out a period where it disagrees with the finest beyond
``z_order`` standard deviations: the fused coordinate is never pulled off the finest
period by a biased coarse one.

Spatial unwrapping (relative decodes) unwraps the coarsest period with scikit-image's
reliability-guided ``unwrap_phase`` on the pixels that carry signal, marks the seams
where the result still jumps by more than half a period (reason 7) and separates the
field into regions; each region's whole-period offset comes from the capture's
``reference`` pixel, else from the screen points the prior predicts.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy import ndimage

_TWO_PI = 2.0 * np.pi
_BIG = 1e29   # variances at or above it: a period without information


def wrap_to(e, p):
    """``e`` modulo ``p`` into [-p/2, p/2)."""
    return e - p * np.floor(e / p + 0.5)


# ----------------------------------------------------------------------------- temporal

def split_pixels(fn, P, threads):
    """``[fn(lo, hi)]`` over ``threads`` contiguous ranges of the ``P`` pixels, in threads
    where there are several (the kernels are nogil), in range order.

    Pointwise kernels give the same result whatever the split; below 2^16 pixels, or with
    one thread, it is one call.
    """
    if threads <= 1 or P < (1 << 16):
        return [fn(0, P)]
    cuts = [(P * t // threads) // 256 * 256 for t in range(threads)] + [P]
    with ThreadPoolExecutor(max_workers=threads) as pool:
        return list(pool.map(lambda r: fn(*r), zip(cuts[:-1], cuts[1:])))


class Scratch:
    """Whole-field float64 work arrays handed out as rows of one pool, and taken back.

    ``unwrap_temporal``'s temporaries (some 22 float64 per pixel an axis, at most 13 at
    once with three periods) come from the pool in turn: a row given back is handed out
    again, and a pool shared by the axes that run one after the other serves both. Fresh
    whole-field arrays fault in every page (at 5 MP on this class of machine the first
    touch of memory the system had reclaimed cost several times the arithmetic); rows of
    the pool are touched once. Where no run of free rows fits, a fresh array: the result
    never depends on the pool, only the memory it faults in does.
    """

    def __init__(self, P, rows):
        self.P = P
        self.pool = np.empty((rows, P)) if rows else None
        self.free = [True] * rows

    @staticmethod
    def rows_for(K):
        """Pool rows that hold ``unwrap_temporal``'s temporaries of ``K`` levels at their peak."""
        return 4 * K + 1

    def take(self, n, fill=None, last=False):
        """(n, P) float64 rows (uninitialised, or ``fill``): the first free run that fits, or
        with ``last`` the last one."""
        out = None
        starts = range(len(self.free) - n + 1)
        for i in (reversed(starts) if last else starts):
            if all(self.free[i:i + n]):
                self.free[i:i + n] = [False] * n
                out = self.pool[i:i + n]
                break
        if out is None:
            out = np.empty((n, self.P))
        if fill is not None:
            out.fill(fill)
        return out

    def give(self, *arrays):
        """Take back rows handed out by :meth:`take` (fresh arrays are left to be freed)."""
        for a in arrays:
            if self.pool is not None and a.base is self.pool:
                i = (a.__array_interface__["data"][0] - self.pool.__array_interface__["data"][0]) // self.pool.strides[0]
                n = a.shape[0] if a.ndim == 2 else 1
                self.free[i:i + n] = [True] * n


def _rows(arrays, dtype):
    """The (P,) ``arrays`` as one (n, P) array: a view where they are consecutive rows of
    one C-contiguous array of ``dtype`` (the decoder's periods are), else a stacked copy."""
    base = arrays[0].base if isinstance(arrays[0], np.ndarray) else None
    if (isinstance(base, np.ndarray) and base.ndim == 2 and base.dtype == dtype and base.flags.c_contiguous
            and all(isinstance(a, np.ndarray) and a.base is base and a.shape == base.shape[1:] for a in arrays)):
        offs = [(a.__array_interface__["data"][0] - base.__array_interface__["data"][0]) for a in arrays]
        k0, step = divmod(offs[0], base.strides[0])
        if step == 0 and offs == [(k0 + i) * base.strides[0] for i in range(len(arrays))]:
            return base[k0:k0 + len(arrays)]
    return np.stack([np.asarray(a, dtype=dtype) for a in arrays])


def _tile_geometry(shape, tile):
    """Tile size, stride of the robust statistics and minimum count per tile, px."""
    H, W = shape
    t = int(max(2, min(tile, H, W))) if min(shape) >= 8 else max(H, W, 1)
    nt = (-(-H // t)) * (-(-W // t))
    # At most about 64 samples per tile: the medians' cost stays a fraction of a pass.
    stride = max(1, t // 8) if H * W >= (1 << 16) else 1
    return t, stride, (12 if nt > 1 else 1)


def _field_median_sigma(d, sel):
    """Median and 1.4826 MAD of ``d`` over ``sel`` (subsampled beyond 200k), and the count."""
    from . import _decode_kernels as kern

    g_med, g_sig, n = kern.field_median_sigma(d, sel, 200000, 100000)
    return float(g_med), float(g_sig), int(n)


def _level_name(periods, j):
    return f"{periods[j]:g}" if j else ("reference" if periods[0] is None else f"{periods[0]:g}")


def unwrap_temporal(c0, v0, levels, shape, *, use, z_order, tile, fuse=True, threads=1, scratch=None, handed=None):
    """Orders from the empirical errors, then the fused coordinate; see the module text.

    Parameters
    ----------
    c0, v0 : (P,) arrays
        The absolute reference (coarsest period or Gray code) and its predicted variance,
        screen px and px^2.
    levels : list of (period, wrapped coordinate (P,), predicted variance (P,))
        The finer periods, coarsest first.
    shape : (H, W)
    use : (P,) bool
        Pixels whose statistics count (not flagged so far).
    z_order : float
        Separation, in standard deviations, that makes a choice of orders certain.
    tile : int
        Side of the tiles over which the periods' offsets and excess spread are measured, px.
    fuse : bool
        Fuse the periods; else return the finest period's coordinate.
    threads : int
        Threads that share the pointwise passes, each a contiguous range of pixels (the
        result does not depend on it).
    scratch : Scratch, optional
        The pool the whole-field temporaries come from (all given back on return; the
        returned arrays are never its rows); default one of this call's own.
    handed : list, optional
        Instead of ``c0, v0, levels`` (then None): the list ``[(period, c0, v0), *levels]``,
        which is emptied, so that each input is freed as soon as it is read for the last
        time (the reference and the levels' coordinates after the orders, the variances
        after the fusion's weights: at 5 MP an axis's 120 + 60 MB less at the peak) where
        the caller holds no other reference.

    Returns
    -------
    x, sigma : (P,) arrays
        Coordinate and its standard deviation, screen px.
    uncertain : (P,) bool
        Pixels whose orders are not certain (reason 4).
    info : dict
        Per period pair: offset, spread, excess; the fusion's weights.
    """
    from . import _decode_kernels as kern   # numba: compiled (or loaded) on the first decode

    if handed is not None:
        (_, c0, v0), levels = handed[0], handed[1:]
        handed.clear()
    K = len(levels) + 1
    periods = [None] + [p for p, _, _ in levels]
    info = {}
    if K == 1:
        return c0, np.sqrt(v0), np.zeros(c0.shape, bool), info
    H, W = shape
    P = H * W
    f = K - 1
    t, stride, min_count = _tile_geometry(shape, tile)
    per = np.array([p for p, _, _ in levels], dtype=np.float64)
    C = _rows([c for _, c, _ in levels], np.float64)
    Vpred = _rows([v0] + [v for _, _, v in levels], np.float32)
    c0 = np.asarray(c0, dtype=np.float64)
    del levels, v0          # their arrays are read as C, Vpred from here on
    use = np.ascontiguousarray(use, dtype=bool)
    # Pass 1: greedy rounding with the predicted variances gives every period's coordinate;
    # each coarser period's difference to the finest, per tile: its offset and excess spread.
    # Whole-field outputs are numpy's (large ones on transparent huge pages where the system
    # offers them): the kernels' own allocations fault in every 4 kB page, which at 1 MP
    # cost as much system time as their arithmetic.
    # The temporaries from the pool, in an order that lets each fit the rows the ones
    # before gave back (with three levels 13 rows at the peak; ``extra`` at the top, so
    # that its rows and the last free one take ``b_loc2`` later).
    sc = scratch if scratch is not None else Scratch(P, Scratch.rows_for(K))
    D, fin = sc.take(f), sc.take(1)[0]
    split_pixels(lambda lo, hi: kern.chain_differences_into(c0, Vpred[0], C, Vpred[1:], per, lo, hi, D, fin),
                 P, threads)
    ok = use & np.isfinite(fin)
    bias = sc.take(f, fill=0.0)
    extra = sc.take(f, fill=0.0, last=True)
    for j in range(f):
        d = D[j]
        g_med, g_sig, n = _field_median_sigma(d, ok)
        med, sig = kern.tile_median_sigma(d, ok, H, W, t, stride, min_count, g_med, g_sig)
        pmed, gp = kern.tile_mean(Vpred[j], Vpred[f], ok, H, W, t, min_count)
        # Excess spread beyond the prediction, charged to the coarser period; a ratio below
        # 1.3 in variance is within the MAD's own scatter on a tile.
        with np.errstate(invalid="ignore"):
            ex_t = np.nan_to_num(np.where(sig * sig > 1.3 * pmed, sig * sig - pmed, 0.0), nan=0.0)
        b_t = np.nan_to_num(med, nan=0.0)
        kern.upsample_into(b_t, H, W, t, bias[j])
        kern.upsample_into(ex_t, H, W, t, extra[j])
        if n:
            info[f"{_level_name(periods, j)} - {periods[f]:g}"] = {
                "offset_px": round(g_med, 4),
                "offset_p5_p95_px": [round(float(np.percentile(b_t, 5)), 4), round(float(np.percentile(b_t, 95)), 4)],
                "spread_px": round(g_sig, 4),
                "predicted_px": round(float(np.sqrt(gp)), 4),
                "excess_share": round(float(np.mean(ex_t > 0)), 3),
            }
    sc.give(D, fin)
    del D, fin
    # Pass 2: bias-corrected coordinates, empirical variances, joint maximum likelihood.
    zz = z_order * z_order
    abs_raw = sc.take(K)
    x, V, dchi2, dx = (sc.take(1)[0] for _ in range(4))
    split_pixels(lambda lo, hi: kern.ml_orders_into(c0, Vpred[0], C, Vpred[1:], per, bias, extra, zz, lo, hi,
                                                    abs_raw, x, V, dchi2, dx), P, threads)
    del C, c0   # memory: at 5 MP every (levels, P) float64 array is 80 MB per level
    uncertain = dchi2 < zz
    resolved, contradicted = _neighbour_evidence(x, V, dx, uncertain, use, shape, z_order, dchi2=dchi2)
    sc.give(x, V, dchi2, dx)
    del x, V, dchi2, dx
    info["orders_by_neighbours"] = {"resolved": int(np.count_nonzero(resolved)),
                                    "contradicted": int(np.count_nonzero(contradicted))}
    uncertain = (uncertain & ~resolved) | contradicted
    if not fuse:
        xf = abs_raw[f].copy()       # not a row of the pool: the next axis may reuse them
        sc.give(abs_raw, bias, extra)
        return xf, np.sqrt(Vpred[f].astype(np.float64)), uncertain, dict(info, fusion="finest period only")
    # Fusion: empirical weights. The anchor at each pixel is its most precise period (the
    # finest, as a rule). Every other period's error is its predicted noise, the excess
    # spread its tile shows, and its offset to the anchor measured locally (the mean of the
    # difference over a 5 x 5 box and over 1 x 15 and 15 x 1 lines, less twice its standard
    # error, the largest of the three): a coherent deviation, a band or a stripe, however
    # small against one pixel's noise, takes the period's weight away there. A period that
    # disagrees with the anchor beyond z sigma at a pixel is left out there.
    okf = use & ~uncertain & np.isfinite(abs_raw[f])
    vp = sc.take(K)
    v_min, x_a = sc.take(1)[0], sc.take(1)[0]
    parts = split_pixels(lambda lo, hi: kern.variances_and_anchor_into(Vpred, extra, abs_raw, okf, lo, hi,
                                                                       vp, v_min, x_a), P, threads)
    rmax = np.max([r for r, _ in parts], axis=0)
    finest_everywhere = all(a for _, a in parts)
    sc.give(extra)
    del Vpred, extra
    all_valid = bool(okf.all())
    # No fill (the zeros it replaced): a row with has_loc is written whole below, and the
    # others' values are never used (fuse_into, fuse_weights_at); the finest's row, as a
    # rule, is then never touched.
    b_loc2 = sc.take(K)
    has_loc = np.zeros(K, dtype=bool)
    for j in range(K):
        # Local offsets only for the periods that can pull the coordinate: weight above
        # 0.1 % of the most precise period's somewhere.
        if rmax[j] <= 1e-3 or (j == f and finest_everywhere):
            continue
        kern.local_offset_power_into(abs_raw[j], x_a, vp[j], v_min, okf, H, W, all_valid, b_loc2[j])
        has_loc[j] = True
    xf, den = np.empty(P), np.empty(P)
    split_pixels(lambda lo, hi: kern.fuse_into(abs_raw, vp, v_min, bias, b_loc2, has_loc, zz, lo, hi, xf, den),
                 P, threads)
    m = use & np.isfinite(xf)
    msub = kern.every_nth_true(m, 16)
    # The weights only on the sample info reads (a (K, P) array of them was 12 B per pixel).
    shares = kern.fuse_weights_at(msub, abs_raw, vp, v_min, bias, b_loc2, has_loc, zz)
    sc.give(abs_raw, vp, v_min, x_a, bias, b_loc2)
    del abs_raw, vp, v_min, x_a, bias, b_loc2, m
    dsub = den[msub]
    for j in range(f):
        info.setdefault(f"{_level_name(periods, j)} - {periods[f]:g}", {})["weight_share_median"] = (
            round(float(np.median(shares[j] / dsub)), 4) if msub.size else None)
    info["finest_share_median"] = round(float(np.median(shares[f] / dsub)), 4) if msub.size else None
    info["fusion"] = ("empirical weights: predicted noise + excess spread per tile + local offset to the most precise "
                      "period; that period alone where another disagrees beyond z")
    with np.errstate(divide="ignore"):
        # in place: 1 / sqrt(den), without two more whole-field arrays
        return xf, np.divide(1.0, np.sqrt(den, out=den), out=den), uncertain, info


def _neighbour_evidence(x, V, dx, uncertain, use, shape, z, dchi2=None, recheck=100.0):
    """What the neighbours say of each pixel's order: (resolved, contradicted) (P,) bool.

    The field is smooth at the scale of a pixel: the mean of each opposite pair of
    confident neighbours predicts a pixel's coordinate exactly for a linear field. Where
    that prediction agrees with the best candidate and, added to the temporal evidence,
    separates it from the runner-up (``x +- dx``) by ``z**2`` in chi-square, an uncertain
    order is resolved. Where it contradicts the best candidate and the runner-up fits it
    by ``z**2`` better, the order is contradicted (a confident choice the neighbours show
    to be a period off). The prediction's variance is the scatter of the pair means (which
    carries the field's curvature and any defect), never below the neighbours' own noise;
    a pixel with fewer than two pairs is left as it is. Only uncertain pixels and those
    whose separation is below ``recheck`` are examined.
    """
    H, W = shape
    P = H * W
    resolved = np.zeros(P, dtype=bool)
    contradicted = np.zeros(P, dtype=bool)
    cand = uncertain | (use & (dchi2 < recheck)) if dchi2 is not None else uncertain | use
    idx = np.flatnonzero(cand & (dx > 0) & np.isfinite(dx))
    if idx.size == 0:
        return resolved, contradicted
    conf = use & ~uncertain & np.isfinite(x)
    xs = np.pad(np.where(conf, x, np.nan).reshape(H, W), 1, constant_values=np.nan)
    vs = np.pad(np.where(conf, V, np.nan).reshape(H, W), 1, constant_values=np.nan)
    r = idx // W + 1
    c = idx % W + 1
    s1 = np.zeros(idx.size)
    s2 = np.zeros(idx.size)
    sv = np.zeros(idx.size)
    n = np.zeros(idx.size)
    for (ay, ax), (by, bx) in (((0, -1), (0, 1)), ((-1, 0), (1, 0)), ((-1, -1), (1, 1)), ((-1, 1), (1, -1))):
        m = 0.5 * (xs[r + ay, c + ax] + xs[r + by, c + bx])
        v = 0.25 * (vs[r + ay, c + ax] + vs[r + by, c + bx])
        ok = np.isfinite(m) & np.isfinite(v)
        m = np.where(ok, m, 0.0)
        s1 += m
        s2 += m * m
        sv += np.where(ok, v, 0.0)
        n += ok
    nn = np.maximum(n, 1.0)
    x_nb = s1 / nn
    spread = np.maximum(s2 / nn - x_nb * x_nb, 0.0) / np.maximum(n - 1.0, 1.0)
    var_nb = np.maximum(spread, sv / nn / nn)
    xi, Vi, dxi, unc = x[idx], V[idx], dx[idx], uncertain[idx]
    have = n >= 2
    tot = var_nb + Vi
    d_best = (xi - x_nb) ** 2
    d_alt = np.minimum((xi + dxi - x_nb) ** 2, (xi - dxi - x_nb) ** 2)
    zz = z * z
    resolved[idx] = unc & have & (d_best <= zz * tot) & ((d_alt - d_best) / tot >= zz)
    contradicted[idx] = ~unc & use[idx] & have & (d_best > zz * tot) & ((d_best - d_alt) / tot >= zz)
    return resolved, contradicted


# ----------------------------------------------------------------------------- spatial

def unwrap_spatial(wrapped, use, shape, *, min_region: int = 64):
    """Spatially unwrapped phase (rad), per-pixel region labels and the unreliable seams.

    Returns (phase (P,), label (P,) int, 0 = none, unreliable (P,) bool).
    """
    from skimage.restoration import unwrap_phase     # only relative decodes need it: off the usual path

    H, W = shape
    ph = np.where(use, wrapped, 0.0).reshape(H, W)
    m = use.reshape(H, W)
    out = np.full((H, W), np.nan)
    if m.sum() >= 2:
        ma = np.ma.masked_array(wrap_to(ph, _TWO_PI), mask=~m)
        un = unwrap_phase(ma)
        out = np.where(m, np.ma.getdata(un), np.nan)
    # Seams: neighbours whose unwrapped phases still differ by more than pi.
    seam = np.zeros((H, W), bool)
    with np.errstate(invalid="ignore"):
        dh = np.abs(np.diff(out, axis=1)) > np.pi
        dv = np.abs(np.diff(out, axis=0)) > np.pi
    seam[:, 1:] |= dh
    seam[:, :-1] |= dh
    seam[1:, :] |= dv
    seam[:-1, :] |= dv
    good = m & ~seam
    lab, n = ndimage.label(good)
    if n:
        sizes = np.bincount(lab.ravel(), minlength=n + 1)
        small = sizes < min_region
        small[0] = False
        drop = small[lab]
        lab = np.where(drop, 0, lab)
    else:
        drop = np.zeros((H, W), bool)
    unreliable = m & (seam | drop)
    return out.reshape(-1), lab.reshape(-1), unreliable.reshape(-1)


def region_offsets(c_rel, label, period, *, ref=None, predicted=None):
    """Whole-period offset per region: from the reference pixel, else from the prior.

    ``c_rel`` (P,) relative coordinate, px; ``ref`` (flat index, screen coordinate) or
    None; ``predicted`` (P,) screen coordinate the prior predicts, or None. Returns the
    offset per pixel (P,) and the source per region.
    """
    off = np.zeros(c_rel.shape)
    sources = {}
    for r in np.unique(label[label > 0]):
        sel = label == r
        k = None
        if ref is not None and label[ref[0]] == r and np.isfinite(c_rel[ref[0]]):
            k, src = np.rint((ref[1] - c_rel[ref[0]]) / period), "reference"
        elif predicted is not None:
            d = (predicted - c_rel)[sel]
            d = d[np.isfinite(d)]
            if d.size:
                k, src = np.rint(np.median(d) / period), "prior"
        if k is None:
            k, src = 0.0, "none"
        off[sel] = k * period
        sources[int(r)] = src
    return off, sources
