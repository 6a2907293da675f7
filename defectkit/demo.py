"""``defectkit demo``: the main job on the built-in default, in well under a minute.

Two parts are synthesised with the exact mirror renderer (a painted-metal-like panel with
orange peel; one of them dented), written as capture folders, inspected with the shipped
model and a demo zones file (a visible class-A centre, a class-C border that tolerates
small defects), and reported as verdict JSON and HTML.
"""

from __future__ import annotations

import json
from pathlib import Path

from ._errors import InputError
from .inspection import inspect, verdict_json
from .io import write_capture
from .report import write_report
from .synth import Scene, render
from .zones import ZonesFile

__all__ = ["run_demo", "DEMO_ZONES"]

DEMO_ZONES = {
    "format": "defectkit.zones/1",
    "zones": [
        {"name": "visible centre", "class": "A",
         "polygon_mm": [[-14.0, -10.0], [14.0, -10.0], [14.0, 10.0], [-14.0, 10.0]],
         "rules": {"max_area_mm2": 0.0, "max_depth_um": 0.0}},
    ],
    "default": {"name": "border", "class": "C", "rules": {"max_area_mm2": 4.0, "max_depth_um": 3.0}},
}


def _scene(defects, seed):
    return Scene.model_validate({
        "camera": {"width": 128, "height": 96, "field_mm": 36.0},
        "part": {"shape": "sphere", "radius_mm": 2000.0, "size_mm": [50.0, 38.0]},
        "textures": [{"type": "orange_peel", "amplitude_um": 0.1, "scale_mm": 1.2, "seed": 4}],
        "sensor": {"bit_depth": 8, "full_well_dn": 200.0, "read_noise_dn": 0.8},
        "defects": defects, "seed": seed})


def run_demo(out) -> dict:
    out = Path(out)
    if (out / "good" / "capture.json").exists() or (out / "dented" / "capture.json").exists():
        raise InputError(str(out), "", "holds an earlier demo; choose another --out folder or remove it")
    out.mkdir(parents=True, exist_ok=True)
    zones_path = out / "zones.json"
    zones_path.write_text(json.dumps(DEMO_ZONES, indent=1) + "\n", encoding="utf-8")
    zones = ZonesFile.model_validate(DEMO_ZONES)
    parts = {"good": [], "dented": [{"type": "dent", "center_mm": [4.0, 3.0], "radius_mm": 1.2, "depth_um": 4.0}]}
    results = {}
    for i, (name, defects) in enumerate(parts.items()):
        r = render(_scene(defects, seed=10 + i))
        write_capture(out / name, r.capture)
        v = inspect(out / name, zones=zones)
        (out / f"{name}.verdict.json").write_text(verdict_json(v) + "\n", encoding="utf-8")
        write_report(v, out / f"{name}.report.html", title=f"defectkit demo: {name} part")
        results[name] = v
    return results
