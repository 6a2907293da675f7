"""A self-contained HTML report of one inspection, for the operator and the engineer.

At the top, what an operator takes in at a glance: PASS, FAIL or ERROR in large type, and for
each rejected defect where (zone, part-frame mm) and what (class, area, depth). Below, the
pictures an engineer works from, with part-frame mm axes (or a pixel-footprint scale bar)
and a scale bar:

- the part (reflectance) with the zones drawn and named and each defect outlined;
- the mean curvature in 1/m with the same outlines, on a fixed symmetric range of four
  robust sigmas of the part's texture outside the defects (not stretched to the defect);
- the score map on a fixed 0..2x threshold scale, calm below the threshold (marked on its
  colour bar), red above, so a passing part looks like one;
- B/A (0..1) and the decoded screen coordinates;

then the defects' table and the provenance (model, hashes, versions, times) as a table.

An ``error`` verdict carries no pictures of its own (inspection stopped early); given the
``capture``, the report decodes it and shows what there is (B/A, reason codes, the part
image, heights with the best-fit plane removed where normals can be computed).

Figures are drawn with matplotlib on their own ``Figure`` and Agg canvas, never through
pyplot, and embedded as base64 PNG, so the file travels alone. Offline code: the inline
path never imports it, and the slim inline install has no matplotlib (``defectkit inspect
--report`` says which pip command adds it).
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

import numpy as np

from . import _figures as F

__all__ = ["write_report"]

_COLOUR = {"pass": "#1a7f37", "fail": "#cf222e", "error": "#9a6700"}


def _png64(fig) -> str:
    return base64.b64encode(F.png_bytes(fig)).decode("ascii")


def _map(title, grid, img, *, defects=(), zones=None, names=(), note="", **kw):
    fig = F.new_figure(4.6, 3.7)
    ax = fig.add_subplot()
    _, cb = F.draw_map(ax, grid, img, fig=fig, **{k: v for k, v in kw.items() if k != "threshold"})
    if kw.get("threshold") is not None and cb is not None:
        cb.ax.axhline(kw["threshold"], color="black", lw=2)
        cb.ax.text(1.6, kw["threshold"], "threshold", transform=cb.ax.get_yaxis_transform(), fontsize=6,
                   va="center", rotation=90)
    if zones is not None:
        F.zones_overlay(ax, grid, zones, names)
    for d in defects:
        col = "#d00000" if d.get("severity") == "reject" else "#ff8c00"
        F.outline_box(ax, grid, d["bbox_px"], col, f"{d['id']} {d['class']}")
    ax.set_title(title, fontsize=8)
    return _png64(fig), note


def _panel(title, img, cmap="viridis", overlay=None, zones=None, defects=(), symmetric=False):
    """One map in pixel axes as base64 PNG (the earlier helper, kept for callers and tests)."""
    img = np.asarray(img, float)
    kw = {}
    if symmetric and np.isfinite(img).any():
        v = float(np.nanpercentile(np.abs(img), 99))
        kw = {"vmin": -v, "vmax": v}
    return _map(title, F.grid_for(img.shape), img, cmap=cmap, defects=defects, zones=zones, **kw)[0]


def _defect_line(d) -> str:
    where = f"zone {html.escape(str(d.get('zone')))}"
    if d.get("centroid_mm") is not None:
        x, y = d["centroid_mm"]
        where += f" at x {F.sig(x)} mm, y {F.sig(y)} mm"
    what = [html.escape(str(d["class"]))]
    what.append(F.area_text(d.get("area_mm2")))
    if d.get("depth_um") is not None:
        what.append(f"{F.sig(d['depth_um'])} µm deep")
    if d.get("length_mm") is not None:
        what.append(f"{F.length_text(d['length_mm'])} long")
    return f"<b>{', '.join(what)}</b> — {where}"


def _flatten(d, prefix=""):
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            yield from _flatten(v, key + ".")
        else:
            yield key, v


def _value(v) -> str:
    if isinstance(v, float):
        return F.sig(v, 4)
    if isinstance(v, (list, tuple)):
        return ", ".join(_value(x) for x in v)
    return "–" if v is None else str(v)


def _error_extras(capture):
    """What an early-stopped inspection can still show: decode, the part, heights."""
    from .decoding import decode
    from .io import read_capture

    out = {}
    try:
        cap = capture if hasattr(capture, "frames") else read_capture(capture)
    except Exception:  # noqa: BLE001 - an unreadable capture: the report says so in words
        return out
    out["capture"] = cap
    try:
        out["decoded"] = decode(cap)
    except Exception:  # noqa: BLE001
        out["frame"] = np.asarray(cap.frames[-1], float)
        return out
    try:
        from .geometry import normals_from_decoded

        out["normals"] = normals_from_decoded(cap, out["decoded"])
    except Exception:  # noqa: BLE001 - e.g. the geometry that stopped the inspection
        pass
    return out


def _pictures(verdict, ex):
    dec, nf, fm = ex.get("decoded"), ex.get("normals"), ex.get("features")
    part = ex.get("part")
    cap = ex.get("capture")
    xy = None
    if nf is not None:
        xy = nf.frame.to_part(nf.position)[..., :2]
        valid = nf.valid
    elif cap is not None:
        try:
            from .geometry import intersect_plane, part_frame, sight_rays

            fr = part_frame(cap.prior, cap.camera)
            xy = fr.to_part(intersect_plane(sight_rays(cap.camera), fr.origin, fr.normal))[..., :2]
        except Exception:  # noqa: BLE001 - no usable prior: pixel axes
            xy = None
        valid = dec.valid if dec is not None else None
    else:
        valid = None
    shape = (dec.valid.shape if dec is not None else verdict.score_map.shape if verdict.score_map is not None
             else ex["frame"].shape if "frame" in ex else None)
    if shape is None:
        return []
    fp = float(verdict.provenance.get("pixel_footprint_mm", float("nan")) or float("nan"))
    grid = F.grid_for(shape, xy, valid if valid is not None and valid.any() else None, fp)
    zl = ex.get("zone_label")
    names = [z.name for z in ex.get("zones", [])]
    defects = verdict.defects
    out = []
    if dec is not None:
        r = dec.reflectance
        top = float(np.nanpercentile(r, 99.5)) if np.isfinite(r).any() else 1.0
        title = "part (reflectance): zones and defects" if verdict.verdict != "error" else "part (reflectance)"
        out.append(_map(title, grid, r, cmap="gray", vmin=0, vmax=max(1.3 * top, 1e-6),
                        label="fraction of full scale", defects=defects, zones=zl, names=names))
    elif "frame" in ex:
        out.append(_map("last frame (DN): the capture did not decode", grid, ex["frame"], cmap="gray", label="DN"))
    if fm is not None:
        key = next((k for k in fm.raw if k.startswith("curv_s")), None)
        if key:
            c = fm.on_camera(key, raw=True) * 1e3   # 1/mm -> 1/m, on the camera pixels
            good = np.isfinite(c) & (part if part is not None else True)
            for d in defects:
                u0, v0, u1, v1 = d["bbox_px"]
                good[v0:v1 + 1, u0:u1 + 1] = False
            med = float(np.median(c[good])) if good.any() else 0.0
            half = F.robust_symmetric(c, good, k=4.0)
            sm = key[6:]
            sm = "unsmoothed" if float(sm or 0) == 0 else f"smoothed {sm} mm"
            out.append(_map(f"mean curvature (1/m, {sm}): range ±4 σ of the texture",
                            grid, c, cmap="coolwarm", vmin=med - half, vmax=med + half, label="1/m",
                            defects=defects, zones=zl, names=names))
    if verdict.score_map is not None and np.isfinite(verdict.threshold):
        thr = float(verdict.threshold)
        out.append(_map("score (0..2x threshold; red = above it)", grid, verdict.score_map, cmap=F.score_cmap(),
                        vmin=0.0, vmax=2 * thr, threshold=thr, label="score", defects=defects))
    if dec is not None:
        fig = F.new_figure(4.6, 3.7)
        ax = fig.add_subplot()
        F.reason_map(ax, grid, dec.reason, fig)
        ax.set_title(f"decode reason codes ({F.sig(100 * dec.valid.mean())} % valid)", fontsize=8)
        out.append((_png64(fig), ""))
        out.append(_map("B/A (finest period, lower axis)", grid, F.nan_reduce(np.nanmin, dec.modulation),
                        cmap="magma", vmin=0.0, vmax=1.0, label="B/A"))
    if nf is not None and verdict.verdict == "error" and nf.valid.sum() > 3:
        from .reconstruct import remove_form

        try:
            fit = remove_form(nf.height, nf.valid, xy, "plane")
            um = fit.residual * 1e3
            half = max(float(np.nanpercentile(np.abs(um[nf.valid]), 99)), 1e-9)
            out.append(_map(f"height, best-fit plane removed (µm; RMS {F.length_text(fit.rms_mm)})", grid, um,
                            cmap="RdBu_r", vmin=-half, vmax=half, label="µm"))
        except Exception:  # noqa: BLE001
            pass
    if dec is not None:
        for k, axis in ((0, "x"), (1, "y")):
            out.append(_map(f"decoded screen {axis} (screen px)", grid, dec.screen_xy[..., k], label="screen px"))
    return [p for p, _ in out]


def write_report(verdict, path, *, title: str = "defectkit inspection", capture=None) -> Path:
    """Write ``path`` (.html) for a :class:`~defectkit.inspection.Verdict`.

    Parameters
    ----------
    verdict : Verdict
    path : path
    title : str
    capture : Capture or path, optional
        The inspected capture. Used only where the verdict carries no pictures of its own
        (an ``error`` stops before them): it is decoded here, so the report still shows
        B/A, the reason codes and the part.
    """
    ex = dict(verdict.extras or {})
    if ex.get("decoded") is None and capture is not None:
        ex.update(_error_extras(capture))
    panels = _pictures(verdict, ex)
    v = verdict.verdict
    colour = _COLOUR.get(v, "black")
    rejected = [d for d in verdict.defects if d.get("severity") == "reject"]
    tolerated = [d for d in verdict.defects if d.get("severity") != "reject"]
    if v == "fail":
        summary = "".join(f"<li>{_defect_line(d)}</li>" for d in rejected)
        summary = f"<ul class=big>{summary}</ul>"
    elif v == "pass":
        summary = "<p class=big>No defect rejected.</p>"
    else:
        cat = f" ({html.escape(verdict.category)})" if verdict.category else ""
        summary = f"<p class=big>Not judged{cat}: {html.escape(verdict.reason)}</p>"
    if tolerated:
        summary += "<p>Tolerated by their zones:</p><ul>" + "".join(f"<li>{_defect_line(d)}</li>" for d in tolerated) \
            + "</ul>"
    jf = verdict.judged_fraction
    facts = [f"score {F.sig(verdict.score)} against threshold {F.sig(verdict.threshold)}" if np.isfinite(verdict.score)
             else "", f"{F.sig(100 * jf)} % of the part judged" if jf is not None else ""]
    facts = " · ".join(f for f in facts if f)
    rows = "".join(
        "<tr>" + "".join(f"<td>{html.escape(x)}</td>" for x in (
            str(d["id"]), str(d["class"]), str(d.get("zone", "")), d.get("severity", ""),
            "–" if d.get("centroid_mm") is None else f"{F.sig(d['centroid_mm'][0])}, {F.sig(d['centroid_mm'][1])}",
            F.area_text(d.get("area_mm2")), F.sig(d.get("depth_um")), F.sig(d.get("score")),
            d.get("why", ""))) + "</tr>"
        for d in verdict.defects)
    table = ("<h3>Defects</h3><table><tr><th>id</th><th>class</th><th>zone</th><th>severity</th>"
             "<th>position x, y (mm)</th><th>area</th><th>depth (µm)</th><th>score</th><th>why</th></tr>"
             f"{rows}</table>") if verdict.defects else ""
    zrows = "".join(f"<tr><td>{html.escape(str(z['name']))}</td><td>{html.escape(str(z['class']))}</td>"
                    f"<td>{html.escape(z['verdict'])}</td>"
                    f"<td>{'–' if z.get('judged_fraction') is None else F.sig(100 * z['judged_fraction']) + ' %'}"
                    f"</td><td>{', '.join(map(str, z['defects'])) or '–'}</td></tr>" for z in verdict.zones)
    ztable = ("<h3>Zones</h3><table><tr><th>zone</th><th>class</th><th>verdict</th><th>judged</th><th>defects</th>"
              f"</tr>{zrows}</table>") if verdict.zones else ""
    prov = {"capture": verdict.capture or "(in memory)", "model.name": verdict.model.get("name"),
            "model.sha256": verdict.model.get("sha256"), "threshold": verdict.threshold}
    prov.update(dict(_flatten(verdict.provenance)))
    try:
        from importlib import metadata

        for dist in ("numpy", "scipy", "opencv-python-headless", "opencv-python", "onnxruntime", "pydantic",
                     "matplotlib"):
            try:
                prov.setdefault(f"versions.{dist}", metadata.version(dist))
            except metadata.PackageNotFoundError:
                pass
    except ImportError:  # pragma: no cover
        pass
    ptable = "".join(f"<tr><th>{html.escape(k)}</th><td><code>{html.escape(_value(x))}</code></td></tr>"
                     for k, x in prov.items())
    timing = " · ".join(f"{k} {F.sig(x, 2)} ms" for k, x in verdict.timing_ms.items())
    imgs = "".join(f'<img alt="panel {i}" src="data:image/png;base64,{p}">' for i, p in enumerate(panels))
    part_id = verdict.provenance.get("part_id")
    head = f"Part {html.escape(str(part_id))} · " if part_id else ""
    when = verdict.provenance.get("captured_at") or verdict.provenance.get("time", "")
    doc = f"""<!DOCTYPE html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;margin:1.5em;color:#1f2328}}img{{margin:4px;border:1px solid #ddd}}
.banner{{background:{colour};color:white;padding:0.4em 0.8em;border-radius:6px}}
.banner h1{{font-size:64px;margin:0}}.big{{font-size:20px}}
table{{border-collapse:collapse;margin:0.5em 0}}td,th{{border:1px solid #ccc;padding:3px 8px;font-size:13px;
text-align:left}}code{{word-break:break-all}}</style></head>
<body><p>{html.escape(title)} · {head}{html.escape(str(when))}</p>
<div class="banner"><h1 id="verdict">{v.upper()}</h1></div>
<div id="summary">{summary}<p>{html.escape(facts)}</p></div>
<div>{imgs}</div>
{table}{ztable}
<h3>Provenance</h3><table id="provenance">{ptable}</table>
<p style="font-size:12px">Timing: {html.escape(timing)}</p></body></html>"""
    out = Path(path)
    out.write_text(doc, encoding="utf-8")
    return out
