"""Captures from known screen coordinates: the exact forward model of the decoder.

Given what each camera pixel sees on the screen (``screen_xy``, for example from the exact
mirror ray tracer), the screen response and an EMVA 1288 sensor, this produces the frames
a station would record. The camera pixel's footprint is integrated by supersampling, so
fringes near the camera's Nyquist limit and Gray-code edges blur as they do in a camera.
"""

from __future__ import annotations

import numpy as np

from ..capture import FORMAT, Camera, Capture, CaptureMeta, PlanePrior, PointPrior, Screen, Truth
from ..geometry import part_frame
from ..patterns import ScreenResponse, screen_radiance
from ..sensor import Sensor
from .mirror import footprint_offsets, trace_mirror

__all__ = ["capture_from_screen_xy", "default_camera", "default_screen"]


def default_camera(width: int = 64, height: int = 48, *, f_px: float | None = None) -> dict:
    """A pinhole camera block (``capture.json`` ``camera``) with the principal point centred."""
    f = float(f_px if f_px is not None else 2.0 * max(width, height))
    return {"size": [width, height], "K": [[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]]}


def default_screen(size_px=(1024, 768), pitch_mm=(0.25, 0.25), *, gamma: float = 1.0,
                   R=None, t=(-128.0, -96.0, -50.0), response=None) -> dict:
    """A screen block; by default facing the camera's direction from 50 mm behind it."""
    out = {"size_px": list(size_px), "pitch_mm": list(pitch_mm),
           "R": [list(r) for r in (np.eye(3) if R is None else np.asarray(R))],
           "t": list(t), "gamma": gamma}
    if response is not None:
        out["response"] = [list(map(float, row)) for row in response]
    return out


def capture_from_screen_xy(screen_xy, sequence, *, camera: dict, screen: dict, sensor: Sensor,
                           albedo=1.0, ambient=0.0, prior=None, rng=None, noise: bool = True,
                           supersample_xy=None, pixelated: bool = False, truth: Truth | None = None,
                           station: str | None = None) -> Capture:
    """Frames for known screen coordinates, as an in-memory :class:`Capture`.

    Parameters
    ----------
    screen_xy : (H, W, 2) or (S, H, W, 2) array
        Screen px seen by each camera pixel; with a leading axis, several sub-pixel samples
        of each pixel's footprint that are averaged (``supersample_xy``). NaN: sees nothing.
    sequence : list
        Pattern entries (``defectkit.patterns.phase_sequence``).
    camera, screen : dict
        ``capture.json`` blocks; radiometry is filled from ``sensor``.
    sensor : Sensor
        EMVA 1288 model turning relative irradiance into DN.
    albedo : float or (H, W) array
        Specular reflectance per pixel (1 = perfect mirror).
    ambient : float or (H, W) array
        Irradiance that does not come from the screen pattern (diffuse light, stray light).
    """
    xy = np.asarray(screen_xy, dtype=np.float64)
    samples = xy[None] if xy.ndim == 3 else xy
    cam = dict(camera)
    cam["radiometry"] = sensor.radiometry()
    meta = CaptureMeta.model_validate({
        "format": FORMAT, "bit_depth": sensor.bit_depth, "camera": cam, "screen": screen,
        "prior": prior, "sequence": [e.model_dump() for e in sequence], "station": station,
    })
    response = ScreenResponse.from_screen(meta.screen)
    irr = np.zeros((len(sequence),) + samples.shape[1:3])
    ff = meta.screen.fill_factor
    for s in samples:
        r = screen_radiance(meta.sequence, s, response, pixelated=pixelated, fill_factor=ff)
        irr += np.nan_to_num(r, nan=0.0)
    irr /= len(samples)
    irr = irr * np.asarray(albedo, dtype=np.float64) + np.asarray(ambient, dtype=np.float64)
    frames = sensor.expose(irr, rng=rng, noise=noise)
    return Capture(frames=frames, meta=meta, truth=truth)


def render_mirror(station: dict, surface, sequence, *, sensor: Sensor, supersample: int = 2, albedo=1.0,
                  ambient=0.0, extent_mm=None, rng=None, noise: bool = True, defects=(), defect_mask=None,
                  station_name: str | None = None) -> Capture:
    """A perfect mirror in sharp focus through a pinhole: exact tracing, then the sensor.

    Parameters
    ----------
    station : dict
        ``camera``, ``screen`` and ``prior`` blocks (``defectkit.synth.station``).
    surface : Surface
        Part-frame height field (``defectkit.synth.surfaces``).
    sequence : list
        Pattern entries.
    supersample : int
        ``n x n`` rays per pixel footprint; the frames average them, the truth is traced at
        the pixel centre (capture-format.md).
    """
    cam = Camera(**station["camera"])
    scr = Screen(**station["screen"])
    pr = station["prior"]
    prior = (PlanePrior if pr["type"] == "plane" else PointPrior)(**pr)
    frame = part_frame(prior, cam)
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    centre = np.stack([u, v], axis=-1)
    truth_trace = trace_mirror(cam, scr, frame, surface, extent_mm=extent_mm)
    subs = [truth_trace.screen_xy] if supersample <= 1 else [
        trace_mirror(cam, scr, frame, surface, pixels=centre + off, extent_mm=extent_mm).screen_xy
        for off in footprint_offsets(supersample)]
    h, w = cam.height, cam.width
    mask = np.zeros((h, w), np.uint8) if defect_mask is None else np.asarray(defect_mask, np.uint8)
    nan = ~np.isfinite(truth_trace.screen_xy).all(axis=-1)
    truth = Truth(screen_xy=truth_trace.screen_xy, normal=truth_trace.normal, position=truth_trace.position,
                  defect_mask=np.where(nan, 0, mask).astype(np.uint8), defects=tuple(defects))
    return capture_from_screen_xy(np.stack(subs), sequence, camera=station["camera"], screen=station["screen"],
                                  sensor=sensor, albedo=albedo, ambient=ambient, prior=pr, rng=rng, noise=noise,
                                  truth=truth, station=station_name)
