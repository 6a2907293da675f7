"""The sequence checked against the frames: input mistakes named in one line.

Each check looks for the signature of one mistake and raises :class:`CaptureError` (one
line naming the field) only on clear evidence; real stations' quirks pass:

- **uniform references**: the level-1 frame darker than the level-0 frame over the lit
  field (swapped, or not the frames the sequence says);
- **phase order**: a period's frames leave residuals far above the noise under the stated
  shifts once what a station legitimately adds is taken out (the field's 2nd and 3rd
  harmonics, a per-frame brightness offset and gain: flicker, exposure drift), and, where
  some order of the same frames fits, that order is named;
- **reversed shifts**: one period's phase runs against the others' over the field;
  the whole axis against the calibrated geometry (the screen points the prior predicts);
- **x and y swapped**: the decoded axes vary along the directions the geometry predicts
  for the other axis.

A frame 10 DN brighter than its repeat, a repeated shift, a 25 % second harmonic: none of
them raises.
"""

from __future__ import annotations

import itertools
import re

import numpy as np

from ._errors import CaptureError
from ._phase import _design, fit_phase, rss_without_harmonic
from .geometry import _unit, prior_screen_of_rays, sight_rays

_TWO_PI = 2.0 * np.pi


def _bands(H, W, n_bands=5, rows=5, max_px=1 << 14):
    """Flat indices of a few full-width bands of rows spread over the field, and their shape."""
    rows = min(rows, H)
    n_bands = max(1, min(n_bands, H // max(rows, 1), max_px // max(rows * W, 1)))
    starts = np.linspace(0, H - rows, n_bands).astype(np.int64)
    idx = np.concatenate([(np.arange(s, s + rows)[:, None] * W + np.arange(W)[None, :]).ravel() for s in starts])
    return idx, (n_bands, rows, W)


def _strong(f, frac=0.3):
    B = f.amplitude
    ok = np.isfinite(B) & ~f.saturated
    if not ok.any():
        return ok
    return ok & (B >= np.percentile(B[ok], 100 * (1 - frac))) & (B > 0)


def _order_residual(X, shifts, A):
    """Median residual variance under ``shifts`` after harmonics and per-frame gain/offset, DN^2."""

    f = fit_phase(X, shifts, need_rss=True)
    rss = rss_without_harmonic(X, shifts, f)
    # Per-frame offset and gain (flicker, exposure drift): regress each frame's residual on
    # [1, A] over the pixels and take it out (2 N numbers for the whole field).
    D = _design(np.asarray(shifts, dtype=np.float64))
    coef = np.stack([f.offset, f.amplitude * np.cos(f.phase), f.amplitude * np.sin(f.phase)])
    r = X - D @ coef
    # least squares of each frame's residual on [1, A] by the 2 x 2 normal equations
    n_, sa, saa = float(A.size), float(np.sum(A)), float(np.sum(A * A))
    det = n_ * saa - sa * sa
    if det > 1e-9 * max(n_ * saa, 1.0):
        sr, sar = r.sum(axis=1), r @ A
        b0 = (saa * sr - sa * sar) / det
        b1 = (n_ * sar - sa * sr) / det
        r2 = r - b0[:, None] - b1[:, None] * A[None, :]
    else:
        r2 = r - r.mean(axis=1, keepdims=True)
    dof = len(shifts) - 3
    # The gain/offset removal can only lower the residual; take the smaller reading.
    v = np.minimum(rss, np.sum(r2 * r2, axis=0)) / max(dof, 1)
    return float(np.median(v)), f


def check_sequence(capture, plans, uniform, flat_s, cols, black):
    """Raise a one-line :class:`CaptureError` when the frames contradict the sequence."""

    src = capture.path or "capture"
    frames = capture.frames
    F, H, W = frames.shape
    _check_uniform(src, frames, uniform, black)
    idx, shape = _bands(H, W)
    flat = frames.reshape(F, -1)
    Xb = flat[:, idx].astype(np.float64)
    _check_name_order(src, capture, plans, flat, idx)
    # The noise the order check compares with: the smaller of the periods' median residual
    # (most periods are in order even when one is not) and the white frame's high-pass.
    stats = []
    # Each period's plain fit on the bands, shared with _check_directions (the same fit).
    fits = {}
    for axis, plan in plans.items():
        for p, fidx, sh in plan.phases:
            if len(sh) < 4:
                continue
            X = Xb[fidx]
            A = X.mean(axis=0)
            fits[(axis, p)] = fit_phase(X, sh, need_rss=False)
            strong = _strong(fits[(axis, p)])
            if np.count_nonzero(strong) < 32:
                continue
            sel = np.flatnonzero(strong)
            if sel.size > 4096:
                sel = sel[:: sel.size // 4096 + 1]
                strong = np.zeros_like(strong)
                strong[sel] = True
            v, f = _order_residual(X[:, strong], sh, A[strong])
            stats.append((axis, p, fidx, sh, strong, v, float(np.median(f.amplitude ** 2))))
    if not stats:
        _check_directions(src, capture, plans, Xb, idx, shape, fits)
        return
    noise2 = max(1.0 / 12.0, min(float(np.median([t[5] for t in stats])), _noise_floor(Xb, shape, uniform)))
    for axis, p, fidx, sh, strong, v, B2 in stats:
        # Under the stated shifts the residual is noise; frames out of order leave a share
        # of the fringe itself: demand both.
        if not (v > 25.0 * noise2 and v > 0.002 * B2):
            continue
        Xs = Xb[fidx][:, strong]
        As = Xs.mean(axis=0)
        where = f"sequence[{fidx[0]}..{fidx[-1]}]"
        best = _best_order(Xs, sh, As)
        if best is not None and best[0] < 0.25 * v:
            order = [fidx[i] for i in best[1]]
            raise CaptureError(src, where, (
                f"the frames of axis {axis} period {p:g} px do not follow the stated phase shifts "
                f"(residual {np.sqrt(v):.1f} DN rms against noise {np.sqrt(noise2):.1f} DN) but fit them in the "
                f"order of frames {order}: frames out of order"))
        raise CaptureError(src, where, (
            f"the frames of axis {axis} period {p:g} px do not follow the stated phase shifts (residual "
            f"{np.sqrt(v):.1f} DN rms against noise {np.sqrt(noise2):.1f} DN, fringe amplitude "
            f"{np.sqrt(B2):.0f} DN): frames out of order or from another sequence"))
    _check_directions(src, capture, plans, Xb, idx, shape, fits)


def _noise_floor(Xb, shape, uniform):
    """A generous intensity noise^2 (DN^2) for the order check: spatial, from a flat frame.

    The high-pass (pixel minus its 4-neighbour mean) of the white reference within the
    bands, or of the first frame; texture and fringes only raise it (fewer alarms).
    """
    nb, rows, W = shape
    white = [i for i, lv in uniform if lv >= 0.5]
    f = Xb[white[-1] if white else 0].reshape(nb, rows, W)
    if rows < 3 or W < 3:
        return 1.0
    lap = f[:, 1:-1, 1:-1] - 0.25 * (f[:, :-2, 1:-1] + f[:, 2:, 1:-1] + f[:, 1:-1, :-2] + f[:, 1:-1, 2:])
    lap = lap.ravel()
    mad = np.median(np.abs(lap - np.median(lap)))
    s = 1.4826 * mad / np.sqrt(1.25)
    return max(s * s, 1.0)


def _check_uniform(src, frames, uniform, black):
    lv = {}
    for i, level in uniform:
        lv.setdefault(level, i)
    if 0.0 not in lv or 1.0 not in lv:
        return
    i0, i1 = lv[0.0], lv[1.0]
    w = frames[i1].astype(np.float64)
    b = frames[i0].astype(np.float64)
    d = w - b
    lit = np.maximum(w, b) > black + 0.1 * (np.percentile(np.maximum(w, b), 99) - black)
    if np.count_nonzero(lit) < 32:
        return
    med = float(np.median(d[lit]))
    spread = float(np.percentile(np.abs(d[lit]), 90))
    if med < 0 and -med > 0.3 * spread:
        raise CaptureError(src, f"sequence[{i1}]", (
            f"the uniform level-1.0 frame is darker than the level-0.0 frame sequence[{i0}] over the lit field "
            f"(median {med:.0f} DN): the white and black references are swapped"))


def _best_order(X, shifts, A):
    """(residual, permutation) of the frames that fits the stated shifts best, or None."""
    n = len(shifts)
    if n > 7:
        perms = [_svd_order(X, shifts)]
        perms = [p for p in perms if p is not None]
    else:
        perms = list(itertools.permutations(range(n)))
    scored = [(_order_residual(X[list(perm)], shifts, A)[0], list(perm)) for perm in perms]
    if not scored:
        return None
    v_best = min(v for v, _ in scored)
    # A cyclic rotation or a reversal of an order fits as well (a phase offset, a sign):
    # name the one that moves the fewest frames.
    # Ties (a swap of the middle frames fits like a swap of the outer ones, reversed):
    # keep the earliest frames in place.
    def first_moved(perm):
        return next((i for i, j in enumerate(perm) if i != j), len(perm))
    near = [(sum(i != j for i, j in enumerate(perm)), -first_moved(perm), v, perm)
            for v, perm in scored if v <= 1.2 * v_best]
    *_, v, perm = min(near, key=lambda t: (t[0], t[1], t[2]))
    return v, perm


def _svd_order(X, shifts):
    """The frame order the data imply: each frame's angle in the fringe's 2-D subspace."""
    Y = X - X.mean(axis=0, keepdims=True)
    Y = Y - Y.mean(axis=1, keepdims=True)
    try:
        U, S, _ = np.linalg.svd(Y, full_matrices=False)
    except np.linalg.LinAlgError:
        return None
    ang = np.arctan2(U[:, 1] * S[1], U[:, 0] * S[0])
    target = np.argsort(np.mod(np.asarray(shifts) - shifts[0], _TWO_PI))
    order = np.argsort(np.mod(ang - ang[0], _TWO_PI))
    perm = [0] * len(shifts)
    for t, o in zip(target, order):
        perm[t] = int(o)
    return perm


def _check_name_order(src, capture, plans, flat, idx):
    """Frame files listed sorted as text (frame_10 before frame_2) where numeric order fits."""

    names = capture.meta.frames
    if not isinstance(names, list) or len(names) < 2:
        return

    def key(s):
        return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]
    natural = sorted(range(len(names)), key=lambda i: key(names[i]))
    if natural == list(range(len(names))) or names != sorted(names):
        return
    # The numeric order of the files, shown in the sequence's slots.
    X = flat[:, idx].astype(np.float64)
    Xn = X[natural]

    def total(Y):
        out = 0.0
        for plan in plans.values():
            for _, fidx, sh in plan.phases:
                if len(sh) >= 4:
                    Z = Y[fidx]
                    out += _order_residual(Z, sh, Z.mean(axis=0))[0]
        return out
    listed, numeric = total(X), total(Xn)
    if numeric < 0.5 * listed:
        raise CaptureError(src, "frames", (
            f"lists the frame files sorted as text ({names[0]}, {names[1]}, {names[2] if len(names) > 2 else ''} ...): "
            f"in numeric order they fit the sequence ({np.sqrt(numeric / max(listed, 1e-12)):.2f} of the residual); "
            "list them in the order shown"))


def _phase_grad(f, shape):
    """Mean phase gradient per pixel (d/du, d/dv) from phasor products within bands, rad/px."""
    nb, rows, W = shape
    z = np.exp(1j * f.phase).reshape(nb, rows, W) * np.nan_to_num(f.amplitude.reshape(nb, rows, W))
    gu = np.angle(z[:, :, 1:] * np.conj(z[:, :, :-1]))
    gv = np.angle(z[:, 1:, :] * np.conj(z[:, :-1, :]))
    gu = np.pad(gu, ((0, 0), (0, 0), (0, 1)), constant_values=np.nan)
    gv = np.pad(gv, ((0, 0), (0, 1), (0, 0)), constant_values=np.nan)
    return gu.reshape(-1), gv.reshape(-1)


def _prior_screen_at(camera, screen, prior, idx):
    """``geometry.prior_screen_xy(camera, screen, prior).reshape(-1, 2)[idx]``: the screen
    points the prior predicts at the flat pixel indices ``idx`` only, (N, 2).

    The same arithmetic per pixel on the bands' rays alone: the whole field's was most of the
    sequence check (at 1 MP some 150 ms for the 16 k pixels the check reads).
    ``tests/test_decode_diagnosis.py`` compares the two.
    """
    W, H = camera.width, camera.height
    idx = np.asarray(idx, dtype=np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= H * W):
        raise IndexError("pixel index outside the camera")
    pixels = np.stack([(idx % W).astype(np.float64), (idx // W).astype(np.float64)], axis=-1)
    return prior_screen_of_rays(camera, screen, prior, _unit(sight_rays(camera, pixels)))


def _check_directions(src, capture, plans, Xb, idx, shape, fits=None):
    """Reversed shifts (one period against the others, or an axis against the geometry), x/y swapped.

    ``fits``: the periods' plain fits on ``Xb`` already made, by (axis, period); the others
    are fitted here.
    """

    fits = {} if fits is None else fits
    grads = {}
    for axis, plan in plans.items():
        prev = None
        for p, fidx, sh in plan.phases:
            f = fits.get((axis, p))
            if f is None:
                f = fit_phase(Xb[fidx], sh, need_rss=False)
            gu, gv = _phase_grad(f, shape)
            # Only pixels that carry fringes count: dark ones (background, a black pocket)
            # have no phase, and their zero gradients would let an aliased period through
            # the gate below.
            B = np.where(np.isfinite(f.amplitude) & ~f.saturated, f.amplitude, 0.0)
            lit = B > 0.2 * np.percentile(B, 90)
            gu, gv = np.where(lit, gu, np.nan), np.where(lit, gv, np.nan)
            g = np.stack([gu, gv], 1) * (p / _TWO_PI)          # screen px per camera px
            if prev is not None:
                # A period that aliases between neighbouring pixels (the coarser period's
                # gradient predicts a step near pi or beyond) shows a wrapped, even reversed
                # gradient; temporal decoding does not mind, so it says nothing here.
                step = np.hypot(prev[1][:, 0], prev[1][:, 1]) * (_TWO_PI / p)
                step = step[np.isfinite(step)]
                if step.size and np.median(step) >= 1.0:
                    continue
            # Only periods whose step per camera pixel stays well below pi carry a clean gradient.
            hyp = np.hypot(gu, gv)
            hyp = hyp[np.isfinite(hyp)]
            if hyp.size < 64 or np.median(hyp) >= 1.0:
                continue
            if prev is not None:
                pp, pg = prev
                dot = np.nansum(g * pg, axis=1)
                ok = np.isfinite(dot) & (np.abs(dot) > 0)
                if np.count_nonzero(ok) >= 64:
                    neg = float(np.mean(dot[ok] < 0))
                    if neg > 0.9:
                        raise CaptureError(src, f"sequence[{fidx[0]}..{fidx[-1]}]", (
                            f"the phase of axis {axis} period {p:g} px runs against period {pp:g} px over "
                            f"{100 * neg:.0f} % of the field: its shifts are reversed"))
            prev = (p, g)
            grads[axis] = g
    if capture.meta.prior is None or not grads:
        return

    try:
        pred = _prior_screen_at(capture.meta.camera, capture.meta.screen, capture.meta.prior, idx)
    except Exception:
        return
    nb, rows, W = shape
    pg = {}
    for j, a in enumerate("xy"):
        c = pred[:, j].reshape(nb, rows, W)
        gu = np.pad(np.diff(c, axis=2), ((0, 0), (0, 0), (0, 1)), constant_values=np.nan)
        gv = np.pad(np.diff(c, axis=1), ((0, 0), (0, 1), (0, 0)), constant_values=np.nan)
        pg[a] = np.stack([gu.reshape(-1), gv.reshape(-1)], 1)

    def cos(a, b):
        dot = np.nansum(a * b, axis=1)
        na = np.sqrt(np.nansum(a * a, axis=1))
        nb_ = np.sqrt(np.nansum(b * b, axis=1))
        ok = np.isfinite(dot) & (na > 0) & (nb_ > 0)
        if np.count_nonzero(ok) < 64:
            return np.nan
        return float(np.median(dot[ok] / (na[ok] * nb_[ok])))

    if set(grads) == {"x", "y"}:
        same = abs(cos(grads["x"], pg["x"])) + abs(cos(grads["y"], pg["y"]))
        cross = abs(cos(grads["x"], pg["y"])) + abs(cos(grads["y"], pg["x"]))
        if np.isfinite(same) and np.isfinite(cross) and cross > 1.4 and same < 0.6:
            raise CaptureError(src, "sequence", (
                "the frames stated as axis x vary along the screen's y and those stated as y along its x "
                "(against the calibrated geometry): the x and y blocks are swapped"))
    for a, g in grads.items():
        c = cos(g, pg[a])
        if np.isfinite(c) and c < -0.7:
            raise CaptureError(src, "sequence", (
                f"the decoded screen {a} runs against the calibrated geometry (direction cosine {c:.2f} with the "
                f"screen points the prior predicts): the phase shifts of axis {a} are reversed"))
