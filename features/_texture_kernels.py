"""Compiled per-pixel loop of the texture family's local binary patterns (numba).

:func:`features._texture.lbp_uniform` reproduces scikit-image's ``method='uniform'``
codes as numpy passes over blocks of rows, one pass per neighbour and per step of the
bilinear interpolation; on the canonical grid of a 1 MP capture (about 200 x 200 px) its
two radii cost some 20 ms, mostly numpy's per-call overhead on small blocks. Here each
pixel's circle is walked once, with the same arithmetic in the same order (the codes are
equal, ``tests/test_features.py``). Compiled on first use and cached on disk.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy", nogil=True)
def _at(img, r, c):
    """``img[r, c]``, 0 outside the image (the numpy path's zero padding)."""
    H, W = img.shape
    if r < 0 or r >= H or c < 0 or c >= W:
        return 0.0
    return img[r, c]


@njit(cache=True, error_model="numpy", nogil=True)
def lbp_uniform_codes(img, rp, cp, codes):
    """Uniform LBP codes of ``img`` (H, W) float64 into ``codes`` (H, W) int64, for the
    neighbours at row and column offsets ``rp``, ``cp`` (P,): the bilinear texture
    ``(1 - dr) * ((1 - dc) * a + dc * b) + dr * ((1 - dc) * c + dc * d)`` (a factor
    skipped where its offset is whole, as the numpy path does), bit ``k`` where it is at
    least the centre, the count of set bits where the chain changes at most twice, else
    ``P + 1``."""
    H, W = img.shape
    P = rp.shape[0]
    for r in range(H):
        fr = float(r)
        for c in range(W):
            fc = float(c)
            centre = img[r, c]
            ones = 0
            changes = 0
            prev = False
            for k in range(P):
                rr = fr + rp[k]
                cc = fc + cp[k]
                r0 = math.floor(rr)
                c0 = math.floor(cc)
                r1 = math.ceil(rr)
                c1 = math.ceil(cc)
                i0, i1, j0, j1 = int(r0), int(r1), int(c0), int(c1)
                if j0 == j1:
                    top = _at(img, i0, j0)
                    bottom = _at(img, i1, j0)
                else:
                    dc = cc - c0
                    top = (1 - dc) * _at(img, i0, j0) + dc * _at(img, i0, j1)
                    bottom = (1 - dc) * _at(img, i1, j0) + dc * _at(img, i1, j1)
                if i0 == i1:
                    tex = top
                else:
                    dr = rr - r0
                    tex = (1 - dr) * top + dr * bottom
                bit = tex >= centre
                if bit:
                    ones += 1
                if k and bit != prev:
                    changes += 1
                prev = bit
            codes[r, c] = ones if changes <= 2 else P + 1
