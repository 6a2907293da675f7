"""Independent cases against a textbook decoder: rough surfaces, wrong gamma, low modulation,
single frequency, blanked Gray bit, a coarse period more precise than the finest.

The frames are synthesised here from the capture-format formulas (not by the project's
synthesiser), with effects the decoder does not model: a diffuse lobe that blurs and shifts
the coarse periods, a screen gamma other than the stated one, ambient light. The bar
(issue 18): coverage >= 0.97 where the textbook decoder reads, RMS <= 1.02x the textbook's
over the pixels both read, fringe-order errors (more than half the finest period) <= 1e-4.

``benchmarks/bench_decode_cases.py`` runs the same cases at a larger size and tabulates them.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

import defectkit
from defectkit.capture import Capture, GrayPattern, PhasePattern, UniformPattern
from defectkit.patterns import displayed_value, phase_sequence
from defectkit.sensor import Sensor
from defectkit.synth.analytic import capture_from_screen_xy, default_camera, default_screen

TWO_PI = 2 * np.pi
wrap = lambda a: np.angle(np.exp(1j * np.asarray(a)))


# ----------------------------------------------------------------------------- textbook decoder

def textbook_decode(frames, sequence):
    """Least-squares phase per period, ``rint`` unwrapping coarse to fine, the finest kept.

    About 30 lines, the way a textbook writes it (no checks beyond the arithmetic).
    Returns screen px (H, W, 2), NaN for an axis without phase frames.
    """
    F, H, W = frames.shape
    X = frames.reshape(F, -1).astype(np.float64)
    out = np.full((H * W, 2), np.nan)
    for j, axis in enumerate("xy"):
        groups = {}
        for i, e in enumerate(sequence):
            if isinstance(e, PhasePattern) and e.axis == axis:
                groups.setdefault(e.period_px, []).append((i, e.shift_rad))
        c = None
        for p in sorted(groups, reverse=True):
            idx = [i for i, _ in groups[p]]
            d = np.array([s for _, s in groups[p]])
            D = np.stack([np.ones_like(d), np.cos(d), -np.sin(d)], 1)
            coef = np.linalg.lstsq(D, X[idx], rcond=None)[0]
            cw = np.mod(np.arctan2(coef[2], coef[1]), TWO_PI) * p / TWO_PI
            c = cw if c is None else cw + np.rint((c - cw) / p) * p
        if c is not None:
            out[:, j] = c
    return out.reshape(H, W, 2)


# ----------------------------------------------------------------------------- frame synthesis

def field_xy(h, w, sx=None, sy=None, x0=120.0, y0=90.0):
    """A gently curved mirror's screen coordinates (default 1024 x 768 screen)."""
    sx = min(7.0, 560.0 / w) if sx is None else sx
    sy = min(6.0, 384.0 / h) if sy is None else sy
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([x0 + sx * u + 0.004 * u * v, y0 + sy * v + 0.01 * u * u / max(w, 1)], -1)


def synth(xy, sequence, *, sensor, gamma=1.0, stated_gamma=None, albedo=1.0, ambient=0.0, diffuse=0.0,
          lobe_shift=0.0, lobe_width=30.0, amp=None, rng=0, radiometry=True, screen_size=(1024, 768)):
    """Frames from the capture-format formulas, with effects the decoder does not model.

    - ``gamma``: the screen's true response ``v ** gamma``; ``stated_gamma`` goes into the
      capture (default: the true one).
    - ``diffuse``, ``lobe_shift``, ``lobe_width``: a diffuse lobe of weight ``diffuse``
      (relative to the specular 1 - diffuse), centred ``lobe_shift`` screen px (scalar or
      (H, W) per axis pair) off the specular point, Gaussian of sigma ``lobe_width`` px: a
      phase pattern seen through it keeps ``exp(-(2 pi w / p)^2 / 2)`` of its amplitude and
      is shifted by the lobe's offset; a coarse period is biased, a fine one is not.
    - ``amp``: {period: factor} scaling the fringe amplitude of single periods.
    """
    xy = np.asarray(xy, dtype=np.float64)
    h, w = xy.shape[:2]
    screen = default_screen(screen_size, gamma=gamma if stated_gamma is None else stated_gamma)
    cap0 = capture_from_screen_xy(np.full((1, 1, 2), 1.0), sequence, camera=default_camera(1, 1), screen=screen,
                                  sensor=sensor, noise=False)
    shift = np.broadcast_to(np.asarray(lobe_shift, dtype=np.float64), (h, w, 2)) if np.ndim(lobe_shift) else \
        np.full((h, w, 2), float(lobe_shift))
    irr = []
    for e in sequence:
        if isinstance(e, PhasePattern):
            c = xy[..., 0 if e.axis == "x" else 1]
            m = 1.0 if amp is None else amp.get(e.period_px, 1.0)
            spec = (0.5 + 0.5 * m * np.cos(TWO_PI * c / e.period_px + e.shift_rad)) ** gamma
            cd = c + shift[..., 0 if e.axis == "x" else 1]
            att = np.exp(-0.5 * (TWO_PI * lobe_width / e.period_px) ** 2)
            diff = 0.5 + 0.5 * m * att * np.cos(TWO_PI * cd / e.period_px + e.shift_rad)
            irr.append((1 - diffuse) * spec + diffuse * diff)
        elif isinstance(e, UniformPattern):
            irr.append(np.full((h, w), e.level ** gamma))
        else:
            irr.append(displayed_value(e, xy) ** gamma)
    irr = np.stack(irr) * np.asarray(albedo, dtype=np.float64) + np.asarray(ambient, dtype=np.float64)
    frames = sensor.expose(irr, rng=rng)
    cam = cap0.meta.camera.model_copy(update={"size": (w, h), "K": tuple(map(tuple, default_camera(w, h)["K"]))})
    meta = cap0.meta.model_copy(update={"camera": cam})
    if not radiometry:
        meta = meta.model_copy(update={"camera": meta.camera.model_copy(update={"radiometry": None})})
    return Capture(frames=frames, meta=meta)


def score(dec_xy, valid, tb_xy, truth, finest):
    """coverage where the textbook reads, RMS ratio over both, order-error rate (per axis pooled)."""
    e_tb = np.abs(tb_xy - truth)
    tb_reads = np.all(e_tb < finest / 2, axis=-1)
    e = np.abs(dec_xy - truth)
    ok = valid & np.all(np.isfinite(dec_xy), axis=-1)
    coverage = float(ok[tb_reads].mean()) if tb_reads.any() else float("nan")
    both = ok & tb_reads
    rms = float(np.sqrt(np.mean(e[both] ** 2))) if both.any() else float("nan")
    rms_tb = float(np.sqrt(np.mean(e_tb[both] ** 2))) if both.any() else float("nan")
    order_err = float(np.mean(np.any(e[ok] > finest / 2, axis=-1))) if ok.any() else 0.0
    return {"coverage": coverage, "rms": rms, "rms_tb": rms_tb, "ratio": rms / rms_tb, "order_err": order_err,
            "tb_reads": float(tb_reads.mean())}


SENSOR8 = Sensor(bit_depth=8, full_well_dn=220.0, black_dn=5.0, e_per_dn=20.0, read_noise_dn=1.0)


def assert_bar(s, *, ratio=1.02):
    assert s["coverage"] >= 0.97, s
    assert s["ratio"] <= ratio, s
    assert s["order_err"] <= 1e-4, s


# ----------------------------------------------------------------------------- rough surfaces

def paint_case(h=64, w=80, *, diffuse=0.6, bias_frac=0.25, rng=0, radiometry=True):
    """A diffuse lobe biasing the coarse period by up to ``bias_frac`` of the next period.

    Periods 1024, 128, 16 px, 8 steps. The lobe's offset grows over the field, so the bias
    is smooth but not constant; it is sized from the phase formula so the 1024 px period
    is off by ``bias_frac * 128`` px at the far edge.
    """
    xy = field_xy(h, w)
    seq = phase_sequence((1024, 128, 16), steps=8)
    u = np.mgrid[0:h, 0:w][1] / max(w - 1, 1)
    # Bias of a coarse period ~ diffuse share of the lobe's offset (attenuation ~1 at 1024 px).
    target = bias_frac * 128.0
    mu = target / diffuse * u
    shift = np.stack([mu, 0.6 * mu], -1)
    cap = synth(xy, seq, sensor=SENSOR8, diffuse=diffuse, lobe_shift=shift, lobe_width=40.0, rng=rng,
                radiometry=radiometry)
    return cap, xy, 16.0


@pytest.mark.parametrize("bias_frac", [0.1, 0.25])
@pytest.mark.parametrize("radiometry", [True, False])
def test_paint_bias_on_coarse_periods(bias_frac, radiometry):
    cap, xy, pf = paint_case(bias_frac=bias_frac, radiometry=radiometry)
    dec = defectkit.decode(cap)
    tb = textbook_decode(cap.frames, cap.sequence)
    s = score(dec.screen_xy, dec.valid, tb, xy, pf)
    assert s["tb_reads"] > 0.99, s
    assert_bar(s)
    # The smooth offset between periods is measured and reported, not flagged.
    comp = dec.info["axes"]["x"]["periods_compared"]
    off = comp["reference - 16"]["offset_p5_p95_px"]
    assert off[1] > 0.5 * bias_frac * 128 * 0.8, comp
    assert not np.any(dec.reason == 4)


# ----------------------------------------------------------------------------- screen response

@pytest.mark.parametrize("steps", [4, 8])
@pytest.mark.parametrize("gamma", [1.8, 2.2, 2.6])
def test_stated_gamma_one_on_a_nonlinear_screen(gamma, steps):
    """True gamma 1.8-2.6 stated as 1.0, no radiometry: detected, fitted, decoded, said in one line."""
    xy = field_xy(48, 64)
    seq = phase_sequence((1024, 64), steps=steps)
    cap = synth(xy, seq, sensor=SENSOR8, gamma=gamma, stated_gamma=1.0, radiometry=False, rng=1)
    dec = defectkit.decode(cap)
    tb = textbook_decode(cap.frames, cap.sequence)
    s = score(dec.screen_xy, dec.valid, tb, xy, 64.0)
    assert_bar(s)
    assert_allclose(dec.info["response"]["fitted_gamma"], gamma, rtol=0.06, atol=0.0)
    warn = dec.info["response_warning"]
    assert warn.startswith("stated gamma 1 does not fit the frames; fitted ") and "\n" not in warn
    # The noise estimate is not inflated by the harmonics: at most the frames' own noise
    # (measured from a second exposure of the same scene).
    again = synth(xy, seq, sensor=SENSOR8, gamma=gamma, stated_gamma=1.0, radiometry=False, rng=11)
    true = np.sqrt(np.mean((cap.frames.astype(float) - again.frames) ** 2) / 2)
    assert np.median(dec.noise_dn[dec.valid]) <= 1.1 * true
    if steps == 8:          # plain sinusoids (harmonic-insensitive): sigma_xy is honest
        e = (dec.screen_xy - xy)[dec.valid]
        ratio = np.sqrt(np.mean(e ** 2)) / np.sqrt(np.mean(dec.sigma_xy[dec.valid] ** 2))
        assert 1 / 1.5 <= ratio <= 1.5, ratio


def test_quarter_second_harmonic_is_a_quirk_not_an_error():
    """A real station's uncorrected display, 2nd harmonic 25 % of the fundamental (gamma 2)."""
    xy = field_xy(48, 64)
    seq = phase_sequence((1024, 64), steps=8)
    cap = synth(xy, seq, sensor=SENSOR8, gamma=2.0, stated_gamma=1.0, radiometry=False, rng=2)
    dec = defectkit.decode(cap)
    assert dec.valid.mean() > 0.99
    assert_allclose(dec.info["response"]["harmonic_ratio"], 0.25, rtol=0, atol=0.03)


# ----------------------------------------------------------------------------- low modulation

@pytest.mark.parametrize("ba", [0.03, 0.05, 0.1])
def test_low_modulation_decodes_with_honest_sigma(ba):
    """B/A 0.03-0.1 by ambient light; 8 steps, period ratio 4; the noise is known (radiometry)."""
    xy = field_xy(64, 80)
    seq = phase_sequence((1024, 256, 64, 16), steps=8)
    sensor = Sensor(bit_depth=12, full_well_dn=3000.0, black_dn=40.0, e_per_dn=4.0, read_noise_dn=2.0)
    albedo = 2 * ba / (1 + ba) * 0.6     # B / A = albedo/2 / (albedo/2 + ambient)
    ambient = 0.6 - albedo / 2
    cap = synth(xy, seq, sensor=sensor, albedo=albedo, ambient=ambient, rng=3)
    dec = defectkit.decode(cap)
    tb = textbook_decode(cap.frames, cap.sequence)
    s = score(dec.screen_xy, dec.valid, tb, xy, 16.0)
    assert_bar(s)
    assert_allclose(np.nanmedian(dec.modulation), ba, rtol=0.15, atol=0)
    e = (dec.screen_xy - xy)[dec.valid]
    sig = dec.sigma_xy[dec.valid]
    ratio = np.sqrt(np.mean(e ** 2)) / np.sqrt(np.mean(sig ** 2))
    assert 1 / 1.5 <= ratio <= 1.5, ratio


def test_coarse_period_more_precise_than_finest_is_fused_near_optimum():
    """B/A 0.05 at the finest period, 0.95 at the coarser ones: inverse-variance optimum."""
    xy = field_xy(64, 80)
    seq = phase_sequence((1024, 40, 32), steps=8)
    sensor = Sensor(bit_depth=12, full_well_dn=3000.0, black_dn=40.0, e_per_dn=4.0, read_noise_dn=2.0)
    amp = {32.0: 0.05 / 0.95}
    cap = synth(xy, seq, sensor=sensor, albedo=0.95, ambient=0.0, amp=amp, rng=4)
    dec = defectkit.decode(cap)
    tb = textbook_decode(cap.frames, cap.sequence)
    s = score(dec.screen_xy, dec.valid, tb, xy, 32.0)
    assert s["coverage"] >= 0.97 and s["order_err"] <= 1e-4, s
    # The optimum from the decoder's own per-period predictions is checked against the
    # analytic one: sigma_phi = sigma_I sqrt(2/N) / B per period, fused by inverse variance.
    A = 0.95 * 0.5 * 3000.0
    sig_i = np.sqrt(A / 4.0 + 4.0 + 1 / 12)
    inv = 0.0
    for p, m in ((1024, 1.0), (40, 1.0), (32, 0.05 / 0.95)):
        B = 0.95 * 0.5 * m * 3000.0
        inv += 1.0 / (sig_i * np.sqrt(2 / 8) / B * p / TWO_PI) ** 2
    optimum = np.sqrt(1.0 / inv)
    assert s["rms"] <= 1.10 * optimum, (s, optimum)
    assert s["ratio"] < 0.5, s


# ----------------------------------------------------------------------------- single frequency

@pytest.mark.parametrize("steps", [8, 16])
def test_single_frequency_relative_decode(steps):
    """One 20 px period, no Gray code: spatial unwrapping, offset from the reference pixel."""
    h, w = 48, 64
    xy = field_xy(h, w, sx=2.5, sy=2.2, x0=300.0, y0=250.0)
    seq = phase_sequence((20,), steps=steps)
    cap = synth(xy, seq, sensor=SENSOR8, rng=5)
    dec = defectkit.decode(cap, reference=(32, 24, *xy[24, 32]))
    assert not dec.absolute.any()
    ax = dec.info["axes"]["x"]
    assert ax["route"].startswith("spatial") and ax["offset_source"] == "reference"
    tb = textbook_decode(cap.frames, cap.sequence)       # wrapped phase only: one period
    from skimage.restoration import unwrap_phase
    base = np.empty_like(tb)
    for j in range(2):
        un = unwrap_phase(tb[..., j] * TWO_PI / 20.0) * 20.0 / TWO_PI
        base[..., j] = un + np.rint(np.median(xy[..., j] - un) / 20.0) * 20.0
    s = score(dec.screen_xy, dec.valid, base, xy, 20.0)
    assert_bar(s)


def test_single_frequency_offset_from_the_prior():
    """Without a reference the whole-period offset comes from the prior plane's prediction."""
    from defectkit.decoding import prior_screen_xy

    h, w = 40, 56
    sensor = SENSOR8
    seq = phase_sequence((20,), steps=8)
    cam = default_camera(w, h, f_px=400.0)
    scr = default_screen((1024, 768), t=(-128.0, -96.0, -50.0))
    prior = {"type": "plane", "point": [0.0, 0.0, 100.0], "normal": [0.0, 0.0, -1.0]}
    meta_cap = capture_from_screen_xy(np.zeros((h, w, 2)), seq, camera=cam, screen=scr, sensor=sensor, prior=prior,
                                      noise=False)
    xy = prior_screen_xy(meta_cap.meta.camera, meta_cap.meta.screen, meta_cap.meta.prior)
    assert np.isfinite(xy).all()
    cap = capture_from_screen_xy(xy, seq, camera=cam, screen=scr, sensor=sensor, prior=prior, rng=6)
    dec = defectkit.decode(cap)
    assert dec.info["axes"]["x"]["offset_source"] == "prior"
    assert dec.valid.mean() > 0.97
    err = np.abs(dec.screen_xy - xy)[dec.valid]
    assert np.max(err) < 1.0


# ----------------------------------------------------------------------------- Gray code

def blanked_gray_bit_case(h, w, bit, block):
    """Gray + one 16 px period whose x bit ``bit`` (and its inverse) is mid-grey over
    ``block`` (row, column slices): (capture, true screen xy, period). The benchmark uses it too."""
    p = 16.0
    seq = phase_sequence([p], steps=4, gray_stripe=p, gray_bits=7)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    xy = np.stack([20 + u * (900.0 / w), 30 + v * (700.0 / h)], -1)
    sensor = Sensor(bit_depth=8, full_well_dn=220.0, black_dn=5.0, e_per_dn=None, read_noise_dn=1.0)
    cap = capture_from_screen_xy(xy, seq, camera=default_camera(w, h), screen=default_screen(), sensor=sensor, rng=7)
    frames = cap.frames.copy()
    for i, e in enumerate(seq):
        if isinstance(e, GrayPattern) and e.axis == "x" and e.bit == bit:
            frames[(i, *block)] = 115
    return Capture(frames=frames, meta=cap.meta), xy, p


@pytest.mark.parametrize("bit", [1, 4])
def test_blanked_gray_bit_is_never_valid_and_wrong(bit):
    """One Gray bit (and its inverse) blanked to mid-grey over a block: no pixel valid and wrong."""
    h, w = 64, 80
    cap, xy, p = blanked_gray_bit_case(h, w, bit, (slice(12, 52), slice(12, 68)))
    dec = defectkit.decode(cap)
    err = np.abs(dec.screen_xy - xy)
    assert not np.any(dec.valid & np.any(err > p / 2, axis=-1))
    outside = np.ones((h, w), bool)
    outside[12:52, 12:68] = False
    assert dec.valid[outside].mean() > 0.97          # outside the block it still decodes
    assert (dec.reason[14:50, 14:66] == 4).mean() > 0.5


# ----------------------------------------------------------------------------- a real station

def test_sofast_fusion_never_worse_than_the_finest(shared_data):
    """OpenCSP's SOFAST capture: fused p99 to the peer <= finest-only p99 + 0.005 px, median <= 0.02."""
    folder = shared_data / "sofast-facet"
    cap = defectkit.read_capture(folder)
    expected = np.load(folder / "expected.npz")
    mask = expected["mask"].astype(bool)
    fused = defectkit.decode(cap)
    finest = defectkit.decode(cap, fuse=False)
    out = {}
    for name, dec in (("fused", fused), ("finest", finest)):
        both = mask & dec.valid
        err = np.abs(dec.screen_xy[both] - expected["screen_xy"][both])
        out[name] = (np.median(err, axis=0), np.percentile(err, 99, axis=0))
        assert dec.valid[mask].mean() >= 0.98
    assert np.all(out["fused"][1] <= out["finest"][1] + 0.005), out
    assert np.all(out["fused"][0] <= 0.02), out
    tb = textbook_decode(cap.frames, cap.sequence)
    both = mask & fused.valid
    assert np.median(np.abs(tb[both] - expected["screen_xy"][both])) < 0.03


def test_relative_decode_regions_offsets_and_reason_7():
    """Two regions split by a dark band: each gets its offset from the prior; a small island is reason 7."""
    from defectkit.decoding import SPATIAL, prior_screen_xy

    h, w = 48, 64
    cam = default_camera(w, h, f_px=400.0)
    scr = default_screen((1024, 768))
    prior = {"type": "plane", "point": [0.0, 0.0, 100.0], "normal": [0.0, 0.0, -1.0]}
    seq = phase_sequence((20,), steps=8)
    probe = capture_from_screen_xy(np.zeros((h, w, 2)), seq, camera=cam, screen=scr, sensor=SENSOR8, prior=prior,
                                   noise=False)
    xy = prior_screen_xy(probe.meta.camera, probe.meta.screen, probe.meta.prior)
    albedo = np.ones((h, w))
    albedo[:, 30:34] = 0.0                     # a dark band: two regions
    albedo[4:16, 40:52] = 0.0                  # a dark ring around a 6 x 6 island
    albedo[7:13, 43:49] = 1.0
    cap = capture_from_screen_xy(xy, seq, camera=cam, screen=scr, sensor=SENSOR8, prior=prior, albedo=albedo, rng=8)
    dec = defectkit.decode(cap)
    ax = dec.info["axes"]["x"]
    assert ax["offset_source"] == "prior" and ax["regions"] >= 2
    assert (dec.reason[8:12, 44:48] == SPATIAL).all()
    err = np.abs(dec.screen_xy - xy)[dec.valid]
    assert dec.valid[:, :28].mean() > 0.97 and dec.valid[:, 36:].mean() > 0.8
    assert_allclose(err.max(), 0.0, rtol=0, atol=0.5)
    out = dec.arrays()
    assert out["absolute"].dtype == bool and out["absolute"].shape == (2,) and not out["absolute"].any()


def test_cli_decode_prints_the_response_warning_and_takes_unwrap(tmp_path):
    from typer.testing import CliRunner

    from defectkit.cli import app
    from defectkit.io import write_capture

    xy = field_xy(32, 40)
    cap = synth(xy, phase_sequence((1024, 64), steps=4), sensor=SENSOR8, gamma=2.2, stated_gamma=1.0, rng=1)
    folder = write_capture(tmp_path / "cap", cap)
    out = tmp_path / "d.npz"
    res = CliRunner().invoke(app, ["decode", str(folder), "--out", str(out), "--unwrap", "temporal"])
    assert res.exit_code == 0, res.output
    assert "warning: stated gamma 1 does not fit the frames; fitted 2." in res.output
    with np.load(out) as z:
        assert z["absolute"].tolist() == [True, True]
    bad = CliRunner().invoke(app, ["decode", str(folder), "--out", str(out), "--unwrap", "sideways"])
    assert bad.exit_code == 2 and "--unwrap" in bad.output


def test_options_are_one_frozen_record_in_info():
    import dataclasses
    import json

    from defectkit.decoding import DecodeOptions

    cap, xy, pf = paint_case(24, 32)
    opts = DecodeOptions(z_order=4.5, fuse=False)
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.z_order = 3.0
    dec = defectkit.decode(cap, opts, tile=8)
    assert dec.info["options"]["z_order"] == 4.5 and dec.info["options"]["tile"] == 8
    assert dec.info["options"]["fuse"] is False
    json.dumps(dec.info)                                  # provenance-ready
    with pytest.raises(ValueError, match="unwrap"):
        DecodeOptions(unwrap="sideways")
