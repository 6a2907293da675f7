"""The decoder against analytic fringes with known truth, the noise floor, and hard cases."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

import defectkit
from defectkit.capture import GrayPattern, PhasePattern, UniformPattern
from defectkit.decoding import AMBIGUOUS, LOW_MODULATION, NO_SIGNAL, OFF_SCREEN, ORDER, SATURATED, fit_phase
from defectkit.patterns import ScreenResponse, phase_sequence
from defectkit.sensor import Sensor
from defectkit.synth.analytic import default_screen


#: A noise-free 16-bit sensor: decoding errors are the method's own.
QUIET16 = Sensor(bit_depth=16, full_well_dn=40000.0, black_dn=100.0, e_per_dn=None, read_noise_dn=0.0)


def wrap(a):
    """Phase difference modulo 2 pi into (-pi, pi]."""
    return np.angle(np.exp(1j * np.asarray(a)))


def err_px(dec, xy):
    return np.abs(dec.screen_xy - xy)


# --------------------------------------------------------------------------- accuracy

def test_noise_free_error_below_1e3_px(make_capture):
    cap, xy = make_capture(noise=False)
    dec = defectkit.decode(cap)
    assert dec.valid.all()
    assert_allclose(dec.screen_xy, xy, rtol=0, atol=1e-3)
    assert dec.info["axes"]["x"]["route"].startswith("temporal")


def test_float32_projection_costs_no_accuracy(make_capture):
    """float32 accumulation against float64 on noise-free 16-bit fringes."""
    cap, xy = make_capture(noise=False)
    d32 = defectkit.decode(cap, precision=np.float32)
    d64 = defectkit.decode(cap, precision=np.float64)
    assert_allclose(d32.screen_xy, d64.screen_xy, rtol=0, atol=2e-5)
    assert np.max(err_px(d64, xy)) < 1e-3


@pytest.mark.parametrize("n", [3, 4, 8, 16])
def test_phase_noise_reaches_floor(n):
    """RMS phase error within 10 % of sigma_I * sqrt(2/N) / B (Monte Carlo)."""
    rng = np.random.default_rng(n)
    P = 40000
    theta = rng.uniform(0, 2 * np.pi, P)
    shifts = np.arange(n) * 2 * np.pi / n
    A, B, sigma = 20000.0, 9000.0, 60.0
    X = A + B * np.cos(theta[None] + shifts[:, None]) + rng.normal(0, sigma, (n, P))
    X = np.rint(X).astype(np.uint16)
    fit = fit_phase(X, shifts)
    rms = np.sqrt(np.mean(wrap(fit.phase - theta) ** 2))
    floor = sigma * np.sqrt(2.0 / n) / B
    assert_allclose(rms, floor, rtol=0.10, atol=0)
    # The predicted sigma the decoder reports agrees with the floor too.
    assert_allclose(np.sqrt(np.median(fit.var_unit)) * sigma, floor, rtol=0.02, atol=0)


@pytest.mark.parametrize("n", [3, 4, 8, 16])
def test_decode_screen_noise_matches_prediction(make_capture, n):
    """End to end: decoded screen px error equals the reported sigma_xy (within 10 %)."""
    sensor = Sensor(bit_depth=12, full_well_dn=3000.0, black_dn=40.0, e_per_dn=2.0, read_noise_dn=2.0)
    cap, xy = make_capture(periods=(1024, 64), steps=n, sensor=sensor, h=96, w=128, rng=n)
    dec = defectkit.decode(cap)
    assert dec.valid.mean() > 0.999
    e = (dec.screen_xy - xy)[dec.valid]
    s = dec.sigma_xy[dec.valid]
    assert_allclose(np.sqrt(np.mean(e ** 2, axis=0)), np.sqrt(np.mean(s ** 2, axis=0)), rtol=0.10, atol=0)


def test_fusion_beats_finest_alone_when_coarse_is_informative(make_capture):
    """Two close periods: inverse-variance fusion lowers the error by about sqrt(2)."""
    sensor = Sensor(bit_depth=12, full_well_dn=3000.0, black_dn=40.0, e_per_dn=None, read_noise_dn=6.0)
    cap, xy = make_capture(periods=(1024, 40, 32), steps=4, sensor=sensor, h=96, w=128, rng=3)
    fused = defectkit.decode(cap, fuse=True)
    single = defectkit.decode(cap, fuse=False)
    rf = np.sqrt(np.nanmean((fused.screen_xy - xy) ** 2))
    rs = np.sqrt(np.nanmean((single.screen_xy - xy) ** 2))
    assert rf < 0.85 * rs


# --------------------------------------------------------------------------- unwrapping

def test_unwrapping_right_where_noise_allows_and_flagged_beyond(make_capture):
    sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=None, read_noise_dn=2.0)
    # Ratio 8: the coarse period's error (~0.7 px at 1024 px) is far below half of 128 px.
    cap, xy = make_capture(periods=(1024, 128), steps=4, sensor=sensor, h=96, w=128, rng=1)
    dec = defectkit.decode(cap)
    assert dec.valid.mean() > 0.999
    # No fringe-order jumps: every error within 6 predicted sigma (sigma ~0.3 px here).
    assert np.nanmax(err_px(dec, xy) / dec.sigma_xy) < 6.0
    # Ratio 512: one coarse period cannot place a 2 px fringe; every pixel is flagged, none wrong.
    cap, xy = make_capture(periods=(1024, 2.0), steps=4, sensor=sensor, h=96, w=128, rng=2,
                           supersample_xy=None)
    dec = defectkit.decode(cap)
    wrong = dec.valid & np.any(err_px(dec, xy) > 0.5, axis=-1)
    assert not wrong.any()
    assert (dec.reason == ORDER).mean() > 0.99


def test_coarsest_period_not_spanning_screen_is_ambiguous_when_temporal(make_capture):
    """``unwrap='temporal'`` never guesses an absolute order: every pixel ambiguous."""
    cap, _ = make_capture(periods=(128, 16))
    dec = defectkit.decode(cap, unwrap="temporal")
    assert not dec.valid.any()
    assert (dec.reason == AMBIGUOUS).all()
    assert "ambiguous" in dec.info["axes"]["x"]["route"]
    # The default decodes it relatively instead (spatial unwrapping), and says so.
    auto = defectkit.decode(cap)
    assert auto.info["axes"]["x"]["route"].startswith("spatial")
    assert not auto.absolute.any() and auto.info["absolute"] == {"x": False, "y": False}


@pytest.mark.parametrize("stripe_ratio", [1.0, 0.5])
@pytest.mark.parametrize("inverted", [True, False])
def test_gray_code_plus_phase(make_capture, stripe_ratio, inverted):
    """Gray code + phase, stripes equal to or half the period, blurred edges (footprint)."""
    p = 16.0
    seq = phase_sequence([p], steps=4, gray_stripe=p * stripe_ratio,
                         gray_bits=int(np.ceil(np.log2(1024 / (p * stripe_ratio)))), gray_inverted=inverted)
    h, w = 64, 96
    xy = np.stack([np.mgrid[0:h, 0:w][1] * 9.37 + 3.3, np.mgrid[0:h, 0:w][0] * 10.61 + 5.1], -1).astype(float)
    # Four sub-pixel samples per camera pixel spread over 2 screen px: edges are grey.
    offs = np.array([[-0.75, -0.75], [0.75, -0.25], [-0.25, 0.75], [0.25, 0.25]])
    sub = xy[None] + offs[:, None, None, :]
    sensor = Sensor(bit_depth=8, full_well_dn=220.0, black_dn=5.0, e_per_dn=None, read_noise_dn=1.0)
    cap, mean_xy = make_capture(sub, sequence=seq, sensor=sensor, rng=4)
    dec = defectkit.decode(cap)
    assert dec.info["axes"]["x"]["route"].startswith("gray")
    assert dec.valid.mean() > 0.995
    # No period jumps: every valid pixel within a fraction of a px of its footprint mean.
    assert np.nanmax(err_px(dec, mean_xy)) < 0.5


def test_gray_code_without_phase_gives_stripe_centres(make_capture):
    seq = [GrayPattern(type="gray", axis=a, stripe_px=8, bit=b, inverted=inv)
           for a in ("x", "y") for b in range(7) for inv in (False, True)]
    h, w = 32, 48
    xy = np.stack([np.mgrid[0:h, 0:w][1] * 16.0 + 4.0, np.mgrid[0:h, 0:w][0] * 16.0 + 4.0], -1)
    sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=None, read_noise_dn=1.0)
    cap, xy = make_capture(xy, sequence=seq, sensor=sensor, screen=default_screen((1024, 1024)))
    dec = defectkit.decode(cap)
    assert dec.valid.all()
    assert_allclose(dec.screen_xy, xy, rtol=0, atol=1e-9)


# --------------------------------------------------------------------------- hard cases

def test_low_modulation_region_is_flagged(make_capture):
    sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=None, read_noise_dn=1.5)
    h, w = 48, 64
    albedo = np.ones((h, w))
    albedo[:, :20] = 0.01        # fringe amplitude ~1 DN: below 5 sigma
    ambient = np.where(albedo < 1, 0.5, 0.0)  # but plenty of light: not "no signal"
    cap, xy = make_capture(periods=(1024, 32), steps=4, sensor=sensor, albedo=albedo, ambient=ambient)
    dec = defectkit.decode(cap)
    assert (dec.reason[:, :20] == LOW_MODULATION).mean() > 0.95
    assert dec.valid[:, 24:].mean() > 0.99
    assert np.nanmax(err_px(dec, xy)) < 1.0


def test_dark_region_is_no_signal(make_capture):
    sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=None, read_noise_dn=1.0)
    h, w = 48, 64
    albedo = np.ones((h, w))
    albedo[10:20, 10:30] = 0.0
    cap, xy = make_capture(periods=(1024, 32), steps=4, sensor=sensor, albedo=albedo)
    dec = defectkit.decode(cap)
    assert (dec.reason[10:20, 10:30] == NO_SIGNAL).all()
    assert not dec.valid[10:20, 10:30].any()
    assert np.all(np.isnan(dec.screen_xy[10:20, 10:30]))


def test_saturation_refits_and_flags(make_capture):
    """Clipped samples are left out: pixels with >= 3 good samples stay right, others flagged."""
    h, w = 48, 64
    sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=None, read_noise_dn=0.8)
    albedo = np.ones((h, w))
    albedo[:, 20:40] = 1.3      # peaks clip at 255 in one or two of 8 shifts
    albedo[:, 40:] = 20.0       # all but one or two shifts clip
    cap, xy = make_capture(periods=(1024, 32), steps=8, sensor=sensor, albedo=albedo, rng=7)
    assert (cap.frames[:, :, 20:40] == 255).any()
    dec = defectkit.decode(cap)
    assert dec.valid[:, 20:40].mean() > 0.99
    e = err_px(dec, xy)[:, 20:40]
    assert np.nanmax(e / dec.sigma_xy[:, 20:40]) < 6.0
    assert (dec.reason[:, 44:] == SATURATED).mean() > 0.9


def test_uncorrected_gamma_is_modelled(make_capture):
    """Frames shot through a gamma-2.2 screen: the response model removes the bias."""
    sensor = QUIET16
    cap, xy = make_capture(periods=(1024, 64), steps=4, sensor=sensor, noise=False,
                           screen=default_screen(gamma=2.2))
    dec = defectkit.decode(cap)
    # Fitted as a plain sinusoid the residuals are huge; give the noise so pixels stay valid.
    raw = defectkit.decode(cap, linearize=False, noise_dn=1.0)
    assert dec.info["response_model"] == "response"
    assert dec.valid.all()
    assert np.max(err_px(dec, xy)) < 2e-3
    assert np.nanmax(err_px(raw, xy)) > 20 * np.max(err_px(dec, xy))


def test_response_table_is_modelled(make_capture):
    v = np.linspace(0, 1, 17)
    table = np.stack([v, 0.02 + 0.98 * v ** 1.8], 1)
    sensor = QUIET16
    cap, xy = make_capture(periods=(1024, 64), steps=5, sensor=sensor, noise=False,
                           screen=default_screen(response=table))
    dec = defectkit.decode(cap)
    assert dec.valid.all()
    assert np.max(err_px(dec, xy)) < 2e-3


def test_off_screen_is_flagged(make_capture):
    h, w = 48, 64
    xy = np.stack([np.mgrid[0:h, 0:w][1] * 20.0 - 300.0, np.mgrid[0:h, 0:w][0] * 12.0 + 50.0], -1)
    cap, xy = make_capture(xy, periods=(2048, 64), steps=4, noise=False)
    dec = defectkit.decode(cap)
    off = xy[..., 0] < -0.5 - 1e-6
    assert (dec.reason[off & (xy[..., 0] < -5)] == OFF_SCREEN).all()
    assert dec.valid[xy[..., 0] > 5].all()


def test_non_equidistant_shifts(make_capture):
    shifts = [0.0, 1.1, 2.9, 4.0, 5.5]
    seq = phase_sequence((1024, 32), shifts=shifts)
    sensor = QUIET16
    cap, xy = make_capture(sequence=seq, sensor=sensor, noise=False)
    dec = defectkit.decode(cap)
    assert dec.valid.all()
    assert_allclose(dec.screen_xy, xy, rtol=0, atol=1e-3)


def test_dropped_sample(make_capture):
    """An 8-step sequence with one frame lost still decodes (7 unequal shifts)."""
    seq = phase_sequence((1024, 32), steps=8)
    keep = [e for i, e in enumerate(seq) if i != 11]
    sensor = QUIET16
    cap, xy = make_capture(sequence=keep, sensor=sensor, noise=False)
    dec = defectkit.decode(cap)
    assert dec.valid.all()
    assert_allclose(dec.screen_xy, xy, rtol=0, atol=1e-3)


def test_twelve_bit_data(make_capture):
    sensor = Sensor(bit_depth=12, full_well_dn=3500.0, black_dn=64.0, e_per_dn=1.5, read_noise_dn=2.0)
    cap, xy = make_capture(periods=(1024, 32), steps=4, sensor=sensor, rng=12)
    assert cap.frames.dtype == np.uint16 and cap.frames.max() <= 4095
    assert cap.meta.bit_depth == 12
    dec = defectkit.decode(cap)
    assert dec.valid.mean() > 0.999
    # Shot noise dominates (sqrt(1750 DN / 1.5 DN per e-) ~ 34 DN): compare with the prediction.
    rms = np.sqrt(np.nanmean(err_px(dec, xy) ** 2, axis=(0, 1)))
    assert_allclose(rms, np.sqrt(np.nanmean(dec.sigma_xy ** 2, axis=(0, 1))), rtol=0.15, atol=0)
    assert_allclose(np.nanmedian(dec.reflectance), np.nanmedian(cap.frames[-1] - 64) / 2 / 4031, rtol=0.05, atol=0)


def test_all_invalid_field_and_single_pixel(make_capture):
    sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=None, read_noise_dn=1.0)
    cap, _ = make_capture(periods=(1024, 32), steps=4, sensor=sensor, albedo=0.0)
    dec = defectkit.decode(cap)
    assert not dec.valid.any() and np.isnan(dec.screen_xy).all()
    cap, xy = make_capture(smooth_xy := np.array([[[300.25, 200.5]]]), periods=(1024, 32), steps=4, noise=False)
    dec = defectkit.decode(cap)
    assert dec.valid.all()
    assert_allclose(dec.screen_xy, smooth_xy, rtol=0, atol=1e-3)


def test_reason_and_fields_are_consistent(make_capture):
    sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=None, read_noise_dn=1.0)
    cap, _ = make_capture(periods=(1024, 32), steps=4, sensor=sensor)
    dec = defectkit.decode(cap)
    assert dec.screen_xy.shape == (48, 64, 2) and dec.screen_xy.dtype == np.float64
    assert dec.reason.dtype == np.uint8 and dec.valid.dtype == bool
    assert np.array_equal(dec.valid, dec.reason == 0)
    assert np.isfinite(dec.screen_xy[dec.valid]).all()
    assert np.isfinite(dec.sigma_xy[dec.valid]).all()
    # B/A of a perfect mirror on a full-contrast screen is 1.
    assert_allclose(np.nanmedian(dec.modulation), 1.0, rtol=0.02, atol=0)


def test_fit_phase_rejects_degenerate_shifts():
    with pytest.raises(ValueError):
        fit_phase(np.zeros((3, 4)), [0.0, 0.0, 0.0])


def test_response_model_falls_back_when_frames_are_sinusoidal(make_capture):
    """A station that pre-compensates its patterns: the stated response is ignored, with a note."""
    sensor = Sensor(bit_depth=16, full_well_dn=40000.0, black_dn=100.0, e_per_dn=None, read_noise_dn=3.0)
    cap, xy = make_capture(periods=(1024, 64), steps=4, sensor=sensor)
    meta = cap.meta.model_copy(update={"screen": cap.meta.screen.model_copy(update={"gamma": 2.0})})
    cap2 = defectkit.Capture(frames=cap.frames, meta=meta)
    dec = defectkit.decode(cap2)
    assert dec.info["response_model"].startswith("linear")
    assert np.nanmax(err_px(dec, xy)) < 0.05


def test_response_derivative_matches_finite_difference():
    r = ScreenResponse(gamma=2.2)
    v = np.linspace(0.05, 0.95, 19)
    assert_allclose(r.derivative(v), (r(v + 1e-6) - r(v - 1e-6)) / 2e-6, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("response, atol", [
    (ScreenResponse(gamma=2.2), 2e-7),
    # A table's knots are kinks of g: a chord across one errs by (2 pi / 8192) / 4 times
    # the slope's jump there.
    (ScreenResponse(gamma=1.0, table_v=np.linspace(0, 1, 17), table_r=0.02 + 0.98 * np.linspace(0, 1, 17) ** 1.8),
     2e-5)])
def test_phase_profile_interpolates_the_response(response, atol):
    """The Gauss-Newton fit's tabulated g(phi) against the response evaluated directly."""
    from defectkit.decoding import _profile_at

    phi = np.random.default_rng(0).uniform(-20.0, 20.0, size=(4, 5000))
    g, dg = _profile_at(response.phase_profile(), phi)
    v = 0.5 + 0.5 * np.cos(phi)
    assert_allclose(g, response(v), rtol=0, atol=atol)
    # The interpolant's slope is a chord: off the true slope by O(2 pi / 8192) of |g''|,
    # except in the chords that span a table knot (compared elsewhere).
    h = 2 * np.pi / 8192
    smooth = np.ones(phi.shape, bool)
    if response.table_v is not None:
        def seg(x):
            return np.searchsorted(response.table_v, 0.5 + 0.5 * np.cos(x))
        smooth = seg(phi - h) == seg(phi + h)
        assert smooth.mean() > 0.9
    assert_allclose(dg[smooth], (response.derivative(v) * (-0.5 * np.sin(phi)))[smooth], rtol=0, atol=2e-3)
    with pytest.raises(ValueError, match="power of two"):
        response.phase_profile(1000)


def test_chi2_median_ratio_matches_scipy_stats():
    from scipy.stats import chi2

    from defectkit.decoding import _chi2_median_ratio

    k = np.arange(1, 200)
    assert_allclose(_chi2_median_ratio(k), chi2.median(k) / k, rtol=1e-12, atol=0)


def test_uniform_only_sequence_is_refused(make_capture):
    seq = [UniformPattern(type="uniform", level=1.0)] * 3
    with pytest.raises(defectkit.CaptureError, match="sequence"):
        cap, _ = make_capture(sequence=seq, noise=False)
        defectkit.decode(cap)


def test_too_few_shifts_is_refused(make_capture):
    seq = [PhasePattern(type="phase", axis="x", period_px=1024, shift_rad=s) for s in (0.0, 2.0)]
    with pytest.raises(defectkit.CaptureError, match="at least 3"):
        cap, _ = make_capture(sequence=seq, noise=False)
        defectkit.decode(cap)
