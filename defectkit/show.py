"""``defectkit show``: any npz this tool writes, as one PNG of labelled pictures.

Which file it is follows from its arrays (``shared/interfaces.md``): ``screen_xy`` and
``reason``: decode; ``normal``: normals; ``height`` without ``normal``: reconstruct;
``score``: an ``inspect --score-map``. Anything else is refused (:class:`NotOurs`).

Part-frame mm come from the file's surface points: the part frame is the one in the file
(``frame``, written by ``defectkit reconstruct``), the capture's (``capture=``), or else a
plane fitted to the points, with x along the camera's x (the default of a prior without
``x_axis``), origin at the field's centre. A decode file has no points: with ``capture=`` its
pixels are placed on the prior; without, its maps are in pixels.

The output is ``FILE.png`` beside the input unless ``out`` is given. The input is never
overwritten; an existing PNG is replaced only when an earlier ``show`` wrote it (its PNG
``Software`` text says ``defectkit``), or with ``force=True``.
"""

from __future__ import annotations

import struct
import zipfile
from pathlib import Path

import numpy as np

from . import _figures as F
from ._errors import InputError

__all__ = ["show", "kind_of", "NotOurs"]


class NotOurs(InputError):
    """The file is not an npz this tool writes."""

    def __init__(self, path, why):
        super().__init__(str(path), "", why)


def kind_of(arrays) -> str:
    """``'decode'``, ``'normals'``, ``'reconstruct'`` or ``'score'`` from an npz's array names."""
    names = set(arrays)
    if {"screen_xy", "valid", "reason", "modulation"} <= names:
        return "decode"
    if {"normal", "position", "valid", "slopes"} <= names:
        return "normals"
    if {"height", "position", "valid"} <= names:
        return "reconstruct"
    if "score" in names:
        return "score"
    raise ValueError(", ".join(sorted(names)) or "no arrays")


def _written_by_us(png: Path) -> bool:
    """True when ``png`` carries the ``Software: defectkit`` text chunk our figures write."""
    try:
        data = png.read_bytes()[:1 << 16]
    except OSError:
        return False
    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        return False
    i = 8
    while i + 8 <= len(data):
        n, typ = struct.unpack(">I4s", data[i:i + 8])
        if typ == b"tEXt" and data[i + 8:i + 8 + n].split(b"\0", 1) == [b"Software", b"defectkit"]:
            return True
        if typ == b"IDAT":
            return False
        i += 12 + n
    return False


def _load(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise NotOurs(path, f"cannot be read as an npz ({type(exc).__name__})") from None


# ----------------------------------------------------------------------------- geometry

def frame_from_points(position, height, valid):
    """(origin, R) of a part frame fitted to surface points: z the plane's normal toward the
    camera, x along the camera's x, origin at the points' centroid on the plane."""
    P = position[valid]
    c = P.mean(axis=0)
    _, _, vt = np.linalg.svd(P - c, full_matrices=False)
    z = vt[2]
    if np.dot(z, c) > 0:
        z = -z
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    return c, np.stack([x, np.cross(z, x), z], axis=1)


def _part_xy(arr, capture, valid):
    """Part-frame x, y (H, W, 2) mm of every pixel, and a note on where the frame came from."""
    pos = arr.get("position")
    if capture is not None:
        from .geometry import intersect_plane, part_frame, sight_rays

        fr = part_frame(capture.prior, capture.camera)
        if pos is None:
            pos = intersect_plane(sight_rays(capture.camera), fr.origin, fr.normal)
        return fr.to_part(pos)[..., :2], "part frame of the capture's prior"
    if pos is None or not valid.any():
        return None, ""
    if "frame" in arr and arr["frame"].shape == (4, 3):
        origin, R = arr["frame"][0], arr["frame"][1:].T
        note = "part frame"
    else:
        origin, R = frame_from_points(pos, arr.get("height"), valid & np.isfinite(pos).all(axis=-1))
        note = "plane fitted to the points; origin at their centre (give --capture for the prior's frame)"
    return (pos - origin) @ R[:, :2], note


# ----------------------------------------------------------------------------- pictures

def _panels(fig, n, ncols=3):
    nrows = (n + ncols - 1) // ncols
    return [fig.add_subplot(nrows, ncols, i + 1) for i in range(n)]


def _decode(fig, a, grid):
    valid = a["valid"].astype(bool)
    sxy = a["screen_xy"]
    mod = a["modulation"]
    items = [("screen x (screen px)", sxy[..., 0], "viridis", None, None),
             ("screen y (screen px)", sxy[..., 1], "viridis", None, None),
             None,
             ("B/A (finest period, lower axis)", F.nan_reduce(np.nanmin, mod),
              "magma", 0.0, 1.0)]
    if "sigma_xy" in a:
        s = F.nan_reduce(np.nanmax, a["sigma_xy"])
        top = float(np.nanpercentile(s[valid], 99)) if np.isfinite(s[valid]).any() else 1.0
        items.append(("sigma of screen xy (screen px, larger axis)", s, "cividis", 0.0, top))
    if "reflectance" in a:
        r = a["reflectance"]
        top = float(np.nanpercentile(r, 99.5)) if np.isfinite(r).any() else 1.0
        items.append(("reflectance (fraction of full scale)", r, "gray", 0.0, max(top, 1e-6)))
    axes = _panels(fig, len(items))
    for ax, it in zip(axes, items):
        if it is None:
            F.reason_map(ax, grid, a["reason"], fig)
            ax.set_title(f"reason codes ({F.sig(100 * valid.mean(), 3)} % valid)", fontsize=8)
            continue
        title, img, cmap, lo, hi = it
        F.draw_map(ax, grid, np.where(valid | (cmap in ("magma", "gray")), img, np.nan), cmap=cmap, vmin=lo,
                   vmax=hi, label=title.split(" (")[-1].rstrip(")") if "(" in title else "", fig=fig)
        ax.set_title(title, fontsize=8)


def _curvature_1_per_m(slopes, xy, valid):
    from .features import curvature

    fp = np.sqrt(abs(np.nanmedian(np.gradient(xy[..., 0], axis=1)[valid])
                     * np.nanmedian(np.gradient(xy[..., 1], axis=0)[valid])))
    c = curvature(slopes, xy=xy, mask=valid, sigma_mm=float(fp))
    return np.where(valid, c.mean * 1e3, np.nan)


def _normals(fig, a, grid, xy):
    valid = a["valid"].astype(bool)
    s = a["slopes"]
    axes = _panels(fig, 3 if xy is not None else 2)
    for ax, k, name in zip(axes, (0, 1), ("dh/dx", "dh/dy")):
        m = np.where(valid, s[..., k] * 1e3, np.nan)
        med = float(np.nanmedian(m)) if valid.any() else 0.0
        half = F.robust_symmetric(m, valid, k=5.0)
        F.draw_map(ax, grid, m, cmap="RdBu_r", vmin=med - half, vmax=med + half, label="mrad", fig=fig)
        ax.set_title(f"slope {name} (mrad, median {F.sig(med)})", fontsize=8)
    if xy is not None:
        curv = _curvature_1_per_m(s, xy, valid)
        v = F.robust_symmetric(curv - np.nanmedian(curv), valid, k=5.0)
        med = float(np.nanmedian(curv))
        F.draw_map(axes[2], grid, curv, cmap="coolwarm", vmin=med - v, vmax=med + v, label="1/m", fig=fig)
        axes[2].set_title(f"mean curvature (1/m, median {F.sig(med)})", fontsize=8)


def _reconstruct(fig, a, grid, xy, remove):
    from .reconstruct import remove_form

    valid = a["valid"].astype(bool) & np.isfinite(a["height"])
    h = a["height"]
    already = str(a["remove"]) if "remove" in a else ""
    if xy is not None and not already and remove:
        fit = remove_form(h, valid, xy, remove)
        res, what = fit.residual, f"{remove} removed (RMS {F.length_text(fit.rms_mm)})"
    else:
        res, what = np.where(valid, h, np.nan), (f"{already} removed by reconstruct" if already else "as written")
    um = res * 1e3
    ax1 = fig.add_subplot(1, 3, 1)
    raw = np.where(valid, h, np.nan)
    F.draw_map(ax1, grid, raw, cmap="viridis", label="mm", fig=fig)
    ax1.set_title(f"height as written (mm), range {F.length_text(np.nanmax(raw) - np.nanmin(raw))}", fontsize=8)
    ax2 = fig.add_subplot(1, 3, 2)
    half = max(float(np.nanpercentile(np.abs(um[valid] - np.nanmedian(um[valid])), 99)), 1e-9) if valid.any() else 1
    med = float(np.nanmedian(um)) if valid.any() else 0.0
    F.draw_map(ax2, grid, um, cmap="RdBu_r", vmin=med - half, vmax=med + half, label="µm", fig=fig)
    ax2.set_title(f"height, {what} (µm)", fontsize=8)
    ax3 = fig.add_subplot(1, 3, 3, projection="3d")
    H, W = h.shape
    step = max(1, int(np.ceil(max(H, W) / 80)))
    if xy is not None and grid.mm:
        X, Y = xy[::step, ::step, 0], xy[::step, ::step, 1]
        ax3.set_xlabel("x (mm)", fontsize=7)
        ax3.set_ylabel("y (mm)", fontsize=7)
    else:
        Y, X = np.mgrid[0:H:step, 0:W:step]
        ax3.set_xlabel("column (px)", fontsize=7)
        ax3.set_ylabel("row (px)", fontsize=7)
    Z = um[::step, ::step]
    Z = np.where(np.isfinite(X) & np.isfinite(Y), Z, np.nan)
    ax3.plot_surface(np.nan_to_num(X, nan=np.nanmean(X)), np.nan_to_num(Y, nan=np.nanmean(Y)), Z, cmap="RdBu_r",
                     vmin=med - half, vmax=med + half, linewidth=0, antialiased=False, rstride=1, cstride=1)
    ax3.set_zlabel("µm", fontsize=7)
    ax3.tick_params(labelsize=6)
    ax3.set_title("3-D view (form removed)", fontsize=8)


def _score(fig, a, grid, threshold):
    s = a["score"]
    ax = fig.add_subplot(1, 1, 1)
    if threshold is None:
        top = float(np.nanmax(s)) if np.isfinite(s).any() else 1.0
        F.draw_map(ax, grid, s, cmap="inferno", vmin=0.0, vmax=top, label="score", fig=fig)
        ax.set_title("score (higher = less homogeneous; NaN: not judged)", fontsize=8)
        return
    _, cb = F.draw_map(ax, grid, s, cmap=F.score_cmap(), vmin=0.0, vmax=2 * threshold, label="score", fig=fig)
    cb.ax.axhline(threshold, color="black", lw=1.5)
    ax.set_title(f"score, threshold {F.sig(threshold)} at the middle of the scale", fontsize=8)


def render(arrays, *, capture=None, remove: str = "plane", threshold=None, title: str = ""):
    """The figure for the arrays of one npz (see the module docstring)."""
    try:
        kind = kind_of(arrays)
    except ValueError as exc:
        raise NotOurs(title or "npz", f"not an npz this tool writes (arrays: {exc}); show reads the files of "
                      "decode, normals, reconstruct and inspect --score-map") from None
    a = arrays
    shape = a["score"].shape if kind == "score" else a["valid"].shape
    valid = np.ones(shape, bool) if kind == "score" else a["valid"].astype(bool)
    xy, note = _part_xy(a, capture, valid)
    grid = F.grid_for(shape, xy, valid if valid.any() else None)
    n = {"decode": 6, "normals": 3, "reconstruct": 3, "score": 1}[kind]
    ncols = min(n, 3)
    fig = F.new_figure(4.3 * ncols, 3.6 * ((n + 2) // 3) + 0.5)
    if kind == "decode":
        _decode(fig, a, grid)
    elif kind == "normals":
        _normals(fig, a, grid, xy)
    elif kind == "reconstruct":
        _reconstruct(fig, a, grid, xy, remove)
    else:
        _score(fig, a, grid, threshold)
    foot = f"; mm from the {note}" if grid.mm and note else ("; pixel axes" if not grid.mm else "")
    fig.suptitle(f"{title} ({kind}{foot})", fontsize=9)
    fig.tight_layout()
    return fig, kind


def show(path, out=None, *, capture=None, remove: str = "plane", threshold=None, force: bool = False) -> Path:
    """Render the npz at ``path`` as a PNG; returns the PNG's path.

    Parameters
    ----------
    path : path
        An npz written by ``decode``, ``normals``, ``reconstruct`` or ``inspect --score-map``.
    out : path, optional
        The PNG (default: ``path`` with ``.png``). Never the input; an existing file is
        replaced only if an earlier ``show`` wrote it, or with ``force``.
    capture : Capture or path, optional
        Its prior's part frame gives the mm axes (and places a decode's pixels).
    remove : {'plane', 'sphere', 'poly2'}
        The form removed from reconstruct heights before the µm picture.
    threshold : float, optional
        A score map's threshold: the colours run 0..2x it, calm below and red above.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(str(path), "", "no such file")
    out = Path(out) if out is not None else path.with_suffix(".png")
    if out.suffix.lower() != ".png":
        raise InputError(str(out), "--out", "must end in .png")
    if out.resolve() == path.resolve():
        raise InputError(str(out), "--out", "is the input file")
    if out.exists() and not force and not _written_by_us(out):
        raise InputError(str(out), "--out", "exists and was not written by defectkit show; give --force to replace it")
    if not out.parent.is_dir():
        raise InputError(str(out.parent), "--out", "folder does not exist")
    arrays = _load(path)
    if capture is not None and not hasattr(capture, "frames"):
        from .io import read_capture

        capture = read_capture(capture)
    try:
        fig, _ = render(arrays, capture=capture, remove=remove, threshold=threshold, title=path.name)
    except NotOurs as exc:
        raise NotOurs(path, exc.message) from None
    tmp = out.with_name(out.name + ".part.png")
    tmp.write_bytes(F.png_bytes(fig, dpi=110))
    tmp.replace(out)
    return out
