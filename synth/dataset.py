"""Labelled datasets of synthetic captures drawn from a configurable distribution.

``generate(out, n, seed=...)`` draws ``n`` scenes (defect types, sizes, depths, positions,
materials, textures, noise), renders each with the cheapest faithful renderer, writes one
capture folder per scene and a manifest (one JSON line per capture: scene, labels,
renderer, content hash). Item ``i``'s randomness derives from ``(seed, i)`` alone, so the
same seed gives the same bytes whatever the number of workers or their order.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
from concurrent import futures
from pathlib import Path
from typing import Annotated, Literal, Optional

import numpy as np
from pydantic import Field, field_validator, model_validator
from defectkit._errors import InputError
from defectkit._progress import progress as _progress
from defectkit._validation import StrictModel, load_document
from defectkit.io import write_capture

from .rendering import render
from .scene import Scene

__all__ = ["Distribution", "default_distribution", "sample_scene", "generate", "render_item", "load_distribution"]

Range = tuple[float, float]


class MaterialChoice(StrictModel):
    type: Literal["mirror", "rough_conductor", "paint"]
    weight: Annotated[float, Field(ge=0)] = 1.0
    alpha: Range = (0.0, 0.0)
    diffuse: Range = (0.1, 0.3)


class DefectChoice(StrictModel):
    type: Literal["dent", "bump", "crater", "pore", "inclusion", "scratch", "sag"]
    weight: Annotated[float, Field(ge=0)] = 1.0
    radius_mm: Range = (0.6, 2.0)         # sigma / rim radius; scratches: length / 4
    depth_um: Range = (2.0, 8.0)
    width_mm: Range = (0.15, 0.4)         # scratches and sags


class Distribution(StrictModel):
    """What a dataset draws from; every range is ``[low, high]`` uniform, except
    ``pixel_mm``, log-uniform.

    The camera's field is ``pixel_mm x width`` when ``pixel_mm`` (the pixel footprint on
    the part, mm) is given, ``field_mm`` otherwise. The default draws footprints over
    0.1-0.6 mm (a factor 6, stations from paint lines to whole panels), so the model
    sees its canonical feature grid (``FeatureSpec.grid_mm``) both downsampled and
    upsampled.
    """

    format: Literal["defectkit.distribution/1"] = "defectkit.distribution/1"
    width: Annotated[int, Field(ge=16, le=4096)] = 128
    height: Annotated[int, Field(ge=16, le=4096)] = 96
    field_mm: Range = (30.0, 45.0)
    pixel_mm: Optional[Range] = (0.1, 0.6)

    @field_validator("pixel_mm")
    @classmethod
    def _positive_footprints(cls, v):
        if v is not None and not (0 < v[0] <= v[1]):
            raise ValueError("must be 0 < low <= high (mm per pixel)")
        return v

    @model_validator(mode="after")
    def _one_scale(self):
        # A file that states field_mm without pixel_mm means it: the default footprint
        # range gives way. Where both are stated, pixel_mm wins (a written-out default).
        given = self.model_fields_set
        if "field_mm" in given and "pixel_mm" not in given:
            object.__setattr__(self, "pixel_mm", None)
        return self
    good_fraction: Annotated[float, Field(ge=0, le=1)] = 0.4
    max_defects: Annotated[int, Field(ge=1, le=10)] = 2
    defects: tuple[DefectChoice, ...] = (
        DefectChoice(type="dent", weight=3.0),
        DefectChoice(type="bump", weight=1.0),
        DefectChoice(type="crater", weight=1.0, radius_mm=(0.8, 2.0)),
        DefectChoice(type="pore", weight=0.5, radius_mm=(0.3, 0.8), depth_um=(3.0, 10.0)),
        DefectChoice(type="inclusion", weight=1.0, radius_mm=(0.6, 1.5)),
        DefectChoice(type="scratch", weight=2.0, radius_mm=(1.5, 4.0), depth_um=(1.0, 4.0)),
        DefectChoice(type="sag", weight=0.5, radius_mm=(2.0, 4.0), width_mm=(0.8, 1.5)),
    )
    materials: tuple[MaterialChoice, ...] = (
        MaterialChoice(type="mirror", weight=2.0),
        MaterialChoice(type="rough_conductor", weight=1.0, alpha=(0.0005, 0.002)),
        MaterialChoice(type="paint", weight=1.0, alpha=(0.0, 0.0), diffuse=(0.1, 0.3)),
    )
    shapes: tuple[Literal["plane", "sphere", "cylinder"], ...] = ("plane", "sphere", "cylinder")
    radius_mm: Range = (800.0, 3000.0)
    orange_peel_um: Range = (0.0, 0.3)
    orange_peel_mm: Range = (0.8, 2.0)
    waviness_um: Range = (0.0, 2.0)
    waviness_mm: Range = (10.0, 30.0)
    read_noise_dn: Range = (0.3, 1.5)
    full_well_dn: Range = (150.0, 230.0)
    periods_px: tuple[float, ...] = (2048.0, 256.0, 32.0)
    steps: Annotated[int, Field(ge=3, le=16)] = 4
    spp: Annotated[int, Field(ge=1, le=1024)] = 16
    supersample: Annotated[int, Field(ge=1, le=4)] = 2


def default_distribution() -> Distribution:
    """The built-in distribution (``defectkit synth --print-config`` shows it as JSON)."""
    return Distribution()


def load_distribution(path) -> Distribution:
    """Read a distribution file (JSON or YAML); errors name the file and the field."""
    return load_document(path, Distribution)


def _pick(rng, choices):
    w = np.array([c.weight for c in choices], float)
    return choices[int(rng.choice(len(choices), p=w / w.sum()))]


def _u(rng, r):
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def sample_scene(dist: Distribution, seed: int, index: int) -> Scene:
    """Scene ``index`` of the dataset with master ``seed`` (independent of every other item)."""
    rng = np.random.default_rng([int(seed), int(index)])
    if dist.pixel_mm is None:
        field = _u(rng, dist.field_mm)
    else:
        lo, hi = dist.pixel_mm
        field = float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) * dist.width
    size = (field * 1.4, field * 1.4 * dist.height / dist.width)
    shape = dist.shapes[int(rng.integers(len(dist.shapes)))]
    part = {"shape": shape, "size_mm": size, "tilt_deg": 10.0}
    if shape != "plane":
        part.update(radius_mm=_u(rng, dist.radius_mm), concave=bool(rng.random() < 0.3),
                    axis="x" if rng.random() < 0.5 else "y")
    mat = _pick(rng, dist.materials)
    material = {"type": mat.type, "alpha": _u(rng, mat.alpha), "diffuse": _u(rng, mat.diffuse)}
    if mat.type == "paint":
        material["albedo"] = 1.0
    defects = []
    if rng.random() >= dist.good_fraction:
        half_w, half_h = field / 2 * 0.8, field / 2 * dist.height / dist.width * 0.8
        for _ in range(int(rng.integers(1, dist.max_defects + 1))):
            d = _pick(rng, dist.defects)
            c = (float(rng.uniform(-half_w, half_w)), float(rng.uniform(-half_h, half_h)))
            if d.type == "scratch":
                L = _u(rng, d.radius_mm) * 2
                a = rng.uniform(0, np.pi)
                e = (np.cos(a) * L / 2, np.sin(a) * L / 2)
                defects.append({"type": "scratch", "start_mm": (c[0] - e[0], c[1] - e[1]),
                                "end_mm": (c[0] + e[0], c[1] + e[1]), "width_mm": _u(rng, d.width_mm),
                                "depth_um": _u(rng, d.depth_um)})
            elif d.type == "sag":
                defects.append({"type": "sag", "center_mm": c, "length_mm": _u(rng, d.radius_mm),
                                "width_mm": _u(rng, d.width_mm), "height_um": _u(rng, d.depth_um)})
            else:
                defects.append({"type": d.type, "center_mm": c, "radius_mm": _u(rng, d.radius_mm),
                                "depth_um": _u(rng, d.depth_um)})
    textures = []
    peel = _u(rng, dist.orange_peel_um)
    if peel > 0:
        textures.append({"type": "orange_peel", "amplitude_um": peel, "scale_mm": _u(rng, dist.orange_peel_mm),
                         "seed": int(rng.integers(2 ** 31))})
    wav = _u(rng, dist.waviness_um)
    if wav > 0:
        textures.append({"type": "waviness", "amplitude_um": wav, "scale_mm": _u(rng, dist.waviness_mm),
                         "seed": int(rng.integers(2 ** 31))})
    # A station exposes for the light the part returns: paint reflects ~4 % specularly
    # (its coat) plus a diffuse share of the whole screen (~0.16 x albedo here).
    gain = 1.0 if mat.type != "paint" else 1.0 / (0.04 + 0.16 * material["diffuse"])
    sensor = {"bit_depth": 8, "full_well_dn": _u(rng, dist.full_well_dn) * gain, "black_dn": 4.0, "e_per_dn": 40.0,
              "read_noise_dn": _u(rng, dist.read_noise_dn)}
    return Scene(camera={"width": dist.width, "height": dist.height, "field_mm": field},
                 part=part, defects=defects, textures=textures, material=material, sensor=sensor,
                 sequence={"periods_px": dist.periods_px, "steps": dist.steps}, spp=dist.spp,
                 supersample=dist.supersample, seed=int(rng.integers(2 ** 31)))


def _content_hash(folder: Path) -> str:
    h = hashlib.sha256()
    for name in ("capture.json", "frames.tif", "truth.json", "truth.npz"):
        p = folder / name
        if p.exists():
            h.update(name.encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def render_item(out: str, dist_json: str, seed: int, index: int) -> dict:
    """Render and write item ``index``; returns its manifest record (picklable for workers)."""
    dist = Distribution.model_validate_json(dist_json)
    scene = sample_scene(dist, seed, index)
    folder = Path(out) / f"{index:06d}"
    r = render(scene)
    write_capture(folder, r.capture)
    (folder / "scene.json").write_text(scene.model_dump_json(indent=1) + "\n", encoding="utf-8")
    types = sorted({d.type for d in scene.defects})
    return {"id": index, "path": folder.name, "good": not scene.defects, "defect_types": types,
            "n_defects": len(scene.defects), "material": scene.material.type, "renderer": r.renderer,
            "variant": r.variant, "seconds": round(r.seconds, 3), "sha256": _content_hash(folder),
            "scene": json.loads(scene.model_dump_json())}


def generate(out, n: int, *, seed: int = 0, dist: Optional[Distribution] = None, workers: int | None = None,
             scheduler: str | None = None, progress: bool | None = None) -> Path:
    """Render ``n`` captures into ``out`` and write ``out/manifest.jsonl``.

    Parameters
    ----------
    workers : int, optional
        Local processes (default: the CPU count).
    scheduler : str, optional
        ``dask://HOST:PORT`` runs the items on that Dask distributed scheduler instead.
    progress : bool, optional
        Progress: None or True shows a bar on a terminal and plain ``synth 12/240`` lines
        in a log (standard error not a terminal); False shows nothing.
    """
    out = Path(out)
    if (out / "manifest.jsonl").exists():
        raise InputError(str(out / "manifest.jsonl"), "", "exists already; choose another --out folder")
    if n < 1:
        raise InputError("--n", "", "must be at least 1")
    out.mkdir(parents=True, exist_ok=True)
    dist = dist or default_distribution()
    dj = dist.model_dump_json()
    (out / "distribution.json").write_text(dist.model_dump_json(indent=1) + "\n", encoding="utf-8")
    records = []
    bar = _progress(total=n, desc="synth", unit="capture", enable=progress)
    if scheduler:
        if not scheduler.startswith("dask://"):
            raise InputError("--scheduler", "", "must look like dask://HOST:PORT")
        try:
            from dask.distributed import Client, as_completed     # optional: the 'dask' extra
        except ImportError:
            raise InputError("--scheduler", "", "needs dask[distributed] installed (pip install 'defectkit[dask]')") from None
        addr = "tcp://" + scheduler[len("dask://"):]
        with Client(addr) as client:
            futs = [client.submit(render_item, str(out.resolve()), dj, seed, i, pure=False) for i in range(n)]
            for f in as_completed(futs):
                records.append(f.result())
                bar.update()
    else:
        w = workers or os.cpu_count() or 1
        if w <= 1 or n == 1:
            for i in range(n):
                records.append(render_item(str(out), dj, seed, i))
                bar.update()
        else:
            # spawn: Mitsuba / Dr.Jit state must not be forked into workers.
            with futures.ProcessPoolExecutor(max_workers=w, mp_context=mp.get_context("spawn")) as pool:
                futs = [pool.submit(render_item, str(out), dj, seed, i) for i in range(n)]
                for f in futures.as_completed(futs):
                    records.append(f.result())
                    bar.update()
    bar.close()
    records.sort(key=lambda r: r["id"])
    tmp = out / ".manifest.jsonl.part"
    with tmp.open("w", encoding="utf-8") as fh:
        for r in records:
            fh.write(json.dumps(r, sort_keys=True) + "\n")
    os.replace(tmp, out / "manifest.jsonl")
    return out
