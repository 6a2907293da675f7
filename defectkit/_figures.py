"""Drawing helpers shared by ``defectkit show`` and the HTML report.

Every figure is its own ``Figure`` on an Agg canvas, never pyplot: drawing leaves the
caller's matplotlib backend and pyplot state as they were. Offline code: the inline path
never imports it.

Maps are drawn on the camera's pixel grid. Where the part-frame x, y (mm) of the pixels
are known and the grid runs along the part axes (an affine fit with shear below 5 % and a
misfit below half a pixel's footprint, as on the usual station), the axes are in part-frame
mm; otherwise they stay in pixels and a scale bar gives the pixel footprint.
"""

from __future__ import annotations

import dataclasses
import io
import math

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import BoundaryNorm, LinearSegmentedColormap, ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Polygon, Rectangle

# interfaces.md: the decode reason codes.
REASON_NAMES = ("ok", "no signal", "low modulation", "saturated", "fringe order inconsistent",
                "off the screen", "ambiguous", "spatial unwrapping unreliable")
REASON_COLOURS = ("#2ca02c", "#000000", "#7f7f7f", "#ffdd00", "#d62728", "#9467bd", "#ff7f0e", "#17becf")


# ----------------------------------------------------------------------------- numbers

def sig(x, n: int = 3) -> str:
    """``x`` to ``n`` significant digits, never in exponent form, thousands grouped.

    ``sig(23712.4)`` is ``'23 700'``, ``sig(0.000412)`` is ``'0.000412'``, ``sig(0)`` is
    ``'0'``; None or a non-finite value gives ``'–'``.
    """
    if x is None:
        return "–"
    x = float(x)
    if not math.isfinite(x):
        return "–"
    if x == 0:
        return "0"
    digits = n - 1 - int(math.floor(math.log10(abs(x))))
    r = round(x, digits)
    if r != 0 and int(math.floor(math.log10(abs(r)))) != int(math.floor(math.log10(abs(x)))):
        digits -= 1   # 9.996 -> 10.0 gained a digit
        r = round(x, digits)
    s = f"{r:,.{max(digits, 0)}f}"
    return s.replace(",", "\u202f")   # narrow no-break space between thousands


def area_text(mm2) -> str:
    """An area for people: mm² below 10 000 mm², cm² above (``'237 cm²'``)."""
    if mm2 is None or not math.isfinite(float(mm2)):
        return "–"
    if abs(mm2) >= 1e4:
        return f"{sig(mm2 / 100.0)} cm²"
    return f"{sig(mm2)} mm²"


def length_text(mm) -> str:
    """A length for people: µm below 0.1 mm, mm below 10 m."""
    if mm is None or not math.isfinite(float(mm)):
        return "–"
    if abs(mm) < 0.1 and mm != 0:
        return f"{sig(mm * 1e3)} µm"
    return f"{sig(mm)} mm"


# ----------------------------------------------------------------------------- figures

def new_figure(w: float, h: float):
    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    return fig


def png_bytes(fig, dpi: int = 100) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight", metadata={"Software": "defectkit"})
    return buf.getvalue()


@dataclasses.dataclass(frozen=True)
class Grid:
    """How a camera-pixel map is placed on axes.

    ``mm`` True: ``extent`` in part-frame mm (x along columns, y along rows, as fitted);
    False: pixels, with ``footprint_mm`` (mm per pixel, NaN where unknown) for the bar.
    """

    shape: tuple
    mm: bool
    extent: tuple
    footprint_mm: float = float("nan")
    coeffs: np.ndarray | None = None   # (2, 3): x, y = c0 + c1 u + c2 v

    def to_data(self, u, v):
        """Pixel (u, v) -> axes coordinates."""
        u, v = np.asarray(u, float), np.asarray(v, float)
        if not self.mm:
            return u, v
        c = self.coeffs
        return c[0, 0] + c[0, 1] * u + c[0, 2] * v, c[1, 0] + c[1, 1] * u + c[1, 2] * v

    @property
    def xlabel(self):
        return "x (mm, part frame)" if self.mm else "column (px)"

    @property
    def ylabel(self):
        return "y (mm, part frame)" if self.mm else "row (px)"


def grid_for(shape, xy=None, valid=None, footprint_mm: float = float("nan")) -> Grid:
    """A :class:`Grid` for an (H, W) map whose pixels lie at part-frame ``xy`` (H, W, 2) mm."""
    H, W = shape[:2]
    pix = Grid((H, W), False, (-0.5, W - 0.5, H - 0.5, -0.5), footprint_mm)
    if xy is None:
        return pix
    ok = np.isfinite(xy).all(axis=-1) & (True if valid is None else valid)
    if ok.sum() < 10:
        return pix
    v, u = np.nonzero(ok)
    A = np.c_[np.ones(u.size), u, v].astype(np.float64)
    c = np.stack([np.linalg.lstsq(A, xy[..., k][ok], rcond=None)[0] for k in range(2)])
    fit = A @ c.T
    rms = float(np.sqrt(np.mean(np.sum((fit - xy[ok]) ** 2, axis=-1))))
    fp = float(np.sqrt(abs(c[0, 1] * c[1, 2] - c[0, 2] * c[1, 1])))
    if not np.isfinite(footprint_mm):
        footprint_mm = fp
    aligned = abs(c[0, 2]) < 0.05 * abs(c[0, 1]) and abs(c[1, 1]) < 0.05 * abs(c[1, 2])
    if not aligned or rms > 0.5 * fp:
        return dataclasses.replace(pix, footprint_mm=footprint_mm)
    x = lambda uu: c[0, 0] + c[0, 1] * uu + c[0, 2] * (H - 1) / 2   # noqa: E731
    y = lambda vv: c[1, 0] + c[1, 1] * (W - 1) / 2 + c[1, 2] * vv   # noqa: E731
    # Column/row centres sit at u, v; the image edges half a pixel further out.
    ext = (x(-0.5), x(W - 0.5), y(H - 0.5), y(-0.5))
    cc = c.copy()
    cc[0, 2] = 0.0
    cc[1, 1] = 0.0
    cc[0, 0] = c[0, 0] + c[0, 2] * (H - 1) / 2
    cc[1, 0] = c[1, 0] + c[1, 1] * (W - 1) / 2
    return Grid((H, W), True, ext, footprint_mm, cc)


def _nice(x):
    """The largest 1, 2 or 5 x 10^k not above ``x``."""
    if not (x > 0 and math.isfinite(x)):
        return float("nan")
    e = 10.0 ** math.floor(math.log10(x))
    return max(m * e for m in (1, 2, 5) if m * e <= x)


def scale_bar(ax, grid: Grid, colour="white"):
    """A bar of a round length in mm at the lower left of a map."""
    x0, x1, y0, y1 = grid.extent
    width_data = abs(x1 - x0)
    per_mm = 1.0 if grid.mm else (1.0 / grid.footprint_mm if grid.footprint_mm > 0 else float("nan"))
    if not np.isfinite(per_mm):
        return
    L = _nice(0.25 * width_data / per_mm)
    if not np.isfinite(L):
        return
    Ld = L * per_mm
    sx = 1 if x1 > x0 else -1
    sy = 1 if y1 > y0 else -1    # y0 is the bottom edge of the image
    h = abs(y1 - y0)
    bx, by = x0 + sx * 0.05 * width_data, y0 + sy * 0.06 * h
    ax.add_patch(Rectangle((bx if sx > 0 else bx - Ld, by), Ld, sy * 0.025 * h, color=colour, ec="black", lw=0.5))
    from matplotlib import patheffects

    ax.text(bx + sx * Ld / 2, by + sy * 0.045 * h, length_text(L), color="black", ha="center",
            va="bottom" if sy > 0 else "top", fontsize=7, fontweight="bold",
            path_effects=[patheffects.withStroke(linewidth=2.5, foreground="white")])


def draw_map(ax, grid: Grid, img, *, cmap="viridis", vmin=None, vmax=None, norm=None, label="", fig=None,
             bar=True, bar_colour="white"):
    """``img`` on ``ax`` with mm (or pixel) axes, a colour bar labelled ``label`` and a scale bar."""
    cm = cmap if not isinstance(cmap, str) else __import__("matplotlib").colormaps[cmap]
    cm = cm.with_extremes(bad="#d9d9d9")
    im = ax.imshow(img, cmap=cm, vmin=None if norm is not None else vmin, vmax=None if norm is not None else vmax,
                   norm=norm, extent=grid.extent, interpolation="nearest", aspect="equal")
    ax.set_xlabel(grid.xlabel, fontsize=7)
    ax.set_ylabel(grid.ylabel, fontsize=7)
    ax.tick_params(labelsize=7)
    cb = None
    if fig is not None:
        cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
        cb.ax.tick_params(labelsize=7)
        if label:
            cb.set_label(label, fontsize=7)
    if bar:
        scale_bar(ax, grid, colour=bar_colour)
    return im, cb


def nan_reduce(func, a):
    """``func(a, axis=-1)`` (nanmin, nanmax) without the all-NaN warning: NaN stays NaN."""
    a = np.asarray(a, float)
    any_ok = np.isfinite(a).any(axis=-1)
    out = np.full(a.shape[:-1], np.nan)
    out[any_ok] = func(a[any_ok], axis=-1)
    return out


def robust_symmetric(a, mask=None, k: float = 4.0):
    """``k`` robust sigmas (1.4826 MAD about the median) of ``a`` over ``mask``: a fixed range."""
    vals = np.asarray(a, float)[np.isfinite(a) & (True if mask is None else mask)]
    if vals.size == 0:
        return 1.0
    s = 1.4826 * float(np.median(np.abs(vals - np.median(vals))))
    if not s > 0:
        s = float(np.std(vals)) or 1.0
    return k * s


def reason_map(ax, grid: Grid, reason, fig=None):
    """The decode reason codes as a categorical map with the names of interfaces.md."""
    reason = np.asarray(reason)
    cmap = ListedColormap(REASON_COLOURS)
    norm = BoundaryNorm(np.arange(-0.5, len(REASON_NAMES) + 0.5), cmap.N)
    im = ax.imshow(reason, cmap=cmap, norm=norm, extent=grid.extent, interpolation="nearest", aspect="equal")
    ax.set_xlabel(grid.xlabel, fontsize=7)
    ax.set_ylabel(grid.ylabel, fontsize=7)
    ax.tick_params(labelsize=7)
    if fig is not None:
        cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, ticks=np.arange(len(REASON_NAMES)))
        n = reason.size
        cb.ax.set_yticklabels([f"{i} {name} ({sig(100.0 * np.count_nonzero(reason == i) / n, 2)} %)"
                               for i, name in enumerate(REASON_NAMES)], fontsize=6)
    scale_bar(ax, grid)


def score_cmap():
    """Calm blues below the threshold (the middle of a 0..2x threshold scale), reds above."""
    return LinearSegmentedColormap.from_list(
        "defectkit_score", [(0.0, "#f7fbff"), (0.25, "#c6dbef"), (0.4999, "#6baed6"),
                            (0.5, "#fdae61"), (0.75, "#e31a1c"), (1.0, "#67000d")])


def outline_box(ax, grid: Grid, bbox_px, colour, text=None):
    """The pixel box ``[u0, v0, u1, v1]`` (inclusive) drawn in the map's coordinates."""
    u0, v0, u1, v1 = bbox_px
    us = np.array([u0 - 0.5, u1 + 0.5, u1 + 0.5, u0 - 0.5])
    vs = np.array([v0 - 0.5, v0 - 0.5, v1 + 0.5, v1 + 0.5])
    x, y = grid.to_data(us, vs)
    ax.add_patch(Polygon(np.c_[x, y], closed=True, fill=False, ec=colour, lw=1.6))
    if text:
        ax.text(x[0], y[0], text, color=colour, fontsize=7, fontweight="bold", va="bottom",
                bbox={"facecolor": "white", "alpha": 0.6, "pad": 0.5, "lw": 0})


def zones_overlay(ax, grid: Grid, label, names, colour="black"):
    """Zone borders, and each zone's name at its most interior pixel."""
    import cv2

    label = np.asarray(label)
    H, W = label.shape
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    X, Y = grid.to_data(uu, vv)
    ids = np.unique(label)
    if ids.size > 1:
        ax.contour(X, Y, label, levels=np.arange(ids.min() + 0.5, ids.max()), colors=colour, linewidths=1.0,
                   linestyles="--")
    for i in ids:
        m = np.pad((label == i).astype(np.uint8), 1)
        d = cv2.distanceTransform(m, cv2.DIST_L2, 3)[1:-1, 1:-1]
        # keep the name off the scale bar's corner (lower left of the picture) where it can
        keep = d.copy()
        keep[(uu < 0.35 * W) & (vv > 0.78 * H)] = 0   # imshow puts pixel (0, H) at the lower left
        if keep.max() > 0:
            d = keep
        v, u = np.unravel_index(int(np.argmax(d)), d.shape)
        x, y = grid.to_data(u, v)
        name = names[int(i)] if int(i) < len(names) else str(i)
        ax.text(float(x), float(y), f"zone {name}", color="black", fontsize=7, ha="center", va="center",
                bbox={"facecolor": "white", "alpha": 0.75, "pad": 1.0, "lw": 0})
