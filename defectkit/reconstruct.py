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
           "implicit_surface", "fuse", "FusedSurface", "remove_form", "FormFit", "FORMS"]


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


# ----------------------------------------------------------------------------- form removal

FORMS = ("plane", "sphere", "poly2")


@dataclasses.dataclass(frozen=True)
class FormFit:
    """A form fitted to heights and the heights without it.

    Attributes
    ----------
    residual : (H, W) float64 array
        ``height - form``, mm; NaN outside the mask.
    form : (H, W) float64 array
        The fitted form's height at every pixel whose ``xy`` is finite, mm.
    kind : {'plane', 'sphere', 'poly2'}
    params : dict
        ``plane``: ``z0`` (mm), ``slope_x``, ``slope_y``; ``poly2``: the coefficients of
        ``1, x, y, x², xy, y²`` (mm, part-frame mm); ``sphere``: ``radius_mm`` (signed:
        positive where the surface is concave toward the camera, i.e. the heights curve
        up), ``apex_mm`` (x, y, z of the apex).
    rms_mm : float
        RMS of the residual over the mask.
    """

    residual: np.ndarray
    form: np.ndarray
    kind: str
    params: dict
    rms_mm: float


def remove_form(height, mask, xy, kind: str = "plane") -> FormFit:
    """Remove a best-fit plane, sphere or quadratic from part-frame heights.

    The form is fitted by least squares of the height residual over the valid pixels,
    in part-frame millimetres (so the fit does not depend on the camera's perspective).

    Parameters
    ----------
    height : (H, W) array
        Part-frame heights, mm.
    mask : (H, W) bool array or None
        Pixels to fit (combined with the finite heights and coordinates).
    xy : (H, W, 2) array
        Part-frame x, y of every pixel, mm (``frame.to_part(position)[..., :2]``).
    kind : {'plane', 'sphere', 'poly2'}
        ``plane``: ``z0 + a x + b y``; ``poly2``: the full quadratic in x, y; ``sphere``: the
        height of a sphere of any centre and radius (a tilted sphere is a sphere whose
        apex is off-centre), fitted to the vertical residual; a field too flat to fix a
        radius (below 1e-12 of curvature per mm) gives the plane.

    Returns
    -------
    FormFit
    """
    if kind not in FORMS:
        raise InputError("--remove", "", f"unknown form {kind!r}; choose one of {', '.join(FORMS)}")
    h = np.ascontiguousarray(height, dtype=np.float64)
    xy = np.ascontiguousarray(xy, dtype=np.float64)
    if h.ndim != 2 or xy.shape != h.shape + (2,):
        raise ValueError(f"height must be (H, W) and xy (H, W, 2); got {h.shape} and {xy.shape}")
    ok = np.isfinite(h) & np.isfinite(xy).all(axis=-1)
    if mask is not None:
        ok &= np.asarray(mask, bool)
    need = {"plane": 3, "poly2": 6, "sphere": 4}[kind]
    if ok.sum() < need:
        raise InputError("heights", "valid", f"{int(ok.sum())} valid pixels cannot fix a {kind}")
    # Centre and scale the coordinates once: the quadratic's normal equations stay
    # well conditioned on a metre-wide facet as on a 10 mm one.
    c = xy[ok].mean(axis=0)
    s = float(np.abs(xy[ok] - c).max()) or 1.0
    X, Y = (xy[..., 0] - c[0]) / s, (xy[..., 1] - c[1]) / s

    def design(n):
        cols = [np.ones_like(X), X, Y, X * X, X * Y, Y * Y][:n]
        return np.stack(cols, axis=-1)

    def lsq(n):
        D = design(n)
        coef = np.linalg.lstsq(D[ok], h[ok], rcond=None)[0]
        return coef, D @ coef

    params: dict
    if kind in ("plane", "poly2"):
        coef, form = lsq(3 if kind == "plane" else 6)
        if kind == "plane":
            params = {"z0": float(coef[0] - coef[1] * c[0] / s - coef[2] * c[1] / s),
                      "slope_x": float(coef[1] / s), "slope_y": float(coef[2] / s)}
        else:
            params = {"coefficients": _poly2_unscaled(coef, c, s)}
    else:
        form, params = _fit_sphere(h, ok, X, Y, c, s)
        if form is None:
            coef, form = lsq(3)
            params = {"z0": float(coef[0] - coef[1] * c[0] / s - coef[2] * c[1] / s),
                      "slope_x": float(coef[1] / s), "slope_y": float(coef[2] / s), "note": "too flat for a sphere"}
    residual = np.where(ok, h - form, np.nan)
    return FormFit(residual=residual, form=form, kind=kind, params=params,
                   rms_mm=float(np.sqrt(np.mean(residual[ok] ** 2))))


def _poly2_unscaled(coef, c, s):
    """Coefficients of 1, x, y, x², xy, y² in unscaled part-frame mm."""
    a0, a1, a2, a3, a4, a5 = coef
    cx, cy = c
    # p = a0 + a1 X + a2 Y + a3 X² + a4 XY + a5 Y², X = (x - cx)/s, Y = (y - cy)/s
    xx, xy_, yy = a3 / s**2, a4 / s**2, a5 / s**2
    x1 = a1 / s - 2 * xx * cx - xy_ * cy
    y1 = a2 / s - 2 * yy * cy - xy_ * cx
    k = a0 - a1 * cx / s - a2 * cy / s + xx * cx**2 + xy_ * cx * cy + yy * cy**2
    return [float(v) for v in (k, x1, y1, xx, xy_, yy)]


def _sphere_sag(p, X, Y, s):
    """Height (mm) of a sphere with apex (x0, y0, z0) and curvature ``k / s`` per mm, at the
    scaled coordinates ``X, Y`` (mm / s)."""
    x0, y0, z0, k = p
    r2 = (X - x0) ** 2 + (Y - y0) ** 2
    with np.errstate(invalid="ignore"):
        return z0 + s * k * r2 / (1.0 + np.sqrt(1.0 - k * k * r2))


def _fit_sphere(h, ok, X, Y, c, s):
    from scipy.optimize import least_squares

    # Paraxial start: h ~ p0 + p1 X + p2 Y + q (X² + Y²), a sphere of curvature 2q.
    D = np.stack([np.ones(ok.sum()), X[ok], Y[ok], X[ok] ** 2 + Y[ok] ** 2], axis=-1)
    p0, p1, p2, q = np.linalg.lstsq(D, h[ok], rcond=None)[0]
    if abs(2 * q / s**2) < 1e-12:
        return None, {}
    k = 2 * q / s
    x0, y0 = -p1 / (2 * q), -p2 / (2 * q)
    z0 = p0 - q * (x0 ** 2 + y0 ** 2)
    hs, Xs, Ys = h[ok], X[ok], Y[ok]

    def res(p):
        r = _sphere_sag(p, Xs, Ys, s) - hs
        return np.where(np.isfinite(r), r, 1e3 * (np.abs(hs).max() + 1.0))

    fit = least_squares(res, [x0, y0, z0, k], method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
    x0, y0, z0, k = fit.x
    if not np.isfinite(fit.x).all() or abs(k) < 1e-300:
        return None, {}
    form = _sphere_sag(fit.x, X, Y, s)
    # k = s / R; apex in mm
    return form, {"radius_mm": float(s / k), "apex_mm": [float(x0 * s + c[0]), float(y0 * s + c[1]), float(z0)]}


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
