"""One call, two renderers, chosen by what the scene needs ("model only what a scene needs").

- ``analytic``: a perfect mirror seen through a pinhole needs no Monte Carlo: exact ray
  tracing with the pixel footprint supersampled (``defectkit.synth.mirror``).
- ``mitsuba``: roughness, partial specularity (paint), thin-lens defocus and
  interreflection need light transport (``defectkit.synth.mitsuba_render``).

Truth is traced exactly at the pixel centres for both (capture-format.md): screen point,
normal and surface point of the specular path, and the defect mask.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from defectkit._errors import InputError
from defectkit.capture import FORMAT, Camera, Capture, CaptureMeta, PlanePrior, Screen, Truth
from defectkit.geometry import camera_to_screen, part_frame

from .analytic import capture_from_screen_xy
from .mirror import footprint_offsets, trace_mirror
from .scene import Scene

__all__ = ["Rendered", "choose_renderer", "render", "RENDERERS"]

RENDERERS = ("auto", "analytic", "mitsuba")


@dataclasses.dataclass(frozen=True)
class Rendered:
    """A synthesised capture and how it was made.

    Attributes
    ----------
    capture : Capture
        Frames, metadata and truth (write it with ``defectkit.write_capture``).
    renderer : str
        ``analytic`` or ``mitsuba``.
    reason : str
        Why that renderer.
    variant : str or None
        Mitsuba variant used.
    seconds : float
        Wall time of the render.
    renders : int
        Images rendered (Mitsuba) or ray sets traced (analytic).
    """

    capture: Capture
    renderer: str
    reason: str
    variant: str | None
    seconds: float
    renders: int


def choose_renderer(scene: Scene) -> tuple[str, str]:
    """The cheapest faithful renderer for ``scene`` and the reason."""
    needs = []
    if scene.material.type != "mirror":
        needs.append(f"a {scene.material.type.replace('_', ' ')} material")
    if scene.camera.model == "thin_lens":
        needs.append("thin-lens defocus")
    if needs:
        return "mitsuba", "needs light transport: " + " and ".join(needs)
    return "analytic", "a perfect mirror through a pinhole: exact tracing is the full model"


def _truth(scene, cam, scr, frame, surface):
    ext = (scene.part.size_mm[0] / 2, scene.part.size_mm[1] / 2)
    tr = trace_mirror(cam, scr, frame, surface, extent_mm=ext)
    hit = np.isfinite(tr.screen_xy).all(axis=-1)
    xy = frame.to_part(np.where(hit[..., None], tr.position, 0.0))[..., :2]
    mask = np.zeros(hit.shape, np.uint8)
    for k, d in enumerate(scene.defect_surfaces(), start=1):
        mask[hit & d.mask(xy[..., 0], xy[..., 1])] = k
    return tr, hit, xy, mask


def _screen_blocks_view(cam, scr, positions) -> float:
    """Fraction of sight rays that cross the screen rectangle before reaching the part."""
    p = positions.reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    if p.size == 0:
        return 0.0
    n = scr.R_array[:, 2]
    t = scr.t_array
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (t @ n) / (p @ n)              # ray x = lam * p meets the screen plane
    front = (lam > 0) & (lam < 1)
    if not front.any():
        return 0.0
    xy = camera_to_screen(scr, p[front] * lam[front, None])
    W, H = scr.size_px
    inside = (xy[:, 0] >= -0.5) & (xy[:, 0] <= W - 0.5) & (xy[:, 1] >= -0.5) & (xy[:, 1] <= H - 0.5)
    return float(inside.sum()) / len(p)


def _defect_list(scene):
    out = []
    for d in scene.defects:
        doc = d.model_dump(mode="json")
        out.append(doc)
    return out


def render(scene: Scene, renderer: str = "auto", *, rng=None, variant: str | None = None,
           spp: int | None = None) -> Rendered:
    """Synthesise the capture of ``scene``.

    Parameters
    ----------
    scene : Scene
    renderer : {'auto', 'analytic', 'mitsuba'}
        ``auto`` picks by :func:`choose_renderer`; ``analytic`` is refused for scenes it
        cannot model faithfully.
    rng : int or Generator, optional
        Sensor noise; default from ``scene.seed``.
    """
    if renderer not in RENDERERS:
        raise InputError("renderer", "", f"unknown renderer {renderer!r}; choose one of {', '.join(RENDERERS)}")
    if scene.screen.fill_factor is not None and scene.screen.fill_factor < 1 and choose_renderer(scene)[0] == "mitsuba":
        raise InputError("scene", "screen.fill_factor", "is modelled by the exact renderer only (a mirror through "
                                                        "a pinhole); Mitsuba's screen is a continuous emitter")
    auto, why = choose_renderer(scene)
    if renderer == "auto":
        renderer = auto
    elif renderer == "analytic" and auto != "analytic":
        raise InputError("scene", "material", f"the analytic renderer cannot model this scene ({why})")
    else:
        why = f"asked for ({why})" if renderer == auto else "asked for"
    t0 = time.perf_counter()
    station = scene.station()
    cam, scr = Camera(**station["camera"]), Screen(**station["screen"])
    frame = part_frame(PlanePrior(**station["prior"]), cam)
    surface = scene.surface()
    tr, hit, xy, mask = _truth(scene, cam, scr, frame, surface)
    if hit.mean() < 0.05:
        raise InputError("scene", "screen", f"the camera sees the screen in only {100 * hit.mean():.1f} % of its "
                                            "pixels through the part: check distances, tilt and sizes")
    blocked = _screen_blocks_view(cam, scr, tr.position)
    if blocked > 0.0:
        raise InputError("scene", "screen.distance_mm",
                         f"the screen stands in the camera's line of sight to the part ({100 * blocked:.0f} % of "
                         "the pixels): move it farther or tilt the part more")
    rng = np.random.default_rng(scene.seed if rng is None else rng)
    sensor = scene.sensor_model()
    seq = scene.pattern_sequence()
    albedo = np.where(hit, scene.albedo_map(xy), 0.0)
    truth = Truth(screen_xy=tr.screen_xy, normal=tr.normal, position=tr.position,
                  defect_mask=np.where(hit, mask, 0).astype(np.uint8), defects=tuple(_defect_list(scene)))
    if renderer == "analytic":
        v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
        centre = np.stack([u, v], -1)
        ext = (scene.part.size_mm[0] / 2, scene.part.size_mm[1] / 2)
        subs = [tr.screen_xy] if scene.supersample <= 1 else [
            trace_mirror(cam, scr, frame, surface, pixels=centre + off, extent_mm=ext).screen_xy
            for off in footprint_offsets(scene.supersample)]
        cap = capture_from_screen_xy(np.stack(subs), seq, camera=station["camera"], screen=station["screen"],
                                     sensor=sensor, albedo=albedo, prior=station["prior"], rng=rng, truth=truth,
                                     station="defectkit.synth analytic")
        return Rendered(cap, "analytic", why, None, time.perf_counter() - t0, len(subs))
    try:
        import mitsuba  # noqa: F401  (optional: the 'synth' extra, only for scenes that need it)
    except ImportError:
        raise InputError("scene", "material", f"this scene needs Mitsuba 3 ({why}): pip install 'defectkit[synth]'") \
            from None
    from .mitsuba_render import render_irradiance     # imports Mitsuba: optional, as above

    irr, var, n = render_irradiance(scene, station, surface, frame, spp=spp, seed=scene.seed, variant=variant)
    # Regions of other albedo act at the surface point each pixel sees.
    rel = np.where(hit, albedo / max(scene.material.albedo, 1e-12), 1.0)
    frames = sensor.expose(irr * rel, rng=rng)
    camd = dict(station["camera"])
    camd["radiometry"] = sensor.radiometry()
    meta = CaptureMeta.model_validate({"format": FORMAT, "bit_depth": sensor.bit_depth, "camera": camd,
                                       "screen": station["screen"], "prior": station["prior"],
                                       "sequence": [e.model_dump() for e in seq],
                                       "station": f"defectkit.synth mitsuba {var}"})
    cap = Capture(frames=frames, meta=meta, truth=truth)
    return Rendered(cap, "mitsuba", why, var, time.perf_counter() - t0, n)
