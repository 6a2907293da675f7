"""Compiled per-pixel passes of the coarse normal refinement (numba).

:func:`defectkit.geometry.normals_from_decoded` with ``coarse_block_mm`` (inline inspection,
training) iterates: surface points on the current heights -> normals by the law of
reflection -> part-frame slopes -> height gradients along the pixel grid through each
pixel's footprint -> block means -> heights on the coarse grid -> back to every pixel.
Written as whole-field numpy expressions every step of that chain made a float64 pass (or
three, for the vectors) over the 1 MP field, some 60 passes per iteration. These kernels
run the per-pixel chain once per pixel with its temporaries in registers:

- :func:`surface_rows`: from a height (or the prior plane), the surface point, the unit
  normal ``(r̂ - ŝ) / |r̂ - ŝ|`` and the part-frame point and slopes, exactly the
  expressions of :func:`~defectkit.geometry.intersect_plane`,
  :func:`~defectkit.geometry.reflection_normals`, :meth:`PartFrame.to_part` and
  :func:`~defectkit.geometry.slopes_from_normals`;
- :func:`block_gradient_rows`: :func:`~defectkit.geometry.footprint_gradients` (the
  central differences of :func:`defectkit._grid.grid_gradient`, one-sided at the border and
  beside NaN) summed per refinement block, without the full-size gradient fields.

The arithmetic is the numpy code's, operation for operation; sums are accumulated in
another order, so results agree to rounding (``tests/test_refinement.py`` compares them
with the numpy formulation). Compiled on first use and cached on disk; nothing here is
imported until normals are computed.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_NAN = np.nan


@njit(cache=True, error_model="numpy", nogil=True, inline="always")
def _mirror_normal(px, py, pz, a, b, SR, St, R):
    """The refinement passes' shared arithmetic: the unit normal that mirrors the sight
    ray to the surface point ``p`` (camera mm) onto the screen point at ``a, b`` (screen
    mm; the screen's rotation columns ``SR`` and origin ``St``), ``n = unit(unit(l - p) -
    unit(p))`` (``geometry.reflection_normals``), and that normal in the part frame
    (``n @ R``). One division per norm (a reciprocal, then products): equal to the
    quotients to an ulp, at a third of the cost of nine divisions. Inlined, so each pass
    stays one loop body (and the vectorizing ones vectorize)."""
    lx = a * SR[0, 0] + b * SR[0, 1] + St[0]
    ly = a * SR[1, 0] + b * SR[1, 1] + St[1]
    lz = a * SR[2, 0] + b * SR[2, 1] + St[2]
    vx, vy, vz = lx - px, ly - py, lz - pz
    iv = 1.0 / math.sqrt(vx * vx + vy * vy + vz * vz)
    ip = 1.0 / math.sqrt(px * px + py * py + pz * pz)
    mx, my, mz = vx * iv - px * ip, vy * iv - py * ip, vz * iv - pz * ip
    im = 1.0 / math.sqrt(mx * mx + my * my + mz * mz)
    nx, ny, nz = mx * im, my * im, mz * im
    ax = nx * R[0, 0] + ny * R[1, 0] + nz * R[2, 0]
    ay = nx * R[0, 1] + ny * R[1, 1] + nz * R[2, 1]
    az = nx * R[0, 2] + ny * R[1, 2] + nz * R[2, 2]
    return px, py, pz, nx, ny, nz, ax, ay, az


@njit(cache=True, error_model="numpy", nogil=True)
def surface_rows(r0, r1, K, rays, use_rays, sxy, pitch, SR, St, R, o, nh, p_dot_n, h, first, valid_in,
                 xp, yp, sl, ok, normal_out, pos_out, slopes_out, height_out, store):
    """Rows ``r0:r1`` of the surface on heights ``h`` (or on the prior plane, ``first``).

    ``K`` (3, 3) intrinsics; ``rays`` (H, W, 3) sight rays, read only where ``use_rays``
    (lens distortion), else formed from ``K`` as :func:`~defectkit.geometry.sight_rays`
    does; ``sxy`` (H, W, 2) decoded screen px, placed in the camera frame with the screen's
    ``pitch``, ``SR``, ``St``; ``R``, ``o`` the part frame, ``nh`` its normal, ``p_dot_n``
    ``o . nh``.

    Without ``store``: ``ok`` = ``valid_in`` with finite slopes, and where ``ok`` the
    part-frame ``xp``, ``yp`` and slopes ``sl`` (H, W, 2), NaN elsewhere in ``xp``, ``yp``.
    With ``store``: the outputs of :class:`~defectkit.geometry.NormalField` where
    ``valid_in`` (normal, position, slopes, part-frame height), NaN elsewhere.
    """
    W = sxy.shape[1]
    k00, k01, k02, k11, k12 = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    for i in range(r0, r1):
        v = float(i)
        ry0 = (v - k12) / k11
        skew = k02 + k01 * (v - k12) / k11
        for j in range(W):
            if use_rays:
                rx, ry, rz = rays[i, j, 0], rays[i, j, 1], rays[i, j, 2]
            else:
                rx = (float(j) - skew) / k00
                ry = ry0
                rz = 1.0
            vin = valid_in[i, j]
            if not vin:
                if store:
                    for c in range(3):
                        normal_out[i, j, c] = _NAN
                        pos_out[i, j, c] = _NAN
                    slopes_out[i, j, 0] = _NAN
                    slopes_out[i, j, 1] = _NAN
                    height_out[i, j] = _NAN
                else:
                    ok[i, j] = False
                    xp[i, j] = _NAN
                    yp[i, j] = _NAN
                continue
            dn = rx * nh[0] + ry * nh[1] + rz * nh[2]
            if first:
                lam = p_dot_n / dn
                if not lam > 0:
                    lam = _NAN
            else:
                lam = (h[i, j] + p_dot_n) / dn
            px, py, pz = rx * lam, ry * lam, rz * lam
            # The screen point (screen mm), its normal in the camera and the part frame.
            px, py, pz, nx, ny, nz, ax, ay, az = _mirror_normal(px, py, pz, sxy[i, j, 0] * pitch[0],
                                                                sxy[i, j, 1] * pitch[1], SR, St, R)
            # Part frame: (p - o) @ R; slopes -n_x / n_z, -n_y / n_z.
            qx, qy, qz = px - o[0], py - o[1], pz - o[2]
            iz = -1.0 / az
            s0 = ax * iz
            s1 = ay * iz
            if store:
                normal_out[i, j, 0], normal_out[i, j, 1], normal_out[i, j, 2] = nx, ny, nz
                pos_out[i, j, 0], pos_out[i, j, 1], pos_out[i, j, 2] = px, py, pz
                slopes_out[i, j, 0], slopes_out[i, j, 1] = s0, s1
                height_out[i, j] = qx * R[0, 2] + qy * R[1, 2] + qz * R[2, 2]
                continue
            good = math.isfinite(s0) and math.isfinite(s1)
            if first:
                good = good and math.isfinite(px) and math.isfinite(py) and math.isfinite(pz)
            ok[i, j] = good
            if good:
                xp[i, j] = qx * R[0, 0] + qy * R[1, 0] + qz * R[2, 0]
                yp[i, j] = qx * R[0, 1] + qy * R[1, 1] + qz * R[2, 1]
                sl[i, j, 0] = s0
                sl[i, j, 1] = s1
            else:
                xp[i, j] = _NAN
                yp[i, j] = _NAN


@njit(cache=True, error_model="numpy", nogil=True, inline="always")
def _d(f, i, j, axis, n):
    """:func:`defectkit._grid._diff` at one pixel: the central difference, the forward or
    backward one where it is NaN (forward first), one-sided on the border."""
    if n < 2:
        return _NAN
    if axis == 1:
        if j == 0:
            return f[i, 1] - f[i, 0]
        if j == n - 1:
            return f[i, n - 1] - f[i, n - 2]
        a = f[i, j + 1] - f[i, j]
        b = f[i, j] - f[i, j - 1]
    else:
        if i == 0:
            return f[1, j] - f[0, j]
        if i == n - 1:
            return f[n - 1, j] - f[n - 2, j]
        a = f[i + 1, j] - f[i, j]
        b = f[i, j] - f[i - 1, j]
    c = a + b
    c *= 0.5
    if math.isnan(c):
        return b if math.isnan(a) else a
    return c


@njit(cache=True, error_model="numpy", nogil=True)
def block_gradient_rows(b0, b1, f, xp, yp, sl, ok, su, sv, cnt):
    """Block rows ``b0:b1``: per block of ``f`` x ``f`` px, the sums over its ``ok`` pixels
    of the height gradients along columns and rows (``su``, ``sv``) and their count.

    ``gu = h_x x_u + h_y y_u``, ``gv = h_x x_v + h_y y_v`` with the slopes ``sl`` and the
    part coordinates' grid derivatives (:func:`~defectkit.geometry.footprint_gradients`).
    """
    H, W = ok.shape
    for bi in range(b0, b1):
        for bj in range(su.shape[1]):
            su[bi, bj] = 0.0
            sv[bi, bj] = 0.0
            cnt[bi, bj] = 0.0
        for i in range(bi * f, min((bi + 1) * f, H)):
            for j in range(W):
                if not ok[i, j]:
                    continue
                xu = _d(xp, i, j, 1, W)
                yu = _d(yp, i, j, 1, W)
                xv = _d(xp, i, j, 0, H)
                yv = _d(yp, i, j, 0, H)
                s0, s1 = sl[i, j, 0], sl[i, j, 1]
                bj = j // f
                su[bi, bj] += s0 * xu + s1 * yu
                sv[bi, bj] += s0 * xv + s1 * yv
                cnt[bi, bj] += 1.0


@njit(cache=True, error_model="numpy", nogil=True)
def offset_change_rows(r0, r1, hraw, h0, ok, hprev, hout):
    """Rows ``r0:r1``: ``hout = hraw - h0`` where ``ok`` (NaN elsewhere); returns the
    largest ``|hout - hprev|`` over ``ok`` (NaN-ignoring, as ``nanmax``; -1 if none)."""
    W = ok.shape[1]
    worst = -1.0
    for i in range(r0, r1):
        for j in range(W):
            if ok[i, j]:
                v = hraw[i, j] - h0
                hout[i, j] = v
                d = abs(v - hprev[i, j])
                if d > worst:
                    worst = d
            else:
                hout[i, j] = _NAN
    return worst


@njit(cache=True, error_model="numpy", nogil=True)
def feature_camera_planes(valid, slopes, pos, o, R, refl, mod, want_refl, mask, ok, A, B, C):
    """:func:`feature_camera_planes_rows` over every row (one call, one thread)."""
    feature_camera_planes_rows(0, valid.shape[0], valid, slopes, pos, o, R, refl, mod, want_refl, mask, ok, A, B, C)


@njit(cache=True, error_model="numpy", nogil=True)
def feature_camera_planes_rows(r0, r1, valid, slopes, pos, o, R, refl, mod, want_refl, mask, ok, A, B, C):
    """The camera fields :func:`defectkit.features.feature_maps` resamples onto its grid,
    in one pass over the pixels instead of some twenty whole-field numpy passes.

    ``valid`` (H, W) bool, ``slopes`` (H, W, 2), ``pos`` (H, W, 3) camera-frame points
    taken to the part frame by ``(pos - o) @ R`` (a caller with the part-frame x, y gives
    them with z 0, ``o`` 0 and ``R`` the identity, which gives them back exactly where
    both are finite). All C-contiguous. Writes ``mask`` (valid with finite
    slopes) and ``ok`` (``mask`` with finite part-frame x, y), and, as channels for
    ``cv2.resize`` (up to four per image, resampled in one pass at half the cost of four
    planes, the same values), ``A`` (H, W, 4): ``ok`` as a float weight, then the slopes
    and x where ``ok`` (0 elsewhere); ``B`` (H, W, 4): y likewise, then with
    ``want_refl`` the weight of ``refl`` (``ok`` and finite) and ``refl`` there, and the
    weight of ``mod``'s NaN-ignoring minimum over its last axis (``np.fmin.reduce``);
    ``C`` (H, W): that minimum where its weight is 1. Zeros where unused.

    Rows ``r0:r1`` only: each pixel's values depend on that pixel alone, so row ranges in
    threads (the kernel releases the GIL) write the same values as one call.
    """
    H, W = valid.shape
    K = mod.shape[2]
    # Rows as flat views (constant strides: numba's (H, W, k) indexing reads its strides
    # at run time, which keeps LLVM from vectorizing), invalid pixels selected away.
    sl2, p3 = slopes.reshape(H, 2 * W), pos.reshape(H, 3 * W)
    a4, b4 = A.reshape(H, 4 * W), B.reshape(H, 4 * W)
    mk = mod.reshape(mod.shape[0], mod.shape[1] * K)
    o0, o1, o2 = o[0], o[1], o[2]
    R00, R01, R10, R11, R20, R21 = R[0, 0], R[0, 1], R[1, 0], R[1, 1], R[2, 0], R[2, 1]
    for i in range(r0, r1):
        sr, pr, vr, ar, br = sl2[i], p3[i], valid[i], a4[i], b4[i]
        mr, okr, cr = mask[i], ok[i], C[i]
        # One loop for both callers: a branch in the body would keep it scalar.
        for j in range(W):
            s0, s1 = sr[2 * j], sr[2 * j + 1]
            m = vr[j] & (abs(s0) < math.inf) & (abs(s1) < math.inf)
            qx, qy, qz = pr[3 * j] - o0, pr[3 * j + 1] - o1, pr[3 * j + 2] - o2
            x = qx * R00 + qy * R10 + qz * R20
            y = qx * R01 + qy * R11 + qz * R21
            g = m & (abs(x) < math.inf) & (abs(y) < math.inf)
            mr[j] = m
            okr[j] = g
            ar[4 * j] = 1.0 if g else 0.0
            ar[4 * j + 1] = s0 if g else 0.0
            ar[4 * j + 2] = s1 if g else 0.0
            ar[4 * j + 3] = x if g else 0.0
            br[4 * j] = y if g else 0.0
        if want_refl:
            rr, mmr = refl[i], mk[i]
            for j in range(W):
                g = okr[j]
                r = float(rr[j])
                rg = g & (abs(r) < math.inf)
                br[4 * j + 1] = 1.0 if rg else 0.0
                br[4 * j + 2] = r if rg else 0.0
                mm = _NAN
                for k in range(K):
                    v = float(mmr[K * j + k])
                    mm = v if (mm != mm or v < mm) and v == v else mm
                mg = g & (abs(mm) < math.inf)
                br[4 * j + 3] = 1.0 if mg else 0.0
                cr[j] = mm if mg else 0.0
        else:
            for j in range(W):
                br[4 * j + 1] = br[4 * j + 2] = br[4 * j + 3] = 0.0
                cr[j] = 0.0


@njit(cache=True, error_model="numpy", nogil=True)
def surface_iter_rows(r0, r1, K, sxy, pitch, SR, St, R, o, nh, p_dot_n, h, first, valid_in, xp, yp, sl, ok):
    """:func:`surface_rows` without ``store`` for a camera without lens distortion (sight
    rays formed from ``K``), written so that its pixel loop vectorizes; the same
    arithmetic, value for value (``tests/test_refinement.py`` compares the two bit for
    bit).

    Three things kept ``surface_rows`` scalar (some 35 ns a pixel, 40 ms a pass at 1 MP):
    its (H, W, 2) arrays are indexed with strides numba reads at run time, which LLVM can
    only gather and scatter; its invalid pixels branch out of the loop body; and the
    first pass and the distortion (``rays`` read from memory) branch in the body. Here
    ``sxy`` and ``sl`` are read as rows of 2 W values, so the strides are constants, and every pixel is
    computed, the invalid ones selected away; the prior plane of the first pass is the
    height 0 (``h`` must be 0 on ``valid_in``: ``0 + p . n`` is ``p . n`` exactly), so
    that pass differs from the others by a select, not a branch. ``sxy`` and ``sl`` are
    given as (H, 2 W) views. ``sl`` holds whatever the arithmetic gave where ``ok`` is
    False (nothing reads it there) instead of its former contents.
    """
    H, W = valid_in.shape
    s2, l2 = sxy, sl
    k00, k01, k02, k11, k12 = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    n0, n1, n2 = nh[0], nh[1], nh[2]
    pa, pb = pitch[0], pitch[1]
    o0, o1, o2 = o[0], o[1], o[2]
    R00, R01, R02 = R[0, 0], R[0, 1], R[0, 2]
    R10, R11, R12 = R[1, 0], R[1, 1], R[1, 2]
    R20, R21, R22 = R[2, 0], R[2, 1], R[2, 2]
    later = not first
    for i in range(r0, r1):
        v = float(i)
        ry = (v - k12) / k11
        skew = k02 + k01 * (v - k12) / k11
        hr, sr, vr, lr = h[i], s2[i], valid_in[i], l2[i]
        xr, yr, okr = xp[i], yp[i], ok[i]
        for j in range(W):
            rx = (float(j) - skew) / k00
            dn = rx * n0 + ry * n1 + n2          # rz = 1
            lam = (hr[j] + p_dot_n) / dn
            lam = lam if (lam > 0) | later else _NAN
            px, py, pz, nx, ny, nz, ax, ay, az = _mirror_normal(rx * lam, ry * lam, 1.0 * lam,
                                                                sr[2 * j] * pa, sr[2 * j + 1] * pb, SR, St, R)
            qx, qy, qz = px - o0, py - o1, pz - o2
            iz = -1.0 / az
            s0 = ax * iz
            s1 = ay * iz
            # Finite slopes imply a finite surface point (an infinite or NaN one makes the
            # normal NaN), so the first pass's test of the point is this one too.
            good = vr[j] & (abs(s0) < math.inf) & (abs(s1) < math.inf)
            okr[j] = good
            xr[j] = qx * R00 + qy * R10 + qz * R20 if good else _NAN
            yr[j] = qx * R01 + qy * R11 + qz * R21 if good else _NAN
            lr[2 * j] = s0
            lr[2 * j + 1] = s1


@njit(cache=True, error_model="numpy", nogil=True)
def surface_store_rows(r0, r1, K, sxy, pitch, SR, St, R, o, nh, p_dot_n, h, valid_in,
                       normal_out, pos_out, slopes_out, height_out):
    """:func:`surface_rows` with ``store`` for a camera without lens distortion, in the
    vectorizing form of :func:`surface_iter_rows`: the same values (bit for bit), NaN
    off ``valid_in``. ``sxy`` and ``slopes_out`` are (H, 2 W) views, ``normal_out`` and
    ``pos_out`` (H, 3 W).
    """
    H, W = valid_in.shape
    k00, k01, k02, k11, k12 = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    n0, n1, n2 = nh[0], nh[1], nh[2]
    pa, pb = pitch[0], pitch[1]
    o0, o1, o2 = o[0], o[1], o[2]
    R00, R01, R02 = R[0, 0], R[0, 1], R[0, 2]
    R10, R11, R12 = R[1, 0], R[1, 1], R[1, 2]
    R20, R21, R22 = R[2, 0], R[2, 1], R[2, 2]
    for i in range(r0, r1):
        v = float(i)
        ry = (v - k12) / k11
        skew = k02 + k01 * (v - k12) / k11
        hr, sr, vr = h[i], sxy[i], valid_in[i]
        nr, pr, lr, zr = normal_out[i], pos_out[i], slopes_out[i], height_out[i]
        for j in range(W):
            rx = (float(j) - skew) / k00
            dn = rx * n0 + ry * n1 + n2          # rz = 1
            lam = (hr[j] + p_dot_n) / dn
            px, py, pz, nx, ny, nz, ax, ay, az = _mirror_normal(rx * lam, ry * lam, 1.0 * lam,
                                                                sr[2 * j] * pa, sr[2 * j + 1] * pb, SR, St, R)
            qx, qy, qz = px - o0, py - o1, pz - o2
            iz = -1.0 / az
            g = vr[j]
            nr[3 * j] = nx if g else _NAN
            nr[3 * j + 1] = ny if g else _NAN
            nr[3 * j + 2] = nz if g else _NAN
            pr[3 * j] = px if g else _NAN
            pr[3 * j + 1] = py if g else _NAN
            pr[3 * j + 2] = pz if g else _NAN
            lr[2 * j] = ax * iz if g else _NAN
            lr[2 * j + 1] = ay * iz if g else _NAN
            zr[j] = qx * R02 + qy * R12 + qz * R22 if g else _NAN


@njit(cache=True, error_model="numpy", nogil=True)
def _central(a, b):
    """``_d``'s interior rule on the forward (``a``) and backward (``b``) differences."""
    c = a + b
    c *= 0.5
    return c if c == c else (b if a != a else a)


@njit(cache=True, error_model="numpy", nogil=True)
def _row_derivatives(f, i, H, W, du, dv):
    """``_d`` along columns (``du``) and rows (``dv``) of row ``i`` of ``f``, each in its
    own loop without branches (the border rules outside them)."""
    r = f[i]
    if W < 2:
        du[:] = _NAN
    else:
        du[0] = r[1] - r[0]
        du[W - 1] = r[W - 1] - r[W - 2]
        for j in range(1, W - 1):
            du[j] = _central(r[j + 1] - r[j], r[j] - r[j - 1])
    if H < 2:
        dv[:] = _NAN
    elif i == 0:
        n = f[1]
        for j in range(W):
            dv[j] = n[j] - r[j]
    elif i == H - 1:
        p = f[H - 2]
        for j in range(W):
            dv[j] = r[j] - p[j]
    else:
        n, p = f[i + 1], f[i - 1]
        for j in range(W):
            dv[j] = _central(n[j] - r[j], r[j] - p[j])


@njit(cache=True, error_model="numpy", nogil=True)
def block_gradient_rows_vec(b0, b1, f, xp, yp, sl2, ok, su, sv, cnt):
    """:func:`block_gradient_rows` in loops that vectorize: per pixel row the grid
    derivatives of ``xp`` and ``yp`` and the gradients ``gu``, ``gv`` in row buffers, then
    the block sums over the ``ok`` pixels in the same order as there (the same values,
    bit for bit; ``tests/test_refinement.py``). ``sl2`` is the slopes' (H, 2 W) view."""
    H, W = ok.shape
    xu, xv, yu, yv = np.empty(W), np.empty(W), np.empty(W), np.empty(W)
    gu, gv = np.empty(W), np.empty(W)
    for bi in range(b0, b1):
        for bj in range(su.shape[1]):
            su[bi, bj] = 0.0
            sv[bi, bj] = 0.0
            cnt[bi, bj] = 0.0
        for i in range(bi * f, min((bi + 1) * f, H)):
            _row_derivatives(xp, i, H, W, xu, xv)
            _row_derivatives(yp, i, H, W, yu, yv)
            s = sl2[i]
            for j in range(W):
                s0, s1 = s[2 * j], s[2 * j + 1]
                gu[j] = s0 * xu[j] + s1 * yu[j]
                gv[j] = s0 * xv[j] + s1 * yv[j]
            okr = ok[i]
            for j in range(W):
                if okr[j]:
                    bj = j // f
                    su[bi, bj] += gu[j]
                    sv[bi, bj] += gv[j]
                    cnt[bi, bj] += 1.0


@njit(cache=True, error_model="numpy", nogil=True)
def part_xy_points(points, o, R, out):
    """Part-frame x, y of camera-frame points, ``out[..., 0:2]`` of ``(points - o) @ R``
    for an (h, w, 3) window of points (any strides: a slice of the frame) into ``out``
    (h, w, 2): ``measure._part_xy``'s sums of products, term for term in its order, so
    the values are its numpy passes' bit for bit (``tests/test_speed_equivalence.py``),
    in one read of the window instead of five whole-window passes and a copy."""
    h, w = points.shape[0], points.shape[1]
    o0, o1, o2 = o[0], o[1], o[2]
    R00, R01, R10, R11, R20, R21 = R[0, 0], R[0, 1], R[1, 0], R[1, 1], R[2, 0], R[2, 1]
    for i in range(h):
        for j in range(w):
            q0 = points[i, j, 0] - o0
            q1 = points[i, j, 1] - o1
            q2 = points[i, j, 2] - o2
            out[i, j, 0] = q0 * R00 + q1 * R10 + q2 * R20
            out[i, j, 1] = q0 * R01 + q1 * R11 + q2 * R21


@njit(cache=True, error_model="numpy", nogil=True, inline="always")
def _grid_diff(f, i, j, H, W, axis):
    """``_grid._diff2(f, axis)`` at pixel (i, j), value for value: the central difference
    ``0.5 * (a + b)`` of the forward differences on either side, the one that is not NaN
    where it is NaN (``a`` unless ``a`` is NaN), one-sided at the edges, NaN under 2 px."""
    n = W if axis == 1 else H
    k = j if axis == 1 else i
    if n < 2:
        return _NAN
    if k == 0:
        return (f[i, 1] - f[i, 0]) if axis == 1 else (f[1, j] - f[0, j])
    if k == n - 1:
        return (f[i, W - 1] - f[i, W - 2]) if axis == 1 else (f[H - 1, j] - f[H - 2, j])
    if axis == 1:
        a = f[i, j + 1] - f[i, j]
        b = f[i, j] - f[i, j - 1]
    else:
        a = f[i + 1, j] - f[i, j]
        b = f[i, j] - f[i - 1, j]
    c = (a + b) * 0.5
    if c != c:
        c = b if a != a else a
    return c


@njit(cache=True, error_model="numpy", nogil=True)
def masked_xy_planes(xy, mask, x, y):
    """``x``, ``y`` (H, W): ``np.where(mask, xy[..., k], nan)`` for k = 0, 1."""
    H, W = mask.shape
    for i in range(H):
        for j in range(W):
            if mask[i, j]:
                x[i, j] = xy[i, j, 0]
                y[i, j] = xy[i, j, 1]
            else:
                x[i, j] = _NAN
                y[i, j] = _NAN


@njit(cache=True, error_model="numpy", nogil=True)
def footprint_gradient_planes(slopes, x, y, gu, gv):
    """``geometry.footprint_gradients``' ``dh/du = h_x x_u + h_y y_u`` and ``dh/dv`` from
    the masked part-frame planes ``x``, ``y`` (:func:`masked_xy_planes`) and ``slopes``
    (H, W, 2), the grid derivatives as ``_grid._diff2``'s: its numpy passes' values bit
    for bit (``tests/test_speed_equivalence.py``)."""
    H, W = x.shape
    for i in range(H):
        for j in range(W):
            xu = _grid_diff(x, i, j, H, W, 1)
            xv = _grid_diff(x, i, j, H, W, 0)
            yu = _grid_diff(y, i, j, H, W, 1)
            yv = _grid_diff(y, i, j, H, W, 0)
            s0, s1 = slopes[i, j, 0], slopes[i, j, 1]
            gu[i, j] = s0 * xu + s1 * yu
            gv[i, j] = s0 * xv + s1 * yv


@njit(cache=True, error_model="numpy", nogil=True)
def pixel_area_planes(x, y, out):
    """``_grid.pixel_area_mm2(_grid.jacobian_planes(...))`` from the masked part-frame
    planes ``x``, ``y``: ``1 / |i00 i11 - i01 i10|`` of the inverse Jacobian
    ``(yv, -xv, -yu, xu) / det``, ``det = xu yv - xv yu``, term for term in the numpy
    passes' order (bit for bit, ``tests/test_speed_equivalence.py``)."""
    H, W = x.shape
    for i in range(H):
        for j in range(W):
            xu = _grid_diff(x, i, j, H, W, 1)
            xv = _grid_diff(x, i, j, H, W, 0)
            yu = _grid_diff(y, i, j, H, W, 1)
            yv = _grid_diff(y, i, j, H, W, 0)
            det = xu * yv - xv * yu
            i00 = yv / det
            i01 = -xv / det
            i10 = -yu / det
            i11 = xu / det
            out[i, j] = 1.0 / abs(i00 * i11 - i01 * i10)
