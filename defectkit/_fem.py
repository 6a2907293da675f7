"""Galerkin finite elements for ``Laplace f = div q`` with natural boundary (seed eq. 13-18).

P1 triangles on the masked pixel grid (scikit-fem): the weak form ``∫ grad f . grad v =
∫ q . grad v`` for all test functions ``v`` is the Euler-Lagrange equation of eq. 13 and
satisfies the Neumann condition of eq. 18 without imposing it. The Galerkin projection
smooths implicitly, which the seed credits with its robustness to disturbed normal fields.
Adaptive refinement splits the triangles where the local misfit ``||grad f_h - q||`` is
largest, with ``q`` interpolated bilinearly between pixel centres.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve

from ._grid import bilinear

# scikit-fem is optional (the "reconstruct" extra): imported where an element is built.

__all__ = ["solve_fem", "mesh_from_mask"]


def mesh_from_mask(mask, spacing):
    """Triangles over the masked pixel centres: two per full 2x2 block, one per block of three.

    Returns vertex coordinates ``(2, N)`` (x along columns, y along rows, in spacing units),
    triangles ``(3, T)`` and the pixel index of every vertex ``(N,)``.
    """
    H, W = mask.shape
    dx, dy = spacing
    idx = -np.ones((H, W), dtype=np.int64)
    ii, jj = np.nonzero(mask)
    idx[ii, jj] = np.arange(ii.size)
    a = idx[:-1, :-1]
    b = idx[:-1, 1:]
    c = idx[1:, :-1]
    d = idx[1:, 1:]
    tris = []
    full = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    tris.append(np.stack([a[full], b[full], d[full]]))
    tris.append(np.stack([a[full], d[full], c[full]]))
    # Blocks with exactly three pixels: one triangle keeps the mask's boundary pixels.
    three = ((a >= 0).astype(int) + (b >= 0) + (c >= 0) + (d >= 0)) == 3
    for missing, tri in (((a < 0), (b, d, c)), ((b < 0), (a, d, c)), ((c < 0), (a, b, d)), ((d < 0), (a, b, c))):
        sel = three & missing
        tris.append(np.stack([t[sel] for t in tri]))
    t = np.concatenate(tris, axis=1)
    p = np.stack([jj * dx, ii * dy]).astype(np.float64)
    return p, t, np.stack([ii, jj], axis=1)


def solve_pinned(A, b, labels):
    """Solve a singular Neumann system: one node of each connected piece is pinned, then
    each piece is shifted to zero mean (the constant is the prior's business)."""
    n = A.shape[0]
    _, first = np.unique(labels, return_index=True)
    keep = np.ones(n, dtype=bool)
    keep[first] = False
    z = np.zeros(n)
    if keep.any():
        A = A.tocsr()
        z[keep] = spsolve(A[keep][:, keep].tocsc(), b[keep])
    for c in np.unique(labels):
        sel = labels == c
        z[sel] -= z[sel].mean()
    return z


def poisson_system(basis, field):
    """Galerkin matrices of ``Laplace f = div q`` with natural boundary, any dimension.

    ``A_ij = ∫ grad phi_i . grad phi_j`` and ``b_i = ∫ q . grad phi_i``, with ``q`` given by
    its nodal values ``field`` (one array per component).
    """
    from skfem import BilinearForm, LinearForm
    from skfem.helpers import dot, grad

    @BilinearForm
    def laplace(u, v, _):
        return dot(grad(u), grad(v))

    @LinearForm
    def source(v, w):
        return sum(w[f"q{i}"] * grad(v)[i] for i in range(len(field)))

    A = laplace.assemble(basis)
    b = source.assemble(basis, **{f"q{i}": basis.interpolate(c) for i, c in enumerate(field)})
    return A, b


def _solve_on(mesh, gxv, gyv):
    from skfem import Basis, ElementTriP1

    basis = Basis(mesh, ElementTriP1())
    A, b = poisson_system(basis, (gxv, gyv))
    return basis, solve_pinned(A, b, connected_components(A, directed=False)[1])


def solve_fem(gx, gy, mask, spacing, *, refine: int = 0, fraction: float = 0.1):
    """Heights at the pixel centres from the P1 Galerkin solve, optionally refined.

    Parameters
    ----------
    gx, gy : (H, W) arrays
        Slopes, zero outside ``mask``.
    mask : (H, W) bool array
    spacing : (dx, dy)
    refine : int
        Rounds of adaptive refinement: each splits the ``fraction`` of triangles with the
        largest misfit ``||grad f_h - q||_{L2(T)}``.
    """
    from skfem import MeshTri

    p, t, pix = mesh_from_mask(mask, spacing)
    H, W = mask.shape
    out = np.full((H, W), np.nan)
    if t.shape[1] == 0:
        return out
    used = np.unique(t)
    # Drop vertices no triangle uses (isolated pixels); they get the LSQ value below.
    remap = -np.ones(p.shape[1], dtype=np.int64)
    remap[used] = np.arange(used.size)
    mesh = MeshTri(np.ascontiguousarray(p[:, used]), np.ascontiguousarray(remap[t]))
    n_orig = used.size
    for _ in range(refine + 1):
        u, v = mesh.p[0] / spacing[0], mesh.p[1] / spacing[1]
        gxv = bilinear(gx, u, v, outside="clamp")
        gyv = bilinear(gy, u, v, outside="clamp")
        basis, z = _solve_on(mesh, gxv, gyv)
        if _ == refine:
            break
        eta = _element_misfit(basis, z, gxv, gyv)
        k = max(1, int(fraction * eta.size))
        marked = np.argsort(eta)[-k:]
        mesh = mesh.refined(marked)
    ii, jj = pix[used, 0], pix[used, 1]
    out[ii, jj] = z[:n_orig]
    return out


def _element_misfit(basis, z, gxv, gyv):
    """Per triangle, ``||grad f_h - q||`` in L2 (the refinement indicator)."""
    from skfem import Functional
    from skfem.helpers import grad

    @Functional
    def misfit(w):
        gu = grad(w["z"])
        return (gu[0] - w["gx"]) ** 2 + (gu[1] - w["gy"]) ** 2

    return np.sqrt(misfit.elemental(basis, z=basis.interpolate(z), gx=basis.interpolate(gxv),
                                    gy=basis.interpolate(gyv)))
