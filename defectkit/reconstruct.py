"""Heights from slopes and normals: the quantitative reconstruction (seed eq. 5-18).

``integrate(gx, gy)`` solves the linear deflectometric problem ``grad f = q`` (eq. 7) in the
least-squares sense, i.e. the Poisson equation ``Laplace f = div q`` with the natural
Neumann boundary ``<grad f, sigma> = <q, sigma>`` (eq. 17-18), on a rectangle or any mask
(methods ``dct``, ``fc``, ``lsq``, ``fem``: see ``defectkit._integrate``, the low layer the
normal refinement shares). ``integrate_normals`` integrates camera normal maps;
:func:`from_capture` runs a capture end to end; :func:`implicit_surface` is the implicit
formulation of §4.6 and :func:`fuse` joins overlapping posed fields (§5).

``defectkit.reconstruct`` stays a module: its end-to-end entry is :func:`from_capture`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.interpolate import griddata

from ._errors import InputError
from ._implicit import ImplicitSurface, implicit_surface
from ._integrate import METHODS, integrate, integrate_normals
from .decoding import decode
from .geometry import footprint_gradients, normals_from_decoded, part_frame

__all__ = ["integrate", "integrate_normals", "from_capture", "Reconstruction", "METHODS", "ImplicitSurface",
           "implicit_surface", "fuse", "FusedSurface"]


# ----------------------------------------------------------------------------- end to end

@dataclasses.dataclass(frozen=True)
class Reconstruction:
    """Heights of one capture.

    Attributes
    ----------
    height : (H, W) float64 array
        Part-frame height, mm (along the prior's normal, zero at its point).
    position : (H, W, 3) float64 array
        Surface points, camera frame, mm.
    valid : (H, W) bool array
    residual : (H, W) float64 array
        Integrability residual of the final integration (RMS slope misfit).
    normals : NormalField
    """

    height: np.ndarray
    position: np.ndarray
    valid: np.ndarray
    residual: np.ndarray
    normals: object

    def arrays(self) -> dict:
        return {"height": self.height, "position": self.position, "valid": self.valid, "residual": self.residual}


def from_capture(capture, *, method: str = "dct", decoded=None, refine: bool = True, **decode_options) -> Reconstruction:
    """Capture -> decode -> normals (refined) -> heights in the part frame.

    The heights come from the normal refinement (the geometric surface consistent with the
    normals and the prior); ``method`` selects the integrator used in it.
    """
    dec = decoded if decoded is not None else decode(capture, **decode_options)
    nf = normals_from_decoded(capture, dec, refine=refine, method="auto" if method == "dct" else method)
    xy = nf.frame.to_part(nf.position)[..., :2]
    gu, gv = footprint_gradients(nf.slopes, xy, nf.valid)
    _, residual = integrate(gu, gv, nf.valid, method="lsq" if not nf.valid.all() else method,
                            return_residual=True)
    return Reconstruction(height=nf.height, position=nf.position, valid=nf.valid, residual=residual, normals=nf)


# ----------------------------------------------------------------------------- fusion

@dataclasses.dataclass(frozen=True)
class FusedSurface:
    """Several measuring fields fused into one surface (seed §5, fig. 8).

    Attributes
    ----------
    x, y : 1-D arrays
        Grid lines of the fused map in the world part frame (the first capture's part frame
        carried into the world by its pose), mm.
    height : (ny, nx) array
        Fused height, mm (NaN where no field reaches).
    count : (ny, nx) int array
        Fields contributing per grid point.
    field_heights : list of (ny, nx) arrays
        Each field's heights after its offset was fixed.
    offsets_mm : list of float
        Height offset each field needed in the last round (0 for the first).
    rounds : int
    """

    x: np.ndarray
    y: np.ndarray
    height: np.ndarray
    count: np.ndarray
    field_heights: list
    offsets_mm: list
    rounds: int


def _world_frame(capture, frame):
    R = np.array(capture.meta.pose.R, dtype=np.float64)
    t = np.array(capture.meta.pose.t, dtype=np.float64)
    return R @ frame.origin + t, R @ frame.R


def fuse(captures, *, decoded=None, grid_mm: float = 0.25, rounds: int = 3, tol_mm: float = 1e-4) -> FusedSurface:
    """Fuse overlapping measuring fields of one part into one height map.

    Each capture (with its ``pose``, ``x_world = R x_cam + t``) is reconstructed with its
    own prior; the overlaps then fix every field's constant relative to the first (least
    squares over all overlapping pairs), each field's prior point is moved by that offset
    along the world normal and the field is solved again, until the offsets fall below
    ``tol_mm``. This is the stereo regularisation of §4.7 applied to whole fields: the
    overlap, not each field's prior, selects the surface from the solution family.
    """
    caps = list(captures)
    if len(caps) < 2:
        raise InputError("captures", "", "fusion needs at least two captures")
    for c in caps:
        if c.meta.pose is None:
            raise InputError(c.path or "capture", "pose", "fusion needs each capture's pose")
    decs = list(decoded) if decoded is not None else [decode(c) for c in caps]
    f0 = part_frame(caps[0].prior, caps[0].camera)
    origin_w, axes_w = _world_frame(caps[0], f0)
    priors = [c.prior for c in caps]
    offsets = [0.0] * len(caps)
    grids = None
    for rnd in range(1, rounds + 1):
        pts = []
        for c, d, pr in zip(caps, decs, priors):
            cap_k = type(c)(frames=c.frames, meta=c.meta.model_copy(update={"prior": pr}), truth=c.truth, path=c.path)
            nf = normals_from_decoded(cap_k, d)
            R = np.array(c.meta.pose.R)
            t = np.array(c.meta.pose.t)
            w = nf.position[nf.valid] @ R.T + t
            pts.append((w - origin_w) @ axes_w)
        if grids is None:
            allp = np.concatenate(pts)
            x = np.arange(allp[:, 0].min(), allp[:, 0].max() + grid_mm / 2, grid_mm)
            y = np.arange(allp[:, 1].min(), allp[:, 1].max() + grid_mm / 2, grid_mm)
            grids = np.meshgrid(x, y)
        H = [griddata(p[:, :2], p[:, 2], tuple(grids), method="linear") for p in pts]
        # Offsets d_k minimising sum over overlapping pairs of (H_k + d_k - H_j - d_j)^2, d_0 = 0.
        n = len(H)
        rows, rhs = [], []
        for i in range(n):
            for j in range(i + 1, n):
                both = np.isfinite(H[i]) & np.isfinite(H[j])
                if np.count_nonzero(both) < 10:
                    continue
                r = np.zeros(n)
                r[i], r[j] = 1.0, -1.0
                rows.append(r * np.sqrt(both.sum()))
                rhs.append(float(np.mean(H[j][both] - H[i][both])) * np.sqrt(both.sum()))
        anchor = np.zeros(n)
        anchor[0] = 1e3
        A = np.array(rows + [anchor])
        if np.linalg.matrix_rank(A) < n:
            raise InputError("captures", "pose", "the fields do not overlap into one connected surface")
        d = np.linalg.lstsq(A, np.array(rhs + [0.0]), rcond=None)[0]
        offsets = [float(v) for v in d]
        if max(abs(v) for v in offsets) < tol_mm or rnd == rounds:
            H = [h + dk for h, dk in zip(H, offsets)]
            break
        # Move each field's prior point along the world normal by its offset, then resolve.
        new = []
        for c, pr, dk in zip(caps, priors, offsets):
            R = np.array(c.meta.pose.R)
            shift_cam = R.T @ (axes_w[:, 2] * dk)
            if pr.type == "plane":
                new.append(pr.model_copy(update={"point": tuple(np.array(pr.point) + shift_cam)}))
            else:
                new.append(pr.model_copy(update={"z_mm": pr.z_mm + float(shift_cam[2])}))
        priors = new
    stack = np.stack(H)
    count = np.isfinite(stack).sum(axis=0)
    with np.errstate(invalid="ignore"):
        fused = np.where(count > 0, np.nansum(stack, axis=0) / np.maximum(count, 1), np.nan)
    return FusedSurface(x=grids[0][0], y=grids[1][:, 0], height=fused, count=count, field_heights=H,
                        offsets_mm=offsets, rounds=rnd)
