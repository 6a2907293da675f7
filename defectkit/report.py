"""A self-contained HTML report of one inspection: images and the verdict table.

Figures are drawn with matplotlib and embedded as base64 PNG, so the file travels alone.
Offline code: the inline path never imports it, and the slim inline install has no
matplotlib (``defectkit inspect --report`` says which pip command adds it). Figures are
drawn on their own ``Figure`` and Agg canvas, never through pyplot, so writing a report
leaves the caller's matplotlib backend and pyplot state as they were.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

__all__ = ["write_report"]


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _panel(title, img, cmap="viridis", overlay=None, zones=None, defects=(), symmetric=False):
    fig = Figure(figsize=(4.2, 3.4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    kw = {}
    if symmetric and np.isfinite(img).any():
        v = np.nanpercentile(np.abs(img), 99)
        kw = {"vmin": -v, "vmax": v}
    im = ax.imshow(img, cmap=cmap, **kw)
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    if zones is not None:
        ax.contour(zones, levels=np.arange(0.5, zones.max() + 1), colors="white", linewidths=0.8)
    for d in defects:
        u0, v0, u1, v1 = d["bbox_px"]
        col = "red" if d.get("severity") == "reject" else "orange"
        ax.add_patch(Rectangle((u0 - 0.5, v0 - 0.5), u1 - u0, v1 - v0, fill=False, ec=col, lw=1.5))
        ax.text(u0, v0 - 1, f"{d['id']} {d['class']}", color=col, fontsize=7)
    ax.set_title(title, fontsize=9)
    ax.set_axis_off()
    return _png(fig)


def write_report(verdict, path, *, title: str = "defectkit inspection") -> Path:
    """Write ``path`` (.html) for a :class:`~defectkit.inspection.Verdict`."""
    ex = verdict.extras or {}
    dec, fm = ex.get("decoded"), ex.get("features")
    panels = []
    if dec is not None:
        panels.append(_panel("decoded screen x (px)", dec.screen_xy[..., 0]))
        panels.append(_panel("decoded screen y (px)", dec.screen_xy[..., 1]))
        panels.append(_panel("modulation B/A", np.nanmin(dec.modulation, axis=-1), cmap="magma"))
    if fm is not None:
        key = next((k for k in fm.maps if k.startswith("curv_s")), None)
        if key:
            panels.append(_panel(f"mean curvature ({key}, robust z)", fm.maps[key], cmap="coolwarm", symmetric=True))
    if verdict.score_map is not None:
        panels.append(_panel("score (higher = less homogeneous)", verdict.score_map, cmap="inferno",
                             defects=verdict.defects))
    if dec is not None:
        panels.append(_panel("defects and zones on reflectance", dec.reflectance, cmap="gray",
                             zones=ex.get("zone_label"), defects=verdict.defects))
    colour = {"pass": "#1a7f37", "fail": "#cf222e", "error": "#9a6700"}.get(verdict.verdict, "black")
    rows = "".join(
        "<tr>" + "".join(f"<td>{html.escape(str(x))}</td>" for x in (
            d["id"], d["class"], f"{d['score']:.3f}", d["zone"], d.get("severity", ""),
            "" if d["area_mm2"] is None else f"{d['area_mm2']:.3f}",
            "" if d.get("depth_um") is None else f"{d['depth_um']:.2f}", d.get("why", ""))) + "</tr>"
        for d in verdict.defects)
    imgs = "".join(f'<img alt="panel {i}" src="data:image/png;base64,{p}">' for i, p in enumerate(panels))
    timing = ", ".join(f"{k} {v:.0f} ms" for k, v in verdict.timing_ms.items())
    doc = f"""<!DOCTYPE html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;margin:1.5em}}img{{margin:4px;border:1px solid #ddd}}
table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:3px 8px;font-size:13px}}</style></head>
<body><h1>{html.escape(title)}</h1>
<p>Capture: <code>{html.escape(verdict.capture or "(in memory)")}</code></p>
<h2 style="color:{colour}">{verdict.verdict.upper()}</h2><p>{html.escape(verdict.reason)}</p>
<p>Model {html.escape(str(verdict.model.get("name")))} (threshold {verdict.threshold:.3f}); {html.escape(timing)}</p>
<table><tr><th>id</th><th>class</th><th>score</th><th>zone</th><th>severity</th><th>area mm²</th>
<th>depth µm</th><th>why</th></tr>{rows}</table>
<div>{imgs}</div></body></html>"""
    out = Path(path)
    out.write_text(doc, encoding="utf-8")
    return out
