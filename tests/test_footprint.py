"""The pixel footprint at the prior's point, the scale a model's range is checked against
before anything is decoded (defectkit.checks)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from defectkit._errors import InputError
from defectkit.checks import check_camera, prior_footprint_mm
from defectkit.patterns import phase_sequence
from defectkit.sensor import Sensor
from defectkit.synth.analytic import capture_from_screen_xy, default_camera, default_screen


def _capture(prior, *, K=None, w=64, h=48):
    cam = default_camera(w, h, f_px=200.0)
    if K is not None:
        cam["K"] = K
    xy = np.full((h, w, 2), 300.0)
    return capture_from_screen_xy(xy, phase_sequence((1024,), steps=4), camera=cam, screen=default_screen(),
                                  sensor=Sensor(bit_depth=8), prior=prior, noise=False)


def test_frontal_plane_footprint_is_depth_over_focal_length():
    cap = _capture({"type": "plane", "point": [0.0, 0.0, 400.0], "normal": [0.0, 0.0, -1.0]})
    assert_allclose(prior_footprint_mm(cap), 400.0 / 200.0, rtol=1e-9, atol=0)


@pytest.mark.parametrize("tilt_deg", [20.0, 45.0])
def test_tilted_plane_footprint_is_the_geometric_mean_of_its_axes(tilt_deg):
    """A plane tilted about the camera's x axis stretches the footprint along rows by 1/cos
    (at the optical axis): the geometric mean is sqrt(1/cos) times the frontal one."""
    t = np.deg2rad(tilt_deg)
    cap = _capture({"type": "plane", "point": [0.0, 0.0, 400.0], "normal": [0.0, np.sin(t), -np.cos(t)]},
                   w=65, h=49)       # odd sizes: the prior's point projects on a pixel centre
    a = 400.0 / 200.0
    assert_allclose(prior_footprint_mm(cap), a * np.sqrt(1 / np.cos(t)), rtol=1e-4, atol=0)


def test_principal_point_off_the_sensor_names_camera_K():
    K = [[200.0, 0.0, 500.0], [0.0, 200.0, 24.0], [0.0, 0.0, 1.0]]
    cap = _capture({"type": "plane", "point": [0.0, 0.0, 400.0], "normal": [0.0, 0.0, -1.0]}, K=K)
    with pytest.raises(InputError, match="camera.K"):
        check_camera(cap)
