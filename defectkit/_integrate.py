"""Heights from slopes and normals: the quantitative reconstruction (seed eq. 5-18).

``integrate(gx, gy)`` solves the linear deflectometric problem ``grad f = q`` (eq. 7) in the
least-squares sense, i.e. the Poisson equation ``Laplace f = div q`` with the natural
Neumann boundary ``<grad f, sigma> = <q, sigma>`` (eq. 17-18), on a rectangle or any mask:

- ``"fc"``: Frankot-Chellappa, projection onto integrable Fourier modes (periodic: pays for
  it at the border);
- ``"dct"``: the discrete Poisson problem with Neumann boundary solved exactly by DCT-II
  (a full rectangle); on a mask with holes, conjugate gradients on the masked problem with
  the DCT solve as preconditioner;
- ``"lsq"``: sparse least squares on an arbitrary mask (pyamg, or a direct solver), with
  optional robust (Cauchy IRLS) weights against outliers;
- ``"fem"``: Galerkin P1 finite elements on the masked domain (scikit-fem) with residual
  driven adaptive refinement.

Discretisation: heights at pixel centres, one equation per pair of neighbouring valid
pixels, ``f[j+1] - f[j] = dx (gx[j] + gx[j+1]) / 2`` (trapezoid), so quadratics are
reproduced exactly and smooth surfaces to second order.

This is the low layer that both ``defectkit.geometry`` (the normal refinement) and
``defectkit.reconstruct`` (the public face, with :func:`defectkit.reconstruct.from_capture`)
import, so the chain stays one-way: nothing here imports geometry or decoding.
"""

from __future__ import annotations

import functools

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.fft import dctn, idctn


from ._errors import InputError
from ._fem import solve_fem, solve_pinned
from ._validation import as_float_image, check_same_shape, combine_mask

try:  # optional: classical AMG for the sparse least-squares solve; a direct solve otherwise
    import pyamg
except ImportError:  # pragma: no cover - exercised by the inline-install CI stage
    pyamg = None

__all__ = ["integrate", "integrate_normals", "METHODS"]

METHODS = ("dct", "fc", "lsq", "fem")


# ----------------------------------------------------------------------------- operators

def _edges(mask):
    """Horizontal and vertical edges between valid neighbours (boolean maps)."""
    ex = mask[:, :-1] & mask[:, 1:]
    ey = mask[:-1, :] & mask[1:, :]
    return ex, ey


def _edge_targets(gx, gy, spacing):
    dx, dy = spacing
    bx = gx[:, :-1] + gx[:, 1:]
    bx *= 0.5 * dx
    by = gy[:-1, :] + gy[1:, :]
    by *= 0.5 * dy
    return bx, by


def _divergence(bx, by, ex, ey, shape):
    """``D^T b`` of the edge system (zero on edges that are not in the mask)."""
    bx = np.where(ex, bx, 0.0)
    by = np.where(ey, by, 0.0)
    rhs = np.zeros(shape)
    rhs[:, 1:] += bx
    rhs[:, :-1] -= bx
    rhs[1:, :] += by
    rhs[:-1, :] -= by
    return rhs


def _laplacian_apply(z, ex, ey, wx=None, wy=None):
    """``D^T W D z`` for the masked grid graph."""
    dxz = z[:, 1:] - z[:, :-1]
    dyz = z[1:, :] - z[:-1, :]
    return _divergence(dxz if wx is None else wx * dxz, dyz if wy is None else wy * dyz, ex, ey, z.shape)


@functools.lru_cache(maxsize=8)
def _dct_eigenvalues(H: int, W: int) -> np.ndarray:
    """Inverse eigenvalues of the Neumann grid Laplacian in the DCT-II basis (0 for the mean)."""
    lam_y = 2.0 - 2.0 * np.cos(np.pi * np.arange(H) / H)
    lam_x = 2.0 - 2.0 * np.cos(np.pi * np.arange(W) / W)
    denom = lam_y[:, None] + lam_x[None, :]
    denom[0, 0] = 1.0
    inv = 1.0 / denom
    inv[0, 0] = 0.0
    inv.flags.writeable = False
    return inv


def _dct_poisson(rhs):
    """Solve the Neumann grid Laplacian ``L z = rhs`` exactly (DCT-II), zero mean."""
    c = dctn(rhs, type=2, norm="ortho", workers=-1, overwrite_x=True)
    c *= _dct_eigenvalues(*rhs.shape)
    return idctn(c, type=2, norm="ortho", workers=-1, overwrite_x=True)


# ----------------------------------------------------------------------------- solvers

def _solve_fc(gx, gy, spacing):
    """Frankot-Chellappa: least-squares projection onto integrable periodic surfaces."""
    H, W = gx.shape
    dx, dy = spacing
    wx = np.fft.fftfreq(W, d=dx) * 2 * np.pi
    wy = np.fft.fftfreq(H, d=dy) * 2 * np.pi
    WX, WY = np.meshgrid(wx, wy)
    GX = np.fft.fft2(gx)
    GY = np.fft.fft2(gy)
    den = WX ** 2 + WY ** 2
    den[0, 0] = 1.0
    Z = (-1j * WX * GX - 1j * WY * GY) / den
    Z[0, 0] = 0.0
    return np.real(np.fft.ifft2(Z))


def _solve_dct(gx, gy, mask, spacing, tol=1e-10, maxiter=500):
    bx, by = _edge_targets(gx, gy, spacing)
    ex, ey = _edges(mask)
    if mask.all():
        # D^T b on the full grid, written in place: at 1 MP each extra temporary costs
        # about as much as the DCT itself.
        rhs = np.zeros(mask.shape)
        rhs[:, 1:] = bx
        rhs[:, :-1] -= bx
        rhs[1:, :] += by
        rhs[:-1, :] -= by
        return _dct_poisson(rhs), 0
    rhs = _divergence(bx, by, ex, ey, mask.shape)
    # Masked problem, L_mask z = D^T b, by preconditioned CG: the full-grid DCT solve is
    # a spectrally close preconditioner where holes are small. Pixels outside the mask are
    # decoupled (identity rows) so the operator stays symmetric positive semi-definite.
    H, W = mask.shape
    outside = ~mask

    def matvec(v):
        z = v.reshape(H, W)
        out = _laplacian_apply(z, ex, ey)
        out[outside] = z[outside]
        return out.ravel()

    def prec(v):
        r = v.reshape(H, W).copy()
        r -= r[mask].mean() if mask.any() else 0.0
        z = _dct_poisson(np.where(mask, r, 0.0))
        z[outside] = r[outside]
        return z.ravel()

    z, info = _pcg(matvec, prec, rhs.ravel(), tol, maxiter)
    return z.reshape(H, W), info


def _dot(a, b) -> float:
    # einsum's own loop, not BLAS: a threaded BLAS dot of a 16k-vector (a coarse
    # refinement grid) costs milliseconds of thread wake-ups on a busy two-core station,
    # more than the DCT preconditioner.
    return float(np.einsum("i,i->", a, b))


def _pcg(matvec, psolve, b, rtol, maxiter):
    """Preconditioned conjugate gradients from zero, stopping at ``|r| < rtol |b|``:
    ``scipy.sparse.linalg.cg``'s iteration step for step (its ``info``: 0 converged, else
    ``maxiter``), with :func:`_dot` for the inner products."""
    atol = rtol * np.sqrt(_dot(b, b))
    x = np.zeros_like(b)
    if atol == 0:
        return x, 0
    r = b.copy()
    rho_prev, p = None, None
    for _ in range(maxiter):
        if np.sqrt(_dot(r, r)) < atol:
            return x, 0
        z = psolve(r)
        rho = _dot(r, z)
        if p is None:
            p = z.copy()
        else:
            p *= rho / rho_prev
            p += z
        q = matvec(p)
        alpha = rho / _dot(p, q)
        x += alpha * p
        r -= alpha * q
        rho_prev = rho
    return x, maxiter


class _EdgeSystem:
    """The masked grid Laplacian ``D^T W D`` with a fixed sparsity pattern.

    Built once; new edge weights only refill its values.
    """

    def __init__(self, mask, ex, ey):
        H, W = mask.shape
        idx = -np.ones((H, W), dtype=np.int64)
        self.n = int(mask.sum())
        idx[mask] = np.arange(self.n)
        ia = np.concatenate([idx[:, :-1][ex], idx[:-1, :][ey]])
        ib = np.concatenate([idx[:, 1:][ex], idx[1:, :][ey]])
        self.ex, self.ey = ex, ey
        rows = np.concatenate([ia, ib, ia, ib])
        cols = np.concatenate([ia, ib, ib, ia])
        m = len(ia)
        # CSR with duplicates summed; remember where each edge's four entries land.
        coo = sp.coo_matrix((np.arange(1, 4 * m + 1, dtype=np.float64), (rows, cols)), shape=(self.n, self.n))
        self._pattern = coo.tocsr()
        self._pattern.sum_duplicates()
        order = np.lexsort((cols, rows))
        key = rows[order] * self.n + cols[order]
        uniq, inverse = np.unique(key, return_inverse=True)
        self._slot = np.empty(4 * m, dtype=np.int64)
        self._slot[order] = inverse
        self._m = m

    def matrix(self, wx=None, wy=None):
        w = np.ones(self._m) if wx is None else np.concatenate([wx[self.ex], wy[self.ey]])
        vals = np.concatenate([w, w, -w, -w])
        data = np.bincount(self._slot, weights=vals, minlength=self._pattern.nnz)
        A = sp.csr_matrix((data, self._pattern.indices, self._pattern.indptr), shape=(self.n, self.n))
        return A

    def solve(self, A, b, labels, x0=None, tol=1e-10):
        """Solve ``A z = b`` on each connected piece (``labels``), up to its constant."""
        if pyamg is None:
            # Without multigrid: a direct solve with one node pinned per piece.
            return solve_pinned(A, b, labels)
        # Classical (Ruge-Stuben) AMG: ~15 CG iterations at 1 MP where smoothed
        # aggregation stalls; the tiny shift only makes the singular Laplacian definite.
        # Re-weighted systems get their own hierarchy: one built for uniform weights
        # preconditions a system with cut edges poorly.
        ml = pyamg.ruge_stuben_solver(A + sp.identity(self.n) * 1e-12 * A.diagonal().mean(), max_coarse=50)
        return ml.solve(b, x0=x0, tol=tol, accel="cg", maxiter=200)


def _components(mask):
    lab, n = ndimage.label(mask)
    return lab, n


def _zero_mean_per_component(z, lab):
    for c in np.unique(lab):
        sel = lab == c
        z[sel] -= z[sel].mean()
    return z


def _solve_lsq(gx, gy, mask, spacing, robust=False, robust_iter=6):
    bx, by = _edge_targets(gx, gy, spacing)
    ex, ey = _edges(mask)
    labels, _ = _components(mask)
    lab = labels[mask]
    system = _EdgeSystem(mask, ex, ey)
    wx = wy = None
    z = np.full(mask.shape, np.nan)
    zv = None
    for it in range(robust_iter if robust else 1):
        rhs = _divergence(bx if wx is None else wx * bx, by if wy is None else wy * by, ex, ey, mask.shape)[mask]
        # Later IRLS rounds start from the last heights; they need less precision.
        zv = system.solve(system.matrix(wx, wy), rhs, lab, x0=zv, tol=1e-10 if (it == 0 or not robust) else 1e-4)
        zv = _zero_mean_per_component(zv, lab)
        z = np.full(mask.shape, np.nan)
        z[mask] = zv
        if robust:
            # Cauchy weights on edge residuals, scale from their MAD: an outlier slope or a
            # depth jump only loosens the edges next to it.
            rx = (z[:, 1:] - z[:, :-1]) - bx
            ry = (z[1:, :] - z[:-1, :]) - by
            res = np.concatenate([rx[ex], ry[ey]])
            typical = np.median(np.abs(np.concatenate([bx[ex], by[ey]]))) + 1e-300
            # The scale never falls below 1e-6 of the typical edge: exact data would
            # otherwise get random, vanishing weights that cut the grid apart.
            sc = max(1.4826 * float(np.median(np.abs(res))), 1e-6 * typical)
            c = 2.385 * sc
            nwx = np.maximum(1.0 / (1.0 + (np.nan_to_num(rx) / c) ** 2), 1e-6)
            nwy = np.maximum(1.0 / (1.0 + (np.nan_to_num(ry) / c) ** 2), 1e-6)
            if wx is not None:
                change = max(np.max(np.abs(nwx - wx)[ex], initial=0), np.max(np.abs(nwy - wy)[ey], initial=0))
                wx, wy = nwx, nwy
                if change < 1e-3:
                    break
            else:
                wx, wy = nwx, nwy
    return z


# ----------------------------------------------------------------------------- public

def _residual_map(z, gx, gy, mask, spacing):
    """Per pixel, RMS of the slope residuals on its edges (dimensionless)."""
    bx, by = _edge_targets(gx, gy, spacing)
    ex, ey = _edges(mask)
    dx, dy = spacing
    rx = np.where(ex, ((z[:, 1:] - z[:, :-1]) - bx) / dx, 0.0)
    ry = np.where(ey, ((z[1:, :] - z[:-1, :]) - by) / dy, 0.0)
    acc = np.zeros(mask.shape)
    cnt = np.zeros(mask.shape)
    for r, e, sl_a, sl_b in ((rx, ex, np.s_[:, :-1], np.s_[:, 1:]), (ry, ey, np.s_[:-1, :], np.s_[1:, :])):
        acc[sl_a] += r * r
        acc[sl_b] += r * r
        cnt[sl_a] += e
        cnt[sl_b] += e
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.sqrt(acc / cnt)
    out[~mask] = np.nan
    out[mask & (cnt == 0)] = 0.0
    return out


def integrate(gx, gy, mask=None, *, method: str = "dct", spacing=(1.0, 1.0), return_residual: bool = False,
              robust: bool = False, fem_refine: int = 0):
    """Integrate a gradient field into heights (seed eq. 7, 17-18).

    Parameters
    ----------
    gx, gy : (H, W) arrays
        ``gx = dz/dx`` along columns, ``gy = dz/dy`` along rows (NaN where invalid).
    mask : (H, W) bool array, optional
        Pixels to integrate; defaults to where both slopes are finite (always combined with
        it).
    method : {'dct', 'fc', 'lsq', 'fem'}
        Solver, see the module docstring. ``fc`` works on the full rectangle (invalid
        slopes count as zero) and returns heights only on the mask.
    spacing : (dx, dy)
        Grid spacing along columns and rows (mm, or 1 for pixel units).
    return_residual : bool
        Also return the integrability residual map (RMS slope misfit per pixel).
    robust : bool
        Cauchy-weighted IRLS against outliers (``lsq`` only).
    fem_refine : int
        Adaptive refinement rounds of the ``fem`` solve.

    Returns
    -------
    height : (H, W) float64 array
        Heights in the units of ``spacing`` times slope; zero mean over each connected
        part of the mask (the constant is the prior's, see ``defectkit.reconstruct.from_capture``); NaN
        outside the mask.
    residual : (H, W) float64 array
        With ``return_residual``.
    """
    gx = as_float_image(gx, name="gx")
    gy = as_float_image(gy, name="gy")
    check_same_shape((gx, "gx"), (gy, "gy"))
    if method not in METHODS:
        raise InputError("method", "", f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if robust and method != "lsq":
        raise InputError("robust", "", "robust weighting is implemented for method='lsq'")
    m = combine_mask(gx, mask, data_name="gx") & np.isfinite(gy)
    if not m.any():
        raise InputError("mask", "", "empty: no pixel with finite slopes to integrate")
    dx, dy = (float(spacing[0]), float(spacing[1]))
    if not (dx > 0 and dy > 0 and np.isfinite(dx) and np.isfinite(dy)):
        raise InputError("spacing", "", f"must be positive and finite, got {spacing}")
    sp = (dx, dy)
    full = bool(m.all())
    gx0 = gx if full else np.where(m, gx, 0.0)
    gy0 = gy if full else np.where(m, gy, 0.0)
    if method == "fc":
        z = _solve_fc(gx0, gy0, sp)
    elif method == "dct":
        z, info = _solve_dct(gx0, gy0, m, sp)
        if info != 0:
            # CG did not converge (a mask far from its bounding rectangle): exact sparse LSQ.
            z = _solve_lsq(gx0, gy0, m, sp)
    elif method == "lsq":
        z = _solve_lsq(gx0, gy0, m, sp, robust=robust)
    else:
        try:
            import skfem  # noqa: F401  (optional: the "reconstruct" extra)
        except ImportError:
            raise InputError("method", "", "'fem' needs scikit-fem: pip install 'defectkit[reconstruct]'") from None
        z = solve_fem(gx0, gy0, m, sp, refine=fem_refine)
        gap = m & ~np.isfinite(z)
        if gap.any():
            # Pixels in no triangle (isolated, or thin one-pixel lines): the least-squares
            # heights, shifted to agree with the FEM solution on the rest of their piece.
            zl = _solve_lsq(gx0, gy0, m, sp)
            labels, n = _components(m)
            for c in range(1, n + 1):
                sel = labels == c
                both = sel & np.isfinite(z)
                shift = float(np.mean(z[both] - zl[both])) if both.any() else 0.0
                z[sel & gap] = zl[sel & gap] + shift
    if full:
        z -= z.mean()
    else:
        z = np.where(m, z, np.nan)
        labels, n = _components(m)
        for c in range(1, n + 1):
            sel = labels == c
            z[sel] -= z[sel].mean()
    if return_residual:
        return z, _residual_map(np.where(m, z, 0.0), gx0, gy0, m, sp)
    return z


def integrate_normals(normals, mask=None, *, K=None, method: str = "lsq", robust: bool = True,
                      return_residual: bool = False):
    """Depth along the optical axis from a camera-frame normal map.

    Parameters
    ----------
    normals : (H, W, 3) array
        Unit normals, camera frame (OpenCV: x right, y down, z forward), pointing toward
        the camera (negative z component).
    mask : (H, W) bool array, optional
        Defaults to the finite normals with ``n_z < 0``.
    K : (3, 3) array, optional
        Intrinsics. Given: perspective integration of log-depth, ``d log z / du =
        -n_x / (f_x n . q)`` with ``q = ((u-c_x)/f_x, (v-c_y)/f_y, 1)``, and the depth is
        returned up to a scale. Without: orthographic, ``dz/du = -n_x / n_z`` in pixel units,
        up to an offset.
    method : {'lsq', 'dct', 'fc', 'fem'}
        Integrator; ``lsq`` (the default) handles the object masks of camera normal maps
        exactly and fast.
    robust : bool
        Cauchy-weighted IRLS (``lsq``; the default, recommended for camera normal maps):
        edges across depth discontinuities, whose slopes do not explain the jump, lose
        their weight instead of bending both sides. Six re-weightings.

    Returns
    -------
    (H, W) float64 array
        Depth; perspective: ``exp(log z)`` with zero-mean log-depth per connected region,
        to be scaled (the prior or a known point fixes it); NaN outside the mask.
    """
    n = as_float_image(normals, name="normals", ndim=3)
    if n.shape[-1] != 3:
        raise InputError("normals", "shape", f"expected (H, W, 3), got {n.shape}")
    H, W = n.shape[:2]
    m = combine_mask(n, mask, data_name="normals") & (n[..., 2] < 0)
    if K is None:
        with np.errstate(divide="ignore", invalid="ignore"):
            gu = -n[..., 0] / n[..., 2]
            gv = -n[..., 1] / n[..., 2]
        return integrate(gu, gv, m, method=method, robust=robust, return_residual=return_residual)
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise InputError("K", "", "must be a finite 3 x 3 matrix")
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    qx = (u - K[0, 2]) / K[0, 0]
    qy = (v - K[1, 2]) / K[1, 1]
    nq = n[..., 0] * qx + n[..., 1] * qy + n[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        gu = -n[..., 0] / (K[0, 0] * nq)
        gv = -n[..., 1] / (K[1, 1] * nq)
    m = m & np.isfinite(gu) & np.isfinite(gv) & (nq < 0)
    res = integrate(gu, gv, m, method=method, robust=robust, return_residual=return_residual)
    logz = res[0] if return_residual else res
    depth = np.exp(logz)
    return (depth, res[1]) if return_residual else depth
