"""A deflectometry station's geometry: camera, screen and part placed consistently.

The camera looks along +z at a part ``distance_mm`` away; the part is tilted by
``tilt_deg`` about the camera's x axis so that its specular reflection leaves toward +y,
where the screen stands ``screen_distance_mm`` from the part, facing it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["mirror_station"]


def mirror_station(width: int = 128, height: int = 96, *, field_mm: float = 40.0, distance_mm: float = 500.0,
                   tilt_deg: float = 10.0, screen_distance_mm: float = 500.0, screen_px=(1920, 1080),
                   pitch_mm=(0.25, 0.25), gamma: float = 1.0, dist=None) -> dict:
    """Camera, screen and prior blocks of ``capture.json`` for a mirror-like part.

    Parameters
    ----------
    width, height : int
        Image size, px.
    field_mm : float
        Width of the measuring field on the part, mm (sets the focal length).
    distance_mm : float
        Camera centre to part centre along the optical axis, mm.
    tilt_deg : float
        Tilt of the part about the camera x axis (the reflection leaves at twice this).
    screen_distance_mm : float
        Part centre to screen centre along the reflected central ray, mm.
    """
    f = width * distance_mm / field_mm
    K = [[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]]
    a = np.deg2rad(tilt_deg)
    centre = np.array([0.0, 0.0, distance_mm])
    n = np.array([0.0, np.sin(a), -np.cos(a)])           # toward the camera
    s = np.array([0.0, 0.0, 1.0])
    r = s - 2 * np.dot(s, n) * n
    screen_centre = centre + screen_distance_mm * r
    z_s = -r                                               # the screen faces the part
    x_s = np.array([1.0, 0.0, 0.0]) - np.dot([1.0, 0.0, 0.0], z_s) * z_s
    x_s /= np.linalg.norm(x_s)
    y_s = np.cross(z_s, x_s)
    R = np.stack([x_s, y_s, z_s], axis=1)
    half = np.array([screen_px[0] * pitch_mm[0], screen_px[1] * pitch_mm[1], 0.0]) / 2.0
    t = screen_centre - R @ half
    camera = {"size": [width, height], "K": K}
    if dist is not None:
        camera["dist"] = list(dist)
    return {
        "camera": camera,
        "screen": {"size_px": list(screen_px), "pitch_mm": list(pitch_mm), "R": R.tolist(), "t": t.tolist(),
                   "gamma": gamma},
        "prior": {"type": "plane", "point": centre.tolist(), "normal": n.tolist()},
    }
