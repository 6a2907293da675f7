"""The implicit formulation of seed §4.6: one potential for the whole solution family.

A deflectometric measurement defines the normal field ``n_m(x)`` in a volume (eq. 2);
every surface of the one-parameter solution family is a level set of a potential ``phi``
with ``grad phi ≈ n_m`` (eq. 10-13). Its minimiser solves ``Laplace phi = div n_m`` with the
natural boundary condition ``<grad phi, sigma> = <n_m, sigma>`` (eq. 17-18), here by
trilinear hexahedral finite elements (scikit-fem) on a coarse box around the part. The prior
picks the level: the surface is ``phi = phi(P)``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.interpolate import RegularGridInterpolator
from scipy.sparse.csgraph import connected_components

from ._errors import InputError
from ._fem import poisson_system, solve_pinned
from ._grid import bilinear
from .geometry import measured_normals, part_frame

__all__ = ["ImplicitSurface", "implicit_surface"]


@dataclasses.dataclass(frozen=True)
class ImplicitSurface:
    """The potential on a part-frame grid and the surface chosen by the prior.

    Attributes
    ----------
    x, y, z : 1-D arrays
        Grid lines in the part frame, mm.
    phi : (nx, ny, nz) array
        The potential at the grid nodes (mm).
    level : float
        ``phi`` at the prior's point: the surface is the level set ``phi = level``.
    height : (nx, ny) array
        Part-frame height of that level set on the (x, y) grid, mm (NaN where it leaves
        the box).
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    phi: np.ndarray
    level: float
    height: np.ndarray

    def height_at(self, xq, yq) -> np.ndarray:
        """Bilinear interpolation of the level-set height at part-frame points (NaN off the grid)."""
        # height[i, j] lies at (x[i], y[j]): rows run along x, columns along y (uniform grid lines).
        v = (np.asarray(xq, dtype=np.float64) - self.x[0]) / (self.x[-1] - self.x[0]) * (self.x.size - 1)
        u = (np.asarray(yq, dtype=np.float64) - self.y[0]) / (self.y[-1] - self.y[0]) * (self.y.size - 1)
        return bilinear(self.height, u, v)


def implicit_surface(capture, decoded, *, extent_mm, shape=(33, 25, 9), depth_mm=1.0, frame=None) -> ImplicitSurface:
    """Solve ``Laplace phi = div n_m`` on a box around the part and pick the prior's level.

    Parameters
    ----------
    capture : Capture
        Camera, screen and prior.
    decoded : Decoded
        Screen coordinates per pixel (the measurement ``l(u)``).
    extent_mm : (float, float)
        Half sizes of the box in part x and y, mm; every node must be seen by a valid pixel.
    shape : (nx, ny, nz)
        Grid nodes; odd counts put a node on the prior's point.
    depth_mm : float
        Half height of the box along the prior normal, mm.
    """
    from skfem import Basis, ElementHex1, MeshHex     # optional: the "reconstruct" extra

    frame = frame or part_frame(capture.prior, capture.camera)
    nx, ny, nz = shape
    x = np.linspace(-extent_mm[0], extent_mm[0], nx)
    y = np.linspace(-extent_mm[1], extent_mm[1], ny)
    z = np.linspace(-depth_mm, depth_mm, nz)
    mesh = MeshHex.init_tensor(x, y, z)
    pts_part = mesh.p.T
    nm_cam = measured_normals(frame.to_camera(pts_part), decoded.screen_xy, capture.camera, capture.screen)
    nm = frame.vectors_to_part(nm_cam)
    bad = ~np.isfinite(nm).all(axis=1)
    if bad.any():
        raise InputError(capture.path or "capture", "extent_mm",
                         f"{int(bad.sum())} of {bad.size} grid nodes are not seen by a valid pixel; shrink the box")
    basis = Basis(mesh, ElementHex1())
    A, b = poisson_system(basis, (nm[:, 0], nm[:, 1], nm[:, 2]))
    phi_nodes = solve_pinned(A, b, connected_components(A, directed=False)[1])
    # Nodes of init_tensor in grid order.
    ix = np.searchsorted(x, pts_part[:, 0].round(12))
    iy = np.searchsorted(y, pts_part[:, 1].round(12))
    iz = np.searchsorted(z, pts_part[:, 2].round(12))
    phi = np.empty((nx, ny, nz))
    phi[np.clip(ix, 0, nx - 1), np.clip(iy, 0, ny - 1), np.clip(iz, 0, nz - 1)] = phi_nodes
    level = float(RegularGridInterpolator((x, y, z), phi)(np.zeros((1, 3)))[0])
    # phi grows toward the camera (grad phi = n_m ≈ +z_part): the level crossing per column.
    height = np.full((nx, ny), np.nan)
    for i in range(nx):
        for j in range(ny):
            col = phi[i, j]
            if np.all(np.diff(col) > 0) and col[0] <= level <= col[-1]:
                height[i, j] = np.interp(level, col, z)
    return ImplicitSurface(x=x, y=y, z=z, phi=phi, level=level, height=height)
