"""The vectorised numpy formulation of temporal unwrapping and fusion (defectkit 0.x, main
7298cd6), kept as the oracle the compiled kernels of ``defectkit._unwrap_kernels`` are
compared with (``tests/test_unwrap_kernels.py``). Not used by the package.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import uniform_filter

from defectkit._unwrap import _neighbour_evidence, wrap_to

_BIG = 1e29


# ----------------------------------------------------------------------------- local statistics

class Tiles:
    """Robust statistics of a per-pixel quantity over square tiles, interpolated back.

    Medians and MAD-based standard deviations per ``tile x tile`` block (subsampled with
    stride 2 on large fields), filled from the field's own statistics where a tile has
    fewer than ``min_count`` usable pixels, and interpolated bilinearly between tile
    centres so the maps are smooth.
    """

    def __init__(self, shape, tile: int = 16, min_count: int = 12):
        self.H, self.W = shape
        self.t = int(max(2, min(tile, self.H, self.W))) if min(shape) >= 8 else max(self.H, self.W, 1)
        self.nty = -(-self.H // self.t)
        self.ntx = -(-self.W // self.t)
        # At most about 64 samples per tile: the medians' cost stays a fraction of a pass.
        self.stride = max(1, int(self.t // 8)) if self.H * self.W >= (1 << 16) else 1
        self.min_count = min_count if self.nty * self.ntx > 1 else 1

    def _blocks(self, d, use):
        t, s = self.t, self.stride
        a = np.full((self.nty * t, self.ntx * t), np.nan, dtype=np.float64)
        a[:self.H, :self.W] = np.where(use, d, np.nan).reshape(self.H, self.W)
        a = a[::s, ::s]
        ts = t // s if t % s == 0 else -(-t // s)
        a = a[:self.nty * ts, :self.ntx * ts]
        return a.reshape(self.nty, ts, self.ntx, ts).transpose(0, 2, 1, 3).reshape(self.nty, self.ntx, ts * ts)

    @staticmethod
    def _median_sorted(srt, n):
        lo = np.maximum((n - 1) // 2, 0)
        hi = np.maximum(n // 2, 0)
        a = np.take_along_axis(srt, lo[..., None], -1)[..., 0]
        b = np.take_along_axis(srt, hi[..., None], -1)[..., 0]
        return 0.5 * (a + b)

    def tile_stats(self, d, use):
        """Tile maps (nty, ntx) of median and robust sigma of ``d`` over ``use``, and the field's (median, sigma, n)."""
        sel = use & np.isfinite(d)
        n_all = int(np.count_nonzero(sel))
        if n_all == 0:
            nan = np.full((self.nty, self.ntx), np.nan)
            return nan, nan, (math.nan, math.nan, 0)
        v = d[sel]
        if v.size > 200000:
            v = v[:: v.size // 100000]
        g_med = float(np.median(v))
        g_sig = float(1.4826 * np.median(np.abs(v - g_med)))
        b = self._blocks(d, sel)
        srt = np.sort(b, axis=-1)
        n = np.count_nonzero(np.isfinite(b), axis=-1)
        med = self._median_sorted(srt, n)
        dev = np.sort(np.abs(b - med[..., None]), axis=-1)
        sig = 1.4826 * self._median_sorted(dev, n)
        few = n < self.min_count
        med = np.where(few, g_med, med)
        sig = np.where(few, g_sig, sig)
        return med, sig, (g_med, g_sig, n_all)

    def stats(self, d, use):
        """Per pixel: local median and robust sigma; and the field's (median, sigma, n)."""
        med, sig, g = self.tile_stats(d, use)
        return self.upsample(med).reshape(-1), self.upsample(sig).reshape(-1), g

    def tile_mean(self, d, use):
        """Tile map of the mean of ``d`` over ``use`` (the field's where a tile has too few), and the field's."""
        sel = use & np.isfinite(d) & (np.abs(d) < 1e29)
        if not sel.any():
            return np.full((self.nty, self.ntx), np.nan), math.nan
        g = float(np.mean(d[sel]))
        t = self.t
        a = np.zeros((self.nty * t, self.ntx * t))
        n = np.zeros((self.nty * t, self.ntx * t))
        a[:self.H, :self.W] = np.where(sel, d, 0.0).reshape(self.H, self.W)
        n[:self.H, :self.W] = sel.reshape(self.H, self.W)
        sa = a.reshape(self.nty, t, self.ntx, t).sum(axis=(1, 3))
        sn = n.reshape(self.nty, t, self.ntx, t).sum(axis=(1, 3))
        return np.where(sn >= self.min_count, sa / np.maximum(sn, 1.0), g), g

    def upsample(self, m):
        """Bilinear interpolation of a (nty, ntx) tile map to (H, W), tile centres as nodes."""
        def axis_weights(n_px, n_t):
            c = (np.arange(n_px) + 0.5) / self.t - 0.5
            i0 = np.clip(np.floor(c).astype(np.int64), 0, n_t - 1)
            i1 = np.clip(i0 + 1, 0, n_t - 1)
            f = np.clip(c - i0, 0.0, 1.0)
            f = np.where(i1 == i0, 0.0, f)
            return i0, i1, f
        r0, r1, fr = axis_weights(self.H, self.nty)
        c0, c1, fc = axis_weights(self.W, self.ntx)
        rows = m[r0] * (1 - fr)[:, None] + m[r1] * fr[:, None]
        return rows[:, c0] * (1 - fc)[None, :] + rows[:, c1] * fc[None, :]


# ----------------------------------------------------------------------------- temporal

#: Pixels per block of the pointwise passes: temporaries stay in cache.
_BLOCK = 1 << 14


def _chain_abs(c0, v0, levels):
    """Every level's greedily rounded coordinate (pass 1), block by block."""
    P = c0.shape[0]
    out = [c0] + [np.empty(P) for _ in levels]
    for a in range(0, P, _BLOCK):
        sl = slice(a, min(P, a + _BLOCK))
        tmp = [None] * (len(levels) + 1)
        _chain([(None, c0[sl], v0[sl])] + [(p, c[sl], v[sl]) for p, c, v in levels], 1, c0[sl], v0[sl],
               np.zeros(sl.stop - sl.start), tmp)
        for k in range(1, len(levels) + 1):
            out[k][sl] = tmp[k]
    return out


def ml_orders_blocks(c0, v0, levels, threshold):
    """:func:`ml_orders` block by block (it is pointwise)."""
    P = c0.shape[0]
    K = len(levels) + 1
    best = [np.empty(P) for _ in range(K)]
    x, V, d, dx = (np.empty(P) for _ in range(4))
    for a in range(0, P, _BLOCK):
        sl = slice(a, min(P, a + _BLOCK))
        b_abs, bx, bV, bd, bdx = ml_orders(c0[sl], v0[sl], [(p, c[sl], v[sl]) for p, c, v in levels], threshold)
        for k in range(K):
            best[k][sl] = b_abs[k]
        x[sl], V[sl], d[sl], dx[sl] = bx, bV, bd, bdx
    return best, x, V, d, dx

def _chain(levels, start, x, V, cost, out_abs):
    """Greedy rounding from level ``start`` on; fills ``out_abs`` and returns (x, V, cost)."""
    for k in range(start, len(levels)):
        p, c, v = levels[k]
        r = wrap_to(c - x, p)
        out_abs[k] = x + r
        s = V + v
        cost = cost + r * r / s
        g = V / s
        x = x + r * g
        V = V * (1.0 - g)
    return x, V, cost


def ml_orders(c0, v0, levels, threshold=np.inf):
    """Joint maximum-likelihood fringe orders of one axis.

    Parameters
    ----------
    c0, v0 : (P,) arrays
        The absolute reference (coarsest period or Gray code) and its variance, px, px^2.
    levels : list of (period, wrapped coordinate (P,), variance (P,))
        The finer periods, coarsest first; variances are the empirical ones.
    threshold : float
        Chi-square separation beyond which a pixel's choice is certain. Where the greedy
        choice's margins already prove it (every alternative is at least this much worse:
        each level's margin less the chi-square of the levels after it), the alternatives
        are not enumerated; ``dchi2`` is then that lower bound.

    Returns
    -------
    abs_c : list of (P,) arrays
        Each level's coordinate with its chosen order (level 0 is ``c0``).
    x, V : (P,) arrays
        The maximum-likelihood coordinate and its variance under these variances.
    dchi2 : (P,) array
        Chi-square of the next-best candidate minus the best's (inf with one level).
    dx : (P,) array
        |coordinate of the next-best - coordinate of the best|, px (for pixels proven
        certain: the period of the level whose alternative comes closest).
    """
    lv = [(None, c0, v0)] + list(levels)
    K = len(lv)
    P = c0.shape[0]
    best_abs = [c0] + [None] * (K - 1)
    if K == 1:
        return best_abs, c0, v0, np.full(P, np.inf), np.zeros(P)
    # Greedy chain with each level's margin to its neighbouring order.
    x, V, cost = c0, v0, np.zeros(P)
    margins, costs = [], []
    for k in range(1, K):
        p, c, v = lv[k]
        r = wrap_to(c - x, p)
        best_abs[k] = x + r
        s_ = V + v
        ck = r * r / s_
        costs.append(ck)
        margins.append(p * (p - 2.0 * np.abs(r)) / s_)
        cost = cost + ck
        g = V / s_
        x = x + r * g
        V = V * (1.0 - g)
    rest = np.zeros(P)
    bound = np.full(P, np.inf)
    arg = np.zeros(P, dtype=np.int64)
    for k in range(K - 2, -1, -1):
        bk = margins[k] - rest
        lower = bk < bound
        bound = np.where(lower, bk, bound)
        arg = np.where(lower, k, arg)
        rest = rest + costs[k]
    periods = np.array([p for p, _, _ in lv[1:]])
    dchi2 = bound.copy()
    dx = periods[arg].astype(np.float64)
    todo = np.flatnonzero(~(bound >= threshold))
    if todo.size == 0:
        return best_abs, x, V, dchi2, dx
    # Alternatives where the margins do not prove the choice: at each level the other
    # neighbouring order, the finer levels re-rounded; the best of all is the ML choice.
    sub = [(p_, c_[todo], v_[todo]) for p_, c_, v_ in [(None, c0, v0)] + list(levels)]
    s_abs, s_x, s_V, s_d, s_dx = _ml_alternatives(sub, [a[todo] for a in best_abs], x[todo], V[todo], cost[todo])
    for j in range(K):
        best_abs[j] = best_abs[j].copy()
        best_abs[j][todo] = s_abs[j]
    x = x.copy()
    V = V.copy()
    x[todo], V[todo], dchi2[todo], dx[todo] = s_x, s_V, s_d, s_dx
    return best_abs, x, V, dchi2, dx


def _ml_alternatives(lv, best_abs, x, V, cost):
    """Enumerate the alternatives of :func:`ml_orders` on a subset of pixels."""
    K = len(lv)
    c0, v0 = lv[0][1], lv[0][2]
    P = c0.shape[0]
    best_abs = list(best_abs)
    px, pV, pcost = c0, v0, np.zeros(P)
    second = np.full(P, np.inf)
    second_x = x.copy()
    for k in range(1, K):
        p, c, v = lv[k]
        r = wrap_to(c - px, p)
        r_alt = r - np.where(r >= 0, p, -p)
        alt_abs = list(best_abs)
        alt_abs[k] = px + r_alt
        s = pV + v
        g = pV / s
        ax, aV, acost = _chain(lv, k + 1, px + r_alt * g, pV * (1.0 - g), pcost + r_alt * r_alt / s, alt_abs)
        better = acost < cost
        # Only a candidate that moves the coordinate is a rival: flipping the order of a
        # period without information (its variance all but infinite) changes nothing.
        material = np.abs(ax - x) > np.sqrt(np.maximum(V, aV))
        cand_cost = np.where(better, cost, acost)
        cand_x = np.where(better, x, ax)
        upd = material & (cand_cost < second)
        second = np.where(upd, cand_cost, second)
        second_x = np.where(upd, cand_x, second_x)
        if better.any():
            # The alternative is the maximum-likelihood choice there: swap it in.
            for j in range(K):
                best_abs[j] = np.where(better, alt_abs[j], best_abs[j])
            x = np.where(better, ax, x)
            V = np.where(better, aV, V)
            cost = np.where(better, acost, cost)
        # advance the prefix along the (current) best chain
        rb = best_abs[k] - px
        pcost = pcost + rb * rb / s
        px = px + rb * g
        pV = pV * (1.0 - g)
    return best_abs, x, V, second - cost, np.abs(second_x - x)


def unwrap_temporal(c0, v0, levels, shape, *, use, z_order, tile, fuse=True, window=5):
    """Orders from the empirical errors, then the fused coordinate; see the module text.

    ``levels`` as in :func:`ml_orders` with the *predicted* variances. Returns
    (coordinate, sigma, uncertain (P,) bool, info dict).
    """
    K = len(levels) + 1
    periods = [None] + [p for p, _, _ in levels]
    v_pred = [v0] + [v for _, _, v in levels]
    info = {}
    if K == 1:
        return c0, np.sqrt(v0), np.zeros(c0.shape, bool), info
    tiles = Tiles(shape, tile)
    # Pass 1: greedy rounding with the predicted variances gives every period's coordinate.
    abs1 = _chain_abs(c0, v0, levels)
    f = K - 1
    ok = use & np.isfinite(abs1[f])
    bias, extra = [], []
    for j in range(f):
        d = abs1[j] - abs1[f]
        med, sig, (g_med, g_sig, n) = tiles.tile_stats(d, ok)
        pmed, gp = tiles.tile_mean(v_pred[j] + v_pred[f], ok)
        # Excess spread beyond the prediction, charged to the coarser period; a ratio below
        # 1.3 in variance is within the MAD's own scatter on a tile.
        ex_t = np.nan_to_num(np.where(sig * sig > 1.3 * pmed, sig * sig - pmed, 0.0), nan=0.0)
        b_t = np.nan_to_num(med, nan=0.0)
        b = tiles.upsample(b_t).reshape(-1)
        ex = tiles.upsample(ex_t).reshape(-1)
        bias.append(b)
        extra.append(ex)
        name = f"{periods[j]:g}" if j else ("reference" if periods[0] is None else f"{periods[0]:g}")
        if n:
            info[f"{name} - {periods[f]:g}"] = {
                "offset_px": round(g_med, 4),
                "offset_p5_p95_px": [round(float(np.percentile(b_t, 5)), 4), round(float(np.percentile(b_t, 95)), 4)],
                "spread_px": round(g_sig, 4),
                "predicted_px": round(float(np.sqrt(gp)), 4),
                "excess_share": round(float(np.mean(ex_t > 0)), 3),
            }
    # Pass 2: bias-corrected coordinates, empirical variances, joint maximum likelihood.
    c0c = c0 - bias[0]
    v0e = v0 + extra[0]
    lv2 = []
    for k in range(1, K):
        p, c, v = levels[k - 1]
        if k < f:
            lv2.append((p, c - bias[k], v + extra[k]))
        else:
            lv2.append((p, c, v))
    abs2, x, V, dchi2, dx = ml_orders_blocks(c0c, v0e, lv2, z_order * z_order)
    abs_raw = [abs2[0] + bias[0]] + [abs2[k] + bias[k] if k < f else abs2[k] for k in range(1, K)]
    uncertain = dchi2 < z_order * z_order
    resolved, contradicted = _neighbour_evidence(x, V, dx, uncertain, use, shape, z_order, dchi2=dchi2)
    info["orders_by_neighbours"] = {"resolved": int(np.count_nonzero(resolved)),
                                    "contradicted": int(np.count_nonzero(contradicted))}
    uncertain = (uncertain & ~resolved) | contradicted
    if not fuse:
        return abs_raw[f], np.sqrt(v_pred[f]), uncertain, dict(info, fusion="finest period only")
    # Fusion: empirical weights. The anchor at each pixel is its most precise period (the
    # finest, as a rule). Every other period's error is its predicted noise, the excess
    # spread its tile shows, and its offset to the anchor measured locally (the mean of the
    # difference over a 5 x 5 box and over 1 x 15 and 15 x 1 lines, less twice its standard
    # error, the largest of the three): a coherent deviation, a band or a stripe, however
    # small against one pixel's noise, takes the period's weight away there. A period that
    # disagrees with the anchor beyond z sigma at a pixel is left out there.

    H, W = shape
    P = c0.shape[0]
    vp = [np.where(np.isfinite(v), v, _BIG) + (extra[k] if k < f else 0.0) for k, v in enumerate(v_pred)]
    b_all = bias + [np.zeros_like(c0)]
    zz = z_order * z_order
    okf = use & ~uncertain & np.isfinite(abs_raw[f])
    # Local offsets (full field: they need neighbours) only for the periods that can pull the
    # coordinate: weight above 0.1 % of the most precise period's somewhere.
    v_min = vp[f].copy()
    for j in range(f):
        np.minimum(v_min, vp[j], out=v_min)
    windows = ((5, 5), (1, 15), (15, 1))
    b_loc2 = {}
    counts = None
    for j in range(K):
        ratio = np.where(okf, v_min / vp[j], 0.0)
        if float(np.max(ratio, initial=0.0)) <= 1e-3 or (j == f and np.all(vp[f][okf] <= v_min[okf])):
            continue
        if counts is None:
            counts = _window_counts(okf.reshape(H, W), windows)
        # against the anchor (the most precise period at each pixel)
        x_a = _anchor(abs_raw, vp, v_min)
        d0 = np.where(okf, abs_raw[j] - x_a, 0.0).astype(np.float32).reshape(H, W)
        pv = (vp[j] + v_min).reshape(H, W)
        b2 = np.zeros((H, W), dtype=np.float32)
        for size, n_eff in zip(windows, counts):
            loc = uniform_filter(d0, size, mode="constant") * (size[0] * size[1]) / n_eff
            b2 = np.maximum(b2, np.where(n_eff >= 3, loc * loc - 4.0 * pv / n_eff, 0.0))
        b_loc2[j] = b2.reshape(-1)
    xf = np.empty(P)
    den = np.empty(P)
    shares = {j: np.empty(P, dtype=np.float32) for j in range(K)}
    for a0 in range(0, P, _BLOCK):
        sl = slice(a0, min(P, a0 + _BLOCK))
        vb = [v[sl] for v in vp]
        vmin = v_min[sl]
        ab = [c[sl] for c in abs_raw]
        bb = [b[sl] for b in b_all]
        # the anchor: the most precise period at each pixel (ties to the finest)
        anc = np.full(vmin.shape, f)
        for j in range(f - 1, -1, -1):
            anc = np.where((vb[j] <= vmin) & (vb[f] > vmin), j, anc)
        xa = np.choose(anc, ab)
        ba = np.choose(anc, bb)
        num = np.zeros(vmin.shape)
        dn = np.zeros(vmin.shape)
        for j in range(K):
            is_a = anc == j
            vj = vb[j] + b_loc2[j][sl] if j in b_loc2 else vb[j]
            dev = ab[j] - xa - (bb[j] - ba)
            keep = is_a | (dev * dev <= zz * (vb[j] + vmin))
            w = np.where(keep & (vb[j] < _BIG), 1.0 / np.where(is_a, vb[j], vj), 0.0)
            num += np.where(w > 0, ab[j] * w, 0.0)
            dn += w
            shares[j][sl] = w
        xf[sl] = num / dn
        den[sl] = dn
    m = use & np.isfinite(xf)
    msub = np.flatnonzero(m)[::16]
    for j, w in shares.items():
        if j == f:
            continue
        name = f"{periods[j]:g}" if j else ("reference" if periods[0] is None else f"{periods[0]:g}")
        info.setdefault(f"{name} - {periods[f]:g}", {})["weight_share_median"] = (
            round(float(np.median(w[msub] / den[msub])), 4) if msub.size else None)
    info["finest_share_median"] = round(float(np.median(shares[f][msub] / den[msub])), 4) if msub.size else None
    info["fusion"] = ("empirical weights: predicted noise + excess spread per tile + local offset to the most precise "
                      "period; that period alone where another disagrees beyond z")
    return xf, 1.0 / np.sqrt(den), uncertain, info


def _window_counts(mask, windows):
    """Number of ``mask`` pixels in each window around every pixel (zero padding), float32."""

    H, W = mask.shape
    out = []
    for size in windows:
        if mask.all():
            # separable and analytic: the window's overlap with the field, row by column
            def overlap(n, k):
                i = np.arange(n)
                lo = np.maximum(i - k // 2, 0)
                hi = np.minimum(i + (k - 1 - k // 2), n - 1)
                return (hi - lo + 1).astype(np.float32)
            out.append(overlap(H, size[0])[:, None] * overlap(W, size[1])[None, :])
        else:
            m0 = mask.astype(np.float32)
            out.append(np.maximum(uniform_filter(m0, size, mode="constant") * (size[0] * size[1]), 1e-6))
    return out


def _anchor(abs_raw, vp, v_min):
    """The coordinate of each pixel's most precise period (the finest where tied)."""
    f = len(abs_raw) - 1
    x = abs_raw[f]
    for j in range(f - 1, -1, -1):
        x = np.where((vp[j] <= v_min) & (vp[f] > v_min), abs_raw[j], x)
    return x


