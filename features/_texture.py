"""Texture statistics per tile: local binary patterns and co-occurrence (Haralick) features.

Both are computed once on the whole image and histogrammed per tile with one ``bincount``,
instead of calling scikit-image tile by tile (seed §4.2: LBPs compare signs of feature
differences; co-occurrence matrices give second-order statistics).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import binary_erosion
from skimage.feature import local_binary_pattern

from defectkit._validation import field_and_mask

from ._utils import tile_index

__all__ = ["lbp_histograms", "quantize", "glcm_tiles", "glcm_properties", "GLCM_PROPERTIES"]

GLCM_PROPERTIES = ("contrast", "dissimilarity", "homogeneity", "energy", "correlation", "ASM", "entropy")


def lbp_histograms(image, mask, tile: int, *, radii=(1, 2, 3), resolution: float = 0.25) -> tuple[np.ndarray, list]:
    """Rotation-invariant uniform LBP histograms per tile.

    ``P = 8 R`` neighbours at radius ``R`` (scikit-image's ``method='uniform'``, P + 2
    codes). Pixels outside the mask are left out of the histograms; each histogram is
    normalised to sum 1 (all zeros for a tile with no valid pixel).

    Returns ``(n_tiles, sum(P + 2))`` and the feature names.
    """
    img, m = field_and_mask(image, mask)
    fill = np.where(m, img, np.nanmedian(img[m]) if m.any() else 0.0)
    # Integer levels of ``resolution``: differences below it count as equal, so the
    # codes do not flicker on the last digits of a float field.
    fill = np.clip(np.rint(fill / resolution), -32000, 32000).astype(np.int32)
    idx, (ny, nx), _ = tile_index(img.shape, tile)
    nt = ny * nx
    hists, names = [], []
    for R in radii:
        P = 8 * R
        codes = local_binary_pattern(fill, P, R, method="uniform").astype(np.int64)
        # A code whose circle reaches an invalid pixel is not a texture sample.
        ok = binary_erosion(m, iterations=R, border_value=0) & (idx >= 0)
        key = idx[ok] * (P + 2) + codes[ok]
        h = np.bincount(key, minlength=nt * (P + 2)).reshape(nt, P + 2).astype(np.float64)
        s = h.sum(axis=1, keepdims=True)
        hists.append(np.divide(h, s, out=np.zeros_like(h), where=s > 0))
        names += [f"lbp_r{R}_u{c}" for c in range(P + 2)]
    return np.concatenate(hists, axis=1), names


def quantize(image, mask, levels: int, *, lo: float, hi: float) -> np.ndarray:
    """Grey levels 0..levels-1 over a fixed range ``[lo, hi]`` (clipped); -1 where invalid."""
    img = np.asarray(image, dtype=np.float64)
    q = np.floor((img - lo) / (hi - lo) * levels)
    q = np.clip(np.nan_to_num(q, nan=0), 0, levels - 1).astype(np.int64)
    return np.where(np.asarray(mask, bool) & np.isfinite(img), q, -1)


def _offset(distance, angle):
    # scikit-image's convention: the neighbour of (r, c) is (r + round(sin a d), c + round(cos a d)).
    return int(round(np.sin(angle) * distance)), int(round(np.cos(angle) * distance))


def glcm_tiles(q, tile: int, levels: int, *, distances=(1,), angles=(0.0,), symmetric=True, normed=True):
    """Grey-level co-occurrence matrices of every tile, ``(n_tiles, L, L, nd, na)``.

    Equal to ``skimage.feature.graycomatrix`` on each tile alone: pairs are counted only
    when both pixels lie in the same tile and are valid (``q >= 0``). The array is a view
    of one laid out ``(nd, na, n_tiles, L, L)``, each matrix contiguous, which
    :func:`glcm_properties` reads without a copy.
    """
    q = np.asarray(q)
    H, W = q.shape
    _, (ny, nx), _ = tile_index(q.shape, tile)
    nt = ny * nx
    L = levels
    trow = np.minimum(np.arange(H) // tile, ny - 1)
    tcol = np.minimum(np.arange(W) // tile, nx - 1)
    valid = q >= 0
    # (tile, i) part of every pixel's key; the neighbour adds its own level j.
    base = (trow[:, None] * nx + tcol[None, :]) * (L * L) + np.where(valid, q, 0) * L
    qj_all = np.where(valid, q, 0)
    out = np.zeros((len(distances), len(angles), nt, L, L))
    for di, d in enumerate(distances):
        for ai, a in enumerate(angles):
            dr, dc = _offset(d, a)
            r0, r1 = max(0, -dr), H - max(0, dr)
            c0, c1 = max(0, -dc), W - max(0, dc)
            same = (trow[r0:r1] == trow[r0 + dr:r1 + dr])[:, None] & (tcol[c0:c1] == tcol[c0 + dc:c1 + dc])[None, :]
            ok = valid[r0:r1, c0:c1] & valid[r0 + dr:r1 + dr, c0 + dc:c1 + dc] & same
            key = base[r0:r1, c0:c1][ok] + qj_all[r0 + dr:r1 + dr, c0 + dc:c1 + dc][ok]
            cnt = np.bincount(key, minlength=nt * L * L).reshape(nt, L, L).astype(np.float64)
            if symmetric:
                cnt = cnt + cnt.transpose(0, 2, 1)
            if normed:
                s = cnt.sum(axis=(1, 2), keepdims=True)
                cnt = np.divide(cnt, s, out=np.zeros_like(cnt), where=s > 0)
            out[di, ai] = cnt
    return np.moveaxis(out, (0, 1), (3, 4))


def glcm_properties(P, props=GLCM_PROPERTIES) -> dict:
    """Haralick properties of (normed) GLCMs ``(n, L, L, nd, na)`` -> ``{prop: (n, nd, na)}``.

    Formulas as ``skimage.feature.graycoprops``; a constant tile (zero variance) has
    correlation 1, as there; a tile without pairs has all properties 0 (correlation 1).
    The properties that are linear in ``P`` are one matrix product each over the ``L x L``
    cells (the weights ``(i - j)^2``, ``|i - j|``, ``1 / (1 + (i - j)^2)``), the correlation
    comes from the two marginals: no ``(n, L, L, nd, na)`` temporary but ``P log P``.
    """
    n, L = P.shape[0], P.shape[1]
    rest = P.shape[3:]
    # Rows ordered (nd, na, n): free for glcm_tiles' layout; each row is one matrix, so
    # the order changes no property.
    nr = len(rest)
    lead = np.moveaxis(P, tuple(range(3, 3 + nr)) + (0,), tuple(range(nr + 1)))   # (nd, na, n, L, L)
    flat = lead.reshape(-1, L * L)
    i, j = np.mgrid[0:L, 0:L].astype(np.float64)
    shape = tuple(rest) + (n,)
    out = {}
    linear = {"contrast": (i - j) ** 2, "dissimilarity": np.abs(i - j), "homogeneity": 1.0 / (1.0 + (i - j) ** 2)}
    for prop in props:
        if prop in linear:
            out[prop] = (flat @ linear[prop].ravel()).reshape(shape)
        elif prop in ("energy", "ASM"):
            asm = np.einsum("ij,ij->i", flat, flat).reshape(shape)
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
            out[prop] = np.where((si < 1e-15) | (sj < 1e-15), 1.0, corr).reshape(shape)
        elif prop == "entropy":
            # natural logarithm, as scikit-image
            out[prop] = -np.einsum("ij,ij->i", flat, np.log(np.where(flat > 0, flat, 1.0))).reshape(shape)
        else:
            raise ValueError(f"unknown GLCM property {prop!r}")
    return {k: np.moveaxis(v, -1, 0) for k, v in out.items()}                     # (n, nd, na)
