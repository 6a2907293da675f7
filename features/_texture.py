"""Texture statistics per tile: local binary patterns and co-occurrence (Haralick) features.

Both are computed once on the whole image and histogrammed per tile with one ``bincount``,
instead of calling scikit-image tile by tile (seed §4.2: LBPs compare signs of feature
differences; co-occurrence matrices give second-order statistics).
"""

from __future__ import annotations

import numpy as np
import cv2

from defectkit._validation import field_and_mask

from ._utils import _median_of_copy, tile_index

__all__ = ["lbp_histograms", "lbp_uniform", "quantize", "glcm_tiles", "glcm_properties", "GLCM_PROPERTIES"]

GLCM_PROPERTIES = ("contrast", "dissimilarity", "homogeneity", "energy", "correlation", "ASM", "entropy")


def lbp_histograms(image, mask, tile: int, *, radii=(1, 2, 3), resolution: float = 0.25) -> tuple[np.ndarray, list]:
    """Rotation-invariant uniform LBP histograms per tile.

    ``P = 8 R`` neighbours at radius ``R`` (scikit-image's ``method='uniform'``, P + 2
    codes). Pixels outside the mask are left out of the histograms; each histogram is
    normalised to sum 1 (all zeros for a tile with no valid pixel).

    Returns ``(n_tiles, sum(P + 2))`` and the feature names.
    """
    img, m = field_and_mask(image, mask)
    fill = np.where(m, img, _median_of_copy(img[m]) if m.any() else 0.0)     # img[m] is finite: np.nanmedian
    # Integer levels of ``resolution``: differences below it count as equal, so the
    # codes do not flicker on the last digits of a float field.
    fill = np.clip(np.rint(fill / resolution), -32000, 32000).astype(np.int32)
    idx, (ny, nx), _ = tile_index(img.shape, tile)
    nt = ny * nx
    hists, names = [], []
    for R in radii:
        P = 8 * R
        codes = lbp_uniform(fill, P, R)
        # A code whose circle reaches an invalid pixel is not a texture sample: R
        # erosions by the 4-neighbour cross, outside the image counting as invalid
        # (scipy's binary_erosion(m, iterations=R, border_value=0), a few times faster).
        ok = cv2.erode(m.view(np.uint8), _CROSS, iterations=R, borderType=cv2.BORDER_CONSTANT,
                       borderValue=0).view(bool) & (idx >= 0)
        key = idx[ok] * (P + 2) + codes[ok]
        h = np.bincount(key, minlength=nt * (P + 2)).reshape(nt, P + 2).astype(np.float64)
        s = h.sum(axis=1, keepdims=True)
        hists.append(np.divide(h, s, out=np.zeros_like(h), where=s > 0))
        names += [f"lbp_r{R}_u{c}" for c in range(P + 2)]
    return np.concatenate(hists, axis=1), names


_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))

#: Image rows per block of :func:`lbp_uniform`: its temporaries stay in cache.
_LBP_ROWS = 16


def lbp_uniform(image, P: int, R: int) -> np.ndarray:
    """``skimage.feature.local_binary_pattern(image, P, R, method="uniform")`` as int64,
    value for value: :func:`_lbp_uniform_numpy`'s codes from a compiled per-pixel loop
    (``features._texture_kernels``), some ten times faster on the canonical grid."""
    from ._texture_kernels import lbp_uniform_codes

    img = np.ascontiguousarray(image, dtype=np.float64)
    ang = 2 * np.pi * np.arange(P, dtype=np.double) / P
    rp = np.round(-float(R) * np.sin(ang), 5)
    cp = np.round(float(R) * np.cos(ang), 5)
    codes = np.empty(img.shape, dtype=np.int64)
    lbp_uniform_codes(img, rp, cp, codes)
    return codes


def _lbp_uniform_numpy(image, P: int, R: int) -> np.ndarray:
    """``skimage.feature.local_binary_pattern(image, P, R, method="uniform")`` as int64,
    value for value, vectorised over the image (the formulation :func:`lbp_uniform`'s
    kernel replaced; the tests compare the two).

    The same arithmetic in the same order as scikit-image's per-pixel loop: neighbour
    ``k`` at ``(r + rp_k, c + cp_k)`` with ``rp, cp`` the circle's offsets rounded to 5
    decimals, bilinear weights ``r + rp - floor(r + rp)`` of that very row and column
    (they differ in the last bits from row to row, and a pattern on an integer image
    turns on such ties), zero outside the image, bit ``k`` set where ``texture - centre
    >= 0``; the code is the number of set bits where the chain ``0 .. P-1`` changes at
    most twice (not counting the wrap from ``P-1`` back to 0, as scikit-image), ``P + 1``
    otherwise. A few times faster than the per-pixel loop on a 1 MP field.
    """
    img = np.ascontiguousarray(image, dtype=np.float64)
    H, W = img.shape
    ang = 2 * np.pi * np.arange(P, dtype=np.double) / P
    rp = np.round(-float(R) * np.sin(ang), 5)
    cp = np.round(float(R) * np.cos(ang), 5)
    pad = int(np.ceil(np.max(np.abs(np.concatenate([rp, cp]))))) + 1
    big = np.zeros((H + 2 * pad, W + 2 * pad))
    big[pad:pad + H, pad:pad + W] = img
    rows, cols = np.arange(H, dtype=np.double), np.arange(W, dtype=np.double)
    taps, col_taps = [], {}
    for k in range(P):
        r, c = rows + rp[k], cols + cp[k]
        r0, c0 = np.floor(r), np.floor(c)
        # The neighbour's floor and ceil are the pixel's own row and column shifted by a
        # constant: true unless ``r + rp`` rounds onto an integer (rows beyond 2^40).
        fr, cr, fc, cc = (int(np.floor(rp[k])), int(np.ceil(rp[k])), int(np.floor(cp[k])), int(np.ceil(cp[k])))
        if not (np.array_equal(r0, rows + fr) and np.array_equal(np.ceil(r), rows + cr)
                and np.array_equal(c0, cols + fc) and np.array_equal(np.ceil(c), cols + cc)):
            raise AssertionError("LBP neighbour offsets are not constant over the image")
        # Neighbours on one column offset share their interpolation along the row.
        j = col_taps.setdefault(float(cp[k]), (len(col_taps), fc, cc, (c - c0)[None, :]))[0]
        taps.append((j, fr, cr, (r - r0)[:, None]))
    col_taps = sorted(col_taps.values())
    codes = np.empty((H, W), dtype=np.int64)
    n = min(H, _LBP_ROWS)
    lo, hi = min(t[1] for t in taps), max(t[2] for t in taps)       # rows reached above and below
    rowint = [np.empty((n + hi - lo, W)) for _ in col_taps]
    t1, t2 = np.empty((n + hi - lo, W)), np.empty((n + hi - lo, W))
    bit, prev, diff = (np.empty((n, W), dtype=bool) for _ in range(3))
    ones, changes = np.empty((n, W), dtype=np.uint8), np.empty((n, W), dtype=np.uint8)
    for v0 in range(0, H, _LBP_ROWS):
        v1 = min(H, v0 + _LBP_ROWS)
        b = v1 - v0
        m = b + hi - lo
        # Along the row: (1 - dc) * left + dc * right, on the rows the taps reach.
        rowsrc = lambda du: big[pad + v0 + lo:pad + v1 + hi, pad + du:pad + W + du]  # noqa: E731
        horiz = []
        for (j, fc, cc, dc), buf in zip(col_taps, rowint):
            if fc == cc:                  # dc == 0: (1 - 0) * left + 0 * right is left itself
                horiz.append(rowsrc(fc))
                continue
            h = buf[:m]
            np.multiply(1 - dc, rowsrc(fc), out=h)
            np.multiply(dc, rowsrc(cc), out=t2[:m])
            np.add(h, t2[:m], out=h)
            horiz.append(h)
        centre = img[v0:v1]
        o, ch, tx, tt, bb, pb, db = (a[:b] for a in (ones, changes, t1, t2, bit, prev, diff))
        o.fill(0)
        ch.fill(0)
        for k, (j, fr, cr, dr) in enumerate(taps):
            h = horiz[j]
            top, bottom = h[fr - lo:fr - lo + b], h[cr - lo:cr - lo + b]
            if fr == cr:                  # dr == 0: the texture is ``top`` itself
                tex = top
            else:
                dr = dr[v0:v1]
                np.multiply(1 - dr, top, out=tx)
                np.multiply(dr, bottom, out=tt)
                tex = np.add(tx, tt, out=tx)
            # texture - centre >= 0 is texture >= centre for finite doubles (a difference
            # rounds to zero only when both are equal, and never changes sign).
            np.greater_equal(tex, centre, out=bb)
            o += bb
            if k:
                np.not_equal(bb, pb, out=db)
                ch += db
            bb, pb = pb, bb
        codes[v0:v1] = np.where(ch <= 2, o, P + 1)
    return codes


def quantize(image, mask, levels: int, *, lo: float, hi: float) -> np.ndarray:
    """Grey levels 0..levels-1 over a fixed range ``[lo, hi]`` (clipped); -1 where invalid."""
    img = np.asarray(image, dtype=np.float64)
    q = np.floor((img - lo) / (hi - lo) * levels)
    q = np.clip(np.nan_to_num(q, nan=0), 0, levels - 1).astype(np.int64)
    return np.where(np.asarray(mask, bool) & np.isfinite(img), q, -1)


def _offset(distance, angle):
    # scikit-image's convention: the neighbour of (r, c) is (r + round(sin a d), c + round(cos a d)).
    return int(round(np.sin(angle) * distance)), int(round(np.cos(angle) * distance))


class _GlcmCounter:
    """Per-tile co-occurrence counting of one quantised image, one offset at a time."""

    def __init__(self, q, tile: int, levels: int):
        q = np.asarray(q)
        self.H, self.W = H, W = q.shape
        _, (ny, nx), _ = tile_index(q.shape, tile)
        self.nt = ny * nx
        self.L = L = levels
        self.trow = np.minimum(np.arange(H) // tile, ny - 1)
        self.tcol = np.minimum(np.arange(W) // tile, nx - 1)
        self.valid = q >= 0
        # (tile, i) part of every pixel's key; the neighbour adds its own level j.
        self.base = (self.trow[:, None] * nx + self.tcol[None, :]) * (L * L) + np.where(self.valid, q, 0) * L
        self.qj = np.where(self.valid, q, 0)

    def matrices(self, distance, angle, out, *, symmetric=True, normed=True):
        """The (n_tiles, L, L) matrices of one offset, written into ``out``."""
        H, W, L, nt = self.H, self.W, self.L, self.nt
        trow, tcol, valid = self.trow, self.tcol, self.valid
        dr, dc = _offset(distance, angle)
        r0, r1 = max(0, -dr), H - max(0, dr)
        c0, c1 = max(0, -dc), W - max(0, dc)
        same = (trow[r0:r1] == trow[r0 + dr:r1 + dr])[:, None] & (tcol[c0:c1] == tcol[c0 + dc:c1 + dc])[None, :]
        ok = valid[r0:r1, c0:c1] & valid[r0 + dr:r1 + dr, c0 + dc:c1 + dc] & same
        # Keys of every pair, then one boolean gather (not one per operand).
        key = np.add(self.base[r0:r1, c0:c1], self.qj[r0 + dr:r1 + dr, c0 + dc:c1 + dc])[ok]
        cnt = np.bincount(key, minlength=nt * L * L).reshape(nt, L, L)
        # Counts are integers, so the float sums are exact and the same in any order; a
        # tile without pairs stays zero.
        if symmetric:
            np.add(cnt, cnt.transpose(0, 2, 1), out=out)
        else:
            out[...] = cnt
        if normed:
            s = out.sum(axis=(1, 2), keepdims=True)
            np.divide(out, s, out=out, where=s > 0)
        return out


def glcm_tiles(q, tile: int, levels: int, *, distances=(1,), angles=(0.0,), symmetric=True, normed=True):
    """Grey-level co-occurrence matrices of every tile, ``(n_tiles, L, L, nd, na)``.

    Equal to ``skimage.feature.graycomatrix`` on each tile alone: pairs are counted only
    when both pixels lie in the same tile and are valid (``q >= 0``). The array is a view
    of one laid out ``(nd, na, n_tiles, L, L)``, each matrix contiguous, which
    :func:`glcm_properties` reads without a copy.
    """
    g = _GlcmCounter(q, tile, levels)
    out = np.zeros((len(distances), len(angles), g.nt, levels, levels))
    for di, d in enumerate(distances):
        for ai, a in enumerate(angles):
            g.matrices(d, a, out[di, ai], symmetric=symmetric, normed=normed)
    return np.moveaxis(out, (0, 1), (3, 4))


#: Rows (matrices) per block of the entropy's temporaries: a few hundred kB, in cache.
_ROWS = 512


def glcm_properties(P, props=GLCM_PROPERTIES) -> dict:
    """Haralick properties of (normed) GLCMs ``(n, L, L, nd, na)`` -> ``{prop: (n, nd, na)}``.

    Formulas as ``skimage.feature.graycoprops``; a constant tile (zero variance) has
    correlation 1, as there; a tile without pairs has all properties 0 (correlation 1).
    The properties that are linear in ``P`` are one matrix product each over the ``L x L``
    cells (the weights ``(i - j)^2``, ``|i - j|``, ``1 / (1 + (i - j)^2)``), the correlation
    comes from the two marginals, the entropy's logarithm is taken by blocks of matrices: no
    ``(n, L, L, nd, na)`` temporary.
    """
    n, L = P.shape[0], P.shape[1]
    rest = P.shape[3:]
    # Rows ordered (nd, na, n): free for glcm_tiles' layout; each row is one matrix, so
    # the order changes no property.
    nr = len(rest)
    lead = np.moveaxis(P, tuple(range(3, 3 + nr)) + (0,), tuple(range(nr + 1)))   # (nd, na, n, L, L)
    shape = tuple(rest) + (n,)
    out = {k: v.reshape(shape) for k, v in _matrix_properties(lead.reshape(-1, L * L), L, props).items()}
    return {k: np.moveaxis(v, -1, 0) for k, v in out.items()}                     # (n, nd, na)


def _matrix_properties(flat, L, props) -> dict:
    """Haralick properties of normed GLCMs, one ``L * L`` row each -> ``{prop: (rows,)}``."""
    i, j = np.mgrid[0:L, 0:L].astype(np.float64)
    out = {}
    linear = {"contrast": (i - j) ** 2, "dissimilarity": np.abs(i - j), "homogeneity": 1.0 / (1.0 + (i - j) ** 2)}
    for prop in props:
        if prop in linear:
            out[prop] = flat @ linear[prop].ravel()
        elif prop in ("energy", "ASM"):
            asm = np.einsum("ij,ij->i", flat, flat)
            out[prop] = np.sqrt(asm) if prop == "energy" else asm
        elif prop == "correlation":
            cells = flat.reshape(-1, L, L)
            pi, pj = cells.sum(axis=2), cells.sum(axis=1)               # marginals over j and i
            lv = np.arange(L, dtype=np.float64)
            mi, mj = pi @ lv, pj @ lv
            si = np.sqrt(np.maximum(pi @ (lv * lv) - mi * mi, 0.0))
            sj = np.sqrt(np.maximum(pj @ (lv * lv) - mj * mj, 0.0))
            cov = flat @ (i * j).ravel() - mi * mj
            with np.errstate(invalid="ignore", divide="ignore"):
                corr = cov / (si * sj)
            out[prop] = np.where((si < 1e-15) | (sj < 1e-15), 1.0, corr)
        elif prop == "entropy":
            # natural logarithm, as scikit-image; by blocks of rows (each row one matrix,
            # so the same values): the log of a whole 1 MP stack is a 64 MB temporary,
            # and its allocation faults in fresh pages on every call.
            ent = np.empty(len(flat))
            for r0 in range(0, len(flat), _ROWS):
                c = flat[r0:r0 + _ROWS]
                ent[r0:r0 + _ROWS] = np.einsum("ij,ij->i", c, np.log(np.where(c > 0, c, 1.0)))
            out[prop] = -ent
        else:
            raise ValueError(f"unknown GLCM property {prop!r}")
    return out
