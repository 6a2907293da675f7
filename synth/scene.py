"""Scene descriptions for synthesis (pydantic, ``extra="forbid"``, JSON or YAML).

A scene is a station (camera, screen, distances), a part (nominal shape, size, tilt),
defects and good-surface textures in physical units, a material, an EMVA 1288 sensor and
the pattern sequence. Every field has a unit in its name or docstring; errors name the
file and the field.
"""

from __future__ import annotations

from typing import Annotated, Literal, Optional, Union

import numpy as np
from pydantic import Field, model_validator

from defectkit._errors import InputError
from defectkit._validation import StrictModel, load_document
from defectkit.patterns import phase_sequence
from defectkit.sensor import Sensor

from . import defects as D
from .station import mirror_station
from .surfaces import Cylinder, HeightMap, Plane, Sphere

__all__ = ["Scene", "load_scene", "CameraSpec", "ScreenSpec", "PartSpec", "MaterialSpec", "SensorSpec",
           "SequenceSpec", "DEFECT_TYPES"]

Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Fin = Annotated[float, Field(allow_inf_nan=False)]


class CameraSpec(StrictModel):
    """Pinhole or thin-lens camera looking at the part centre."""

    width: Annotated[int, Field(ge=1, le=8192)] = 128
    height: Annotated[int, Field(ge=1, le=8192)] = 96
    field_mm: Pos = 40.0
    distance_mm: Pos = 500.0
    model: Literal["pinhole", "thin_lens"] = "pinhole"
    aperture_radius_mm: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0
    focus_distance_mm: Optional[Pos] = None   # default: focused on the part

    @model_validator(mode="after")
    def _lens(self):
        if self.model == "thin_lens" and self.aperture_radius_mm <= 0:
            raise ValueError("aperture_radius_mm: a thin lens needs a positive aperture")
        return self


class ScreenSpec(StrictModel):
    size_px: tuple[Annotated[int, Field(ge=2)], Annotated[int, Field(ge=2)]] = (1920, 1080)
    pitch_mm: tuple[Pos, Pos] = (0.25, 0.25)
    distance_mm: Pos = 500.0
    gamma: Pos = 1.0
    response: Optional[list[tuple[Fin, Fin]]] = None
    fill_factor: Optional[Annotated[float, Field(gt=0, le=1)]] = None


class PartSpec(StrictModel):
    """Nominal shape: plane, sphere, cylinder, or a free-form ``heightmap`` (a ``.npy`` grid
    of heights in mm, ``heightmap_spacing_mm`` apart, centred on the part frame)."""

    shape: Literal["plane", "sphere", "cylinder", "heightmap"] = "plane"
    radius_mm: Optional[Pos] = None
    heightmap: Optional[str] = None
    heightmap_spacing_mm: Optional[tuple[Pos, Pos]] = None
    concave: bool = False
    axis: Literal["x", "y"] = "y"
    size_mm: tuple[Pos, Pos] = (60.0, 45.0)
    tilt_deg: Fin = 10.0

    @model_validator(mode="after")
    def _radius(self):
        if self.shape in ("sphere", "cylinder") and self.radius_mm is None:
            raise ValueError(f"radius_mm: a {self.shape} needs its radius")
        if self.shape == "heightmap" and (self.heightmap is None or self.heightmap_spacing_mm is None):
            raise ValueError("heightmap: a free-form part needs heightmap (a .npy file) and heightmap_spacing_mm")
        return self


class _DefectBase(StrictModel):
    center_mm: tuple[Fin, Fin] = (0.0, 0.0)


class DentSpec(_DefectBase):
    type: Literal["dent", "bump", "crater", "pore", "inclusion"]
    radius_mm: Pos
    depth_um: Pos


class ScratchSpec(StrictModel):
    type: Literal["scratch"]
    start_mm: tuple[Fin, Fin]
    end_mm: tuple[Fin, Fin]
    width_mm: Pos
    depth_um: Pos


class SagSpec(_DefectBase):
    type: Literal["sag"]
    length_mm: Pos
    width_mm: Pos
    height_um: Pos
    direction: tuple[Fin, Fin] = (0.0, -1.0)


Defect = Annotated[Union[DentSpec, ScratchSpec, SagSpec], Field(discriminator="type")]
DEFECT_TYPES = ("dent", "bump", "crater", "pore", "inclusion", "scratch", "sag")


class TextureSpec(StrictModel):
    type: Literal["waviness", "orange_peel"]
    amplitude_um: Pos                      # waviness amplitude, or orange-peel RMS
    scale_mm: Pos                          # waviness wavelength, or orange-peel correlation length
    seed: int = 0


class Region(StrictModel):
    """A disc of different specular albedo (a matte or glossy spot)."""

    center_mm: tuple[Fin, Fin]
    radius_mm: Pos
    albedo: Annotated[float, Field(ge=0, le=1)]


class MaterialSpec(StrictModel):
    """``mirror``: perfect specular; ``rough_conductor``: GGX microfacets of roughness
    ``alpha``; ``paint``: a dielectric coat (ior 1.5) over a diffuse base of albedo
    ``diffuse``, smooth or with coat roughness ``alpha`` (the seed's specular + diffuse mix)."""

    type: Literal["mirror", "rough_conductor", "paint"] = "mirror"
    alpha: Annotated[float, Field(ge=0, le=0.5)] = 0.0
    diffuse: Annotated[float, Field(ge=0, le=1)] = 0.2
    albedo: Annotated[float, Field(ge=0, le=1)] = 1.0
    regions: tuple[Region, ...] = ()

    @model_validator(mode="after")
    def _alpha(self):
        if self.type == "rough_conductor" and self.alpha <= 0:
            raise ValueError("alpha: a rough conductor needs alpha > 0")
        return self


class SensorSpec(StrictModel):
    bit_depth: Literal[8, 10, 12, 14, 16] = 8
    full_well_dn: Pos = 200.0
    black_dn: Annotated[float, Field(ge=0)] = 4.0
    e_per_dn: Optional[Pos] = 40.0
    read_noise_dn: Annotated[float, Field(ge=0)] = 0.5
    saturation_dn: Optional[Pos] = None


class SequenceSpec(StrictModel):
    periods_px: tuple[Pos, ...] = (2048.0, 256.0, 32.0)
    steps: Annotated[int, Field(ge=3, le=64)] = 4
    axes: tuple[Literal["x", "y"], ...] = ("x", "y")
    gray_stripe_px: Optional[Pos] = None
    gray_bits: Annotated[int, Field(ge=0, le=16)] = 0
    uniform: bool = True


class Scene(StrictModel):
    """Everything a synthetic capture needs."""

    format: Literal["defectkit.scene/1"] = "defectkit.scene/1"
    camera: CameraSpec = CameraSpec()
    screen: ScreenSpec = ScreenSpec()
    part: PartSpec = PartSpec()
    defects: tuple[Defect, ...] = ()
    textures: tuple[TextureSpec, ...] = ()
    material: MaterialSpec = MaterialSpec()
    sensor: SensorSpec = SensorSpec()
    sequence: SequenceSpec = SequenceSpec()
    supersample: Annotated[int, Field(ge=1, le=8)] = 2
    spp: Annotated[int, Field(ge=1, le=4096)] = 16
    seed: int = 0

    # ------------------------------------------------------------------ builders
    def station(self) -> dict:
        """``camera``, ``screen`` and ``prior`` blocks of ``capture.json``."""
        c, s, p = self.camera, self.screen, self.part
        st = mirror_station(c.width, c.height, field_mm=c.field_mm, distance_mm=c.distance_mm, tilt_deg=p.tilt_deg,
                            screen_distance_mm=s.distance_mm, screen_px=s.size_px, pitch_mm=s.pitch_mm,
                            gamma=s.gamma)
        if s.response is not None:
            st["screen"]["response"] = [list(r) for r in s.response]
        if s.fill_factor is not None:
            st["screen"]["fill_factor"] = s.fill_factor
        return st

    def nominal(self):
        p = self.part
        if p.shape == "plane":
            return Plane()
        if p.shape == "sphere":
            return Sphere(p.radius_mm, concave=p.concave)
        if p.shape == "heightmap":
            try:
                grid = np.load(p.heightmap, allow_pickle=False)
                return HeightMap(grid, p.heightmap_spacing_mm)
            except FileNotFoundError:
                raise InputError(p.heightmap, "", "no such file (part.heightmap)") from None
            except ValueError as exc:
                raise InputError(p.heightmap, "", str(exc)) from None
        return Cylinder(p.radius_mm, axis=p.axis, concave=p.concave)

    def defect_surfaces(self) -> list:
        out = []
        for d in self.defects:
            if d.type == "scratch":
                out.append(D.Scratch(d.start_mm, d.end_mm, d.width_mm, d.depth_um))
            elif d.type == "sag":
                out.append(D.Sag(d.center_mm, d.length_mm, d.width_mm, d.height_um, d.direction))
            else:
                cls = {"dent": D.Dent, "bump": D.Bump, "crater": D.Crater, "pore": D.Pore,
                       "inclusion": D.Inclusion}[d.type]
                out.append(cls(d.center_mm, d.radius_mm, d.depth_um))
        return out

    def texture_surfaces(self) -> list:
        out = []
        for t in self.textures:
            if t.type == "waviness":
                out.append(D.Waviness(t.amplitude_um, t.scale_mm, rng=t.seed))
            else:
                out.append(D.OrangePeel(t.amplitude_um, t.scale_mm, rng=t.seed))
        return out

    def surface(self):
        s = self.nominal()
        for extra in self.texture_surfaces() + self.defect_surfaces():
            s = s + extra
        return s

    def pattern_sequence(self) -> list:
        q = self.sequence
        return phase_sequence(q.periods_px, steps=q.steps, axes=q.axes, gray_stripe=q.gray_stripe_px,
                              gray_bits=q.gray_bits, uniform=q.uniform)

    def sensor_model(self):
        s = self.sensor
        return Sensor(bit_depth=s.bit_depth, full_well_dn=s.full_well_dn, black_dn=s.black_dn, e_per_dn=s.e_per_dn,
                      read_noise_dn=s.read_noise_dn, saturation_dn=s.saturation_dn)

    def albedo_map(self, xy_part) -> np.ndarray:
        """Specular albedo per pixel from the material and its regions."""
        a = np.full(xy_part.shape[:-1], self.material.albedo)
        for r in self.material.regions:
            inside = np.hypot(xy_part[..., 0] - r.center_mm[0], xy_part[..., 1] - r.center_mm[1]) <= r.radius_mm
            a = np.where(inside, r.albedo, a)
        return a


def load_scene(path=None, *, text: str | None = None, source: str = "scene") -> Scene:
    """Read a scene from a JSON or YAML file (or text); errors name the file and the field."""
    return load_document(path, Scene, source=str(path) if path is not None else source, text=text,
                         skip=DEFECT_TYPES)
