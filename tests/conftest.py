"""Shared fixtures: analytic captures with known truth, the shared data folder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from defectkit.patterns import phase_sequence
from defectkit.sensor import Sensor
from defectkit.synth.analytic import capture_from_screen_xy, default_camera, default_screen

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    path = SHARED / "data"
    if not path.is_dir():
        pytest.skip(f"shared data not found at {path}")
    return path


def smooth_screen_xy(h: int, w: int, *, x0=100.0, y0=80.0, sx=None, sy=None) -> np.ndarray:
    """A smooth, non-linear map camera px -> screen px (a gently curved mirror) that stays
    on the default 1024 x 768 screen."""
    sx = min(12.3, 800.0 / max(w, 1)) if sx is None else sx
    sy = min(11.1, 600.0 / max(h, 1)) if sy is None else sy
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([x0 + sx * u + 0.01 * u * v, y0 + sy * v + 0.02 * u * u / max(w, 1)], axis=-1)


@pytest.fixture
def make_capture():
    """Build an in-memory capture from screen coordinates with a chosen sensor."""

    def _make(screen_xy=None, *, periods=(1024, 128, 16), steps=8, sequence=None, h=48, w=64,
              sensor=None, rng=0, noise=True, screen=None, **kwargs):
        xy = smooth_screen_xy(h, w) if screen_xy is None else screen_xy
        hh, ww = xy.shape[-3], xy.shape[-2]
        seq = phase_sequence(periods, steps=steps) if sequence is None else sequence
        sensor = sensor or Sensor(bit_depth=16, full_well_dn=40000.0, black_dn=100.0, e_per_dn=None,
                                  read_noise_dn=0.0)
        cap = capture_from_screen_xy(xy, seq, camera=default_camera(ww, hh), screen=screen or default_screen(),
                                     sensor=sensor, rng=rng, noise=noise, **kwargs)
        return cap, (xy if xy.ndim == 3 else xy.mean(axis=0))

    return _make


@pytest.fixture(scope="session")
def tile_column_edges():
    """A function: the camera columns where the default model's tiles begin on a capture
    (its 0.3 mm feature grid carried to the camera), for tests whose truth is tile-aligned."""
    import defectkit
    from defectkit.features._canonical import tile_layout

    def edges(capture, tile_px: int = 16):
        fm = defectkit.inspect(capture).extras["features"]
        _, _, _, boxes = tile_layout(fm.grid, tile_px)
        return np.unique(boxes[:, 0])

    return edges
