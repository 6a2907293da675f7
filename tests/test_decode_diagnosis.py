"""Diagnoses that name the input mistake, each tested with the exact mistake; quirks pass."""

from __future__ import annotations

import numpy as np
import pytest

import defectkit
from defectkit.capture import Capture, PhasePattern, UniformPattern
from defectkit.decoding import prior_screen_xy
from defectkit.patterns import phase_sequence
from defectkit.sensor import Sensor
from defectkit.synth.analytic import capture_from_screen_xy, default_camera, default_screen

SENSOR = Sensor(bit_depth=8, full_well_dn=220.0, black_dn=5.0, e_per_dn=20.0, read_noise_dn=1.0)
PRIOR = {"type": "plane", "point": [0.0, 0.0, 100.0], "normal": [0.0, 0.0, -1.0]}


def station(h=48, w=64):
    """A plane mirror at the prior: camera, screen and truth that agree with each other."""
    cam = default_camera(w, h, f_px=400.0)
    scr = default_screen((1024, 768))
    probe = capture_from_screen_xy(np.zeros((h, w, 2)), phase_sequence((1024,), steps=3), camera=cam, screen=scr,
                                   sensor=SENSOR, prior=PRIOR, noise=False)
    xy = prior_screen_xy(probe.meta.camera, probe.meta.screen, probe.meta.prior)
    assert np.isfinite(xy).all() and (xy >= 0).all() and (xy[..., 0] < 1024).all() and (xy[..., 1] < 768).all()
    return cam, scr, xy


def make(seq, *, rng=0, h=48, w=64):
    cam, scr, xy = station(h, w)
    return capture_from_screen_xy(xy, seq, camera=cam, screen=scr, sensor=SENSOR, prior=PRIOR, rng=rng), xy


SEQ = phase_sequence((1024, 128, 16), steps=4)


def with_frames(cap, frames):
    return Capture(frames=np.ascontiguousarray(frames), meta=cap.meta)


def test_consistent_capture_passes():
    cap, xy = make(SEQ)
    dec = defectkit.decode(cap)
    assert dec.valid.mean() > 0.99
    assert np.nanmax(np.abs(dec.screen_xy - xy)) < 0.5


def test_swapped_uniform_references():
    cap, _ = make(SEQ)
    f = cap.frames.copy()
    f[[-2, -1]] = f[[-1, -2]]
    with pytest.raises(defectkit.CaptureError, match="white and black references are swapped"):
        defectkit.decode(with_frames(cap, f))


def test_phase_frames_out_of_order_names_the_order():
    cap, _ = make(SEQ)
    f = cap.frames.copy()
    # axis x, period 128 px: frames 4..7 shown in the order 4, 6, 5, 7
    f[[5, 6]] = f[[6, 5]]
    with pytest.raises(defectkit.CaptureError, match=r"period 128 px do not follow the stated phase shifts.*"
                                                     r"order of frames \[4, 6, 5, 7\]"):
        defectkit.decode(with_frames(cap, f))


def test_frames_sorted_as_text():
    """PNG names frame_0 ... frame_25 read in text order (frame_1, frame_10, frame_11, ...)."""
    cap, _ = make(SEQ)
    n = cap.frames.shape[0]
    names = [f"frame_{i}.png" for i in range(n)]
    text = sorted(names)
    order = [names.index(s) for s in text]
    meta = cap.meta.model_copy(update={"frames": text})
    bad = Capture(frames=np.ascontiguousarray(cap.frames[order]), meta=meta)
    with pytest.raises(defectkit.CaptureError, match="sorted as text"):
        defectkit.decode(bad)


def test_one_period_with_reversed_shifts():
    seq = [PhasePattern(type="phase", axis=e.axis, period_px=e.period_px,
                        shift_rad=-e.shift_rad if e.period_px == 16.0 and e.axis == "y" else e.shift_rad)
           if isinstance(e, PhasePattern) else e for e in SEQ]
    shown, _ = make(seq)                         # the screen showed reversed shifts ...
    cap = Capture(frames=shown.frames, meta=make(SEQ)[0].meta)    # ... the sequence states them forward
    with pytest.raises(defectkit.CaptureError, match="axis y period 16 px runs against period 128 px.*reversed"):
        defectkit.decode(cap)


def test_whole_axis_reversed_against_the_geometry():
    seq = [PhasePattern(type="phase", axis=e.axis, period_px=e.period_px,
                        shift_rad=-e.shift_rad if e.axis == "x" else e.shift_rad)
           if isinstance(e, PhasePattern) else e for e in SEQ]
    shown, _ = make(seq)
    cap = Capture(frames=shown.frames, meta=make(SEQ)[0].meta)
    with pytest.raises(defectkit.CaptureError, match="screen x runs against the calibrated geometry"):
        defectkit.decode(cap)


def test_x_and_y_blocks_swapped():
    cap, _ = make(SEQ)
    f = cap.frames.copy()
    nx = 12                                      # 3 periods x 4 shifts per axis
    f[:nx], f[nx:2 * nx] = cap.frames[nx:2 * nx], cap.frames[:nx]
    with pytest.raises(defectkit.CaptureError, match="x and y blocks are swapped"):
        defectkit.decode(with_frames(cap, f))


# ----------------------------------------------------------------------------- quirks pass

def test_frame_brighter_than_its_repeat_and_a_repeated_shift_pass():
    """8 frames per period with shift 0 shown twice; the repeat is 10 DN brighter (flicker)."""
    shifts = list(np.arange(7) * 2 * np.pi / 7) + [0.0]
    seq = phase_sequence((1024, 128, 16), shifts=shifts)
    cap, xy = make(seq, rng=3)
    f = cap.frames.astype(np.int32)
    for i, e in enumerate(seq):
        if isinstance(e, PhasePattern) and i % 8 == 7:
            f[i] = np.minimum(f[i] + 10, 255)
    dec = defectkit.decode(with_frames(cap, f.astype(np.uint8)))
    assert dec.valid.mean() > 0.97
    err = np.abs(dec.screen_xy - xy)[dec.valid]
    assert np.percentile(err, 99) < 1.0


def test_quarter_second_harmonic_passes_the_order_check():
    cam, scr, xy = station()
    scr = dict(scr, gamma=2.0)
    cap = capture_from_screen_xy(xy, SEQ, camera=cam, screen=scr, sensor=SENSOR, prior=PRIOR, rng=4)
    meta = cap.meta.model_copy(update={"screen": cap.meta.screen.model_copy(update={"gamma": 1.0})})
    dec = defectkit.decode(Capture(frames=cap.frames, meta=meta))
    assert dec.valid.mean() > 0.97
    assert dec.info["response_warning"].startswith("stated gamma 1 does not fit")


def test_uniform_frames_only_at_level_one_pass():
    seq = phase_sequence((1024, 128, 16), steps=4, uniform=False) + [UniformPattern(type="uniform", level=1.0)]
    cap, _ = make(seq)
    assert defectkit.decode(cap).valid.mean() > 0.99


def test_a_period_that_aliases_between_pixels_is_not_called_reversed():
    """A camera pixel that sees about 7 screen px: the 8 px period steps ~5.6 rad from pixel
    to pixel, so its spatial gradient wraps and points backwards. Temporal decoding does
    not mind; the direction check must not call its shifts reversed (it did)."""
    h, w = 48, 64
    cam = default_camera(w, h, f_px=140.0)
    scr = default_screen((1024, 768))
    probe = capture_from_screen_xy(np.zeros((h, w, 2)), phase_sequence((1024,), steps=3), camera=cam, screen=scr,
                                   sensor=SENSOR, prior=PRIOR, noise=False)
    xy = prior_screen_xy(probe.meta.camera, probe.meta.screen, probe.meta.prior)
    step = np.median(np.hypot(*np.gradient(xy[..., 0], axis=(1, 0))))
    assert 6.5 < step < 7.5                      # screen px per camera px: the 8 px period aliases
    cap = capture_from_screen_xy(xy, phase_sequence((1024, 64, 8), steps=4), camera=cam, screen=scr, sensor=SENSOR,
                                 prior=PRIOR, rng=0)
    dec = defectkit.decode(cap)
    assert dec.valid.mean() > 0.99
    np.testing.assert_allclose(dec.screen_xy[dec.valid], xy[dec.valid], rtol=0, atol=0.5)


@pytest.mark.parametrize("dist", [None, [-0.2, 0.05, 0.001, -0.002, 0.01]])
def test_band_prior_points_equal_the_whole_field_prediction(dist):
    """The direction check's prior screen points, formed on the bands' pixels only, are the
    whole field's ``prior_screen_xy`` at those pixels (the formulation it replaced), with
    and without lens distortion."""
    from defectkit._diagnosis import _bands, _prior_screen_at

    cam, scr, _ = station(60, 80)
    if dist is not None:
        cam = dict(cam, dist=dist)
    probe = capture_from_screen_xy(np.zeros((60, 80, 2)), phase_sequence((1024,), steps=3), camera=cam, screen=scr,
                                   sensor=SENSOR, prior=PRIOR, noise=False)
    whole = prior_screen_xy(probe.meta.camera, probe.meta.screen, probe.meta.prior).reshape(-1, 2)
    for idx in (_bands(60, 80)[0], np.array([0, 79, 4799, 1234]), np.arange(4800)):
        np.testing.assert_array_equal(_prior_screen_at(probe.meta.camera, probe.meta.screen, probe.meta.prior, idx),
                                      whole[idx])
    with pytest.raises(IndexError):
        _prior_screen_at(probe.meta.camera, probe.meta.screen, probe.meta.prior, np.array([4800]))
