"""Decode speed and error against the floor and against OpenCV's structured_light PSP.

A 1024 x 1024 camera sees a gently curved mirror; the stack has 48 frames (8-step, three
periods, both axes) with 8-bit EMVA noise. Reported, all from one run:

- decode time, and the floor: one pass reading the stack into float32 and summing it;
- their ratio (the goal is decode <= 4 x floor);
- OpenCV's 3-step PSP (``cv2.structured_light``, spatial unwrapping) on the same image
  size, its time and its RMS phase error at the finest period, beside ours;
- OpenCV's PSP on its own frames (``SinusoidalPattern.generate``, as its sample
  ``capsinpattern.cpp`` and Python test call it: ``Params`` with the pattern size, the
  number of periods, ``methodId = PSP``, then ``computePhaseMap`` on the three images),
  ``computePhaseMap`` timed alone, beside a plain numpy ``arctan2`` 3-step phase of the
  same frames, and OpenCV's phase on our frames without noise, over the whole image and
  64 px inside its border.

What OpenCV's phase error is made of (measured here, OpenCV's source
``sinusoidalpattern.cpp`` says why): ``generate`` draws ``127.5 + 127.5 sin(2 pi j / P + k s)``
(k = 0, 1, 2, s = 2 pi / 3) while ``computePhaseMap`` returns the phase of a cosine model,
``atan2((1 - cos s)(I3 - I2), sin s (2 I1 - I2 - I3))``, so on its own frames its phase
origin is -pi/2, a quarter period (-8.000 px at P = 32), and the shift sign is the same
(+k s) in both. The 8-bit quantisation of its frames costs nothing: before the 3-step
formula each frame is band-passed in the Fourier domain (42 x 42 bins kept around each
fringe peak, the DC removed), which drops the quantisation's harmonics (0.002 px RMS, a
plain arctan2 of the same frames 0.011 px). That filter is also the ~0.21 px: the DFT
treats the frames as periodic, and where they are not (our mirror's phase differs between
the top and bottom rows; OpenCV's own frames when the width is not a whole number of
periods) the band-pass rings at the border: about 2.4 px in the first and last rows,
fading over some 30 rows, 0.03 px RMS 64 px inside the border, 0.21 px over the whole
image, with noise-free frames (as much as with the 8-bit noise of the first comparison).
- the decoder's RMS error against the truth and against its own predicted sigma;
- a sweep at half the size over phase steps, sensor noise and the number of periods:
  time and RMS error against the analytic noise floor sigma_I sqrt(2/N) / B (sigma_I
  from the EMVA model at each pixel's noise-free signal, B from the noise-free frames,
  fused over the periods by inverse variance), with two figures (``--plots``).

Run: ``python benchmarks/bench_decode.py [--size 1024] [--repeat 3] [--plots DIR]``.
Prints Markdown (``defectkit bench`` collects it into ``docs/benchmarks.md``).
"""

from __future__ import annotations

import argparse
import platform

import numpy as np

from _common import add_plot_option, figure, loglog, save, timed  # noqa: E402  (benchmarks/ is the script's folder)

import defectkit
from defectkit.patterns import phase_sequence
from defectkit.sensor import Sensor
from defectkit.synth.analytic import capture_from_screen_xy, default_camera, default_screen


def wrap(a):
    return np.angle(np.exp(1j * a))


def opencv_psp(xy, period, sensor, rng):
    """OpenCV's 3-step PSP on frames of the same mirror and noise; RMS error, px."""
    import cv2

    h, w = xy.shape[:2]
    shifts = np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])
    seq = phase_sequence([period], shifts=shifts, axes=("x",), uniform=False)
    cap = capture_from_screen_xy(xy, seq, camera=default_camera(w, h), screen=default_screen((1920, 1080)),
                                 sensor=sensor, rng=rng)
    frames = [np.ascontiguousarray(f) for f in cap.frames]
    params = cv2.structured_light.SinusoidalPattern.Params()
    params.width, params.height = w, h
    params.nbrOfPeriods = 1
    params.setMarkers = False
    params.methodId = cv2.structured_light.PSP
    params.horizontal = False
    sp = cv2.structured_light.SinusoidalPattern_create(params)

    def run():
        wrapped, shadow = sp.computePhaseMap(frames)
        unwrapped = sp.unwrapPhaseMap(wrapped, (w, h), shadowMask=shadow)
        return wrapped, unwrapped

    t, (wrapped, _) = timed(run, 2)
    truth = 2 * np.pi * xy[..., 0] / period
    best = None
    for sign in (1.0, -1.0):
        rms = _phase_rms(sign * wrapped, truth, period)[1]
        best = rms if best is None else min(best, rms)
    return t, best


def _phase_rms(phase, truth, period, border=0):
    """(constant phase offset, px; RMS error after removing it, px) of a wrapped phase
    against the truth, over the image less ``border`` px on every side."""
    d = wrap(np.asarray(phase, np.float64) - truth)
    off = float(np.angle(np.mean(np.exp(1j * d))))
    d = wrap(d - off)
    if border:
        d = d[border:-border, border:-border]
    px = period / (2 * np.pi)
    return off * px, float(np.sqrt(np.mean(d ** 2))) * px


def opencv_own_frames(n, period, xy, sensor, repeat):
    """OpenCV's PSP on the frames its ``SinusoidalPattern.generate`` draws (n x n, vertical
    fringes of ``period`` px, 8-bit), the way its sample and test call it; and on our
    mirror's frames without noise.

    Returns a dict: ``t_cv`` (``computePhaseMap`` alone), ``off_cv``, ``rms_cv`` (px, on its
    own frames, against ``2 pi j / period``), ``t_np``, ``off_np``, ``rms_np`` (a numpy
    3-step ``arctan2`` of the same frames, float32 from the uint8 frames, in the
    sine model ``generate`` draws), ``rms_mirror``, ``rms_mirror_inner`` (OpenCV on our
    noise-free mirror frames, whole image and 64 px inside its border).
    """
    import cv2

    params = cv2.structured_light.SinusoidalPattern.Params()
    params.width, params.height = n, n
    params.nbrOfPeriods = n // int(period)
    params.setMarkers = False
    params.horizontal = False
    params.methodId = cv2.structured_light.PSP
    sp = cv2.structured_light.SinusoidalPattern_create(params)
    ok, pats = sp.generate()
    assert ok and len(pats) == 3
    pats = [np.ascontiguousarray(p) for p in pats]
    P = n // params.nbrOfPeriods
    truth = np.broadcast_to(2 * np.pi * np.arange(n) / P, (n, n))
    t_cv, (wrapped, _) = timed(lambda: sp.computePhaseMap(pats), repeat)
    off_cv, rms_cv = _phase_rms(wrapped, truth, P)
    s = float(params.shiftValue)
    c1, s1, c2, s2 = np.cos(s), np.sin(s), np.cos(2 * s), np.sin(2 * s)

    def numpy_phase():
        # I_k = A + B sin(phi + k s): sum I_k cos(k s) = 1.5 B sin(phi), sum I_k sin(k s) = 1.5 B cos(phi)
        i0, i1, i2 = (p.astype(np.float32) for p in pats)
        return np.arctan2(i0 + c1 * i1 + c2 * i2, s1 * i1 + s2 * i2)

    t_np, ph = timed(numpy_phase, repeat)
    off_np, rms_np = _phase_rms(ph, truth, P)
    shifts = np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])
    seq = phase_sequence([period], shifts=shifts, axes=("x",), uniform=False)
    clean = capture_from_screen_xy(xy, seq, camera=default_camera(n, n), screen=default_screen((1920, 1080)),
                                   sensor=sensor, noise=False)
    mirror, _ = sp.computePhaseMap([np.ascontiguousarray(f) for f in clean.frames])
    mtruth = 2 * np.pi * xy[..., 0] / period
    return {"period": P, "t_cv": t_cv, "off_cv": off_cv, "rms_cv": rms_cv, "t_np": t_np, "off_np": off_np,
            "rms_np": rms_np, "rms_mirror": _phase_rms(mirror, mtruth, period)[1],
            "rms_mirror_inner": _phase_rms(mirror, mtruth, period, border=64)[1]}


def mirror_xy(n):
    """A curved mirror: screen coordinates vary non-linearly over the field (1920 x 1080 screen)."""
    v, u = np.mgrid[0:n, 0:n].astype(np.float64) * (1024.0 / n)
    return np.stack([60 + 1.75 * u + 40 * np.sin(v / 1024 * 2.0), 40 + 0.95 * v + 3e-5 * (u - 512) ** 2], -1)


def analytic_floor(xy, periods, steps, sensor, gamma=1.0):
    """RMS of sigma_I sqrt(2/N) / B in screen px per axis, fused over periods (inverse variance).

    sigma_I^2 = (signal - black) / e_per_dn + read^2 + 1/12 (shot, read and quantisation
    noise at the pixel's noise-free mean signal); A and B from the noise-free frames.
    """
    n = xy.shape[0]
    seq = phase_sequence(periods, steps=steps, uniform=False)
    screen = dict(default_screen((1920, 1080)), gamma=gamma)
    clean = capture_from_screen_xy(xy, seq, camera=default_camera(n, n), screen=screen,
                                   sensor=sensor, noise=False).frames.astype(np.float64)
    sh = np.arange(steps) * 2 * np.pi / steps
    out = []
    for a in range(2):
        inv = 0.0
        for k, p in enumerate(periods):
            g = clean[(a * len(periods) + k) * steps:(a * len(periods) + k + 1) * steps]
            A = g.mean(axis=0)
            B = 2.0 / steps * np.abs(np.tensordot(np.exp(-1j * sh), g, axes=1))
            var = np.maximum(A - sensor.black_dn, 0) / (sensor.e_per_dn or np.inf) + sensor.read_noise_dn ** 2 + 1 / 12
            sig_px = np.sqrt(var) * np.sqrt(2.0 / steps) / B * p / (2 * np.pi)
            inv = inv + 1.0 / sig_px ** 2
        out.append(float(np.sqrt(np.mean(1.0 / inv))))
    return out


SWEEP_SENSOR = dict(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=20.0)


def sweep(n, repeat):
    """(label, group, time s, RMS x, floor x) for phase steps, noise and periods."""
    xy = mirror_xy(n)
    rows = []
    p3 = (2048.0, 256.0, 32.0)
    configs = ([("steps", f"N = {s}", s, 0.8, p3, 1.0) for s in (3, 4, 8, 16)]
               + [("noise", f"read noise {r:g} DN", 8, r, p3, 1.0) for r in (0.4, 1.6, 3.2)]
               + [("periods", f"{len(ps)} periods {tuple(int(p) for p in ps)}", 8, 0.8, ps, 1.0)
                  for ps in ((2048.0, 128.0), (2048.0, 512.0, 128.0, 32.0))]
               + [("response", "uncorrected gamma 2.2 (response model)", 8, 0.8, p3, 2.2)])
    for group, label, steps, read, periods, gamma in configs:
        sensor = Sensor(read_noise_dn=read, **SWEEP_SENSOR)
        seq = phase_sequence(periods, steps=steps, uniform=False)
        screen = dict(default_screen((1920, 1080)), gamma=gamma)
        cap = capture_from_screen_xy(xy, seq, camera=default_camera(n, n), screen=screen, sensor=sensor, rng=3)
        t, dec = timed(lambda: defectkit.decode(cap), repeat)
        err = dec.screen_xy[..., 0] - xy[..., 0]
        rms = float(np.sqrt(np.nanmean(err ** 2))) if dec.valid.any() else float("nan")
        floor = analytic_floor(xy, periods, steps, sensor, gamma)[0]
        rows.append((label, group, t, rms, floor, float(dec.valid.mean()), len(seq)))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--repeat", type=int, default=3)
    add_plot_option(ap)
    args = ap.parse_args(argv)
    n = args.size
    xy = mirror_xy(n)
    sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=20.0, read_noise_dn=0.8)
    periods = (2048.0, 256.0, 32.0)
    seq = phase_sequence(periods, steps=8, uniform=False)
    cap = capture_from_screen_xy(xy, seq, camera=default_camera(n, n), screen=default_screen((1920, 1080)),
                                 sensor=sensor, rng=1)
    frames = cap.frames
    assert frames.shape == (48, n, n)

    t_floor, _ = timed(lambda: np.sum(frames, axis=0, dtype=np.float32), args.repeat)
    t_floor_copy, _ = timed(lambda: frames.astype(np.float32).sum(axis=0), args.repeat)
    defectkit.decode(cap)   # warm-up: first-call costs (imports, allocator) are not decoding
    t_dec, dec = timed(lambda: defectkit.decode(cap), args.repeat)
    err = dec.screen_xy - xy
    rms = np.sqrt(np.nanmean(err ** 2, axis=(0, 1)))
    pred = np.sqrt(np.nanmean(dec.sigma_xy ** 2, axis=(0, 1)))
    t_fin, dec_fin = timed(lambda: defectkit.decode(cap, fuse=False), 1)
    rms_fin = np.sqrt(np.nanmean((dec_fin.screen_xy - xy) ** 2, axis=(0, 1)))
    import cv2

    try:
        t_cv, rms_cv = opencv_psp(xy, periods[-1], sensor, rng=2)
        own = opencv_own_frames(n, periods[-1], xy, sensor, args.repeat)
    except cv2.error:        # OpenCV's PSP refuses small images (its ROI assertion below ~256 px)
        t_cv, rms_cv, own = float("nan"), float("nan"), None

    # Our decoder on the same three frames OpenCV gets (3-step, one period).
    shifts3 = np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])
    seq3 = phase_sequence([periods[-1]], shifts=shifts3, axes=("x",), uniform=False)
    cap3 = capture_from_screen_xy(xy, seq3, camera=default_camera(n, n), screen=default_screen((1920, 1080)),
                                  sensor=sensor, rng=2)
    from defectkit.decoding import fit_phase

    t_fit3, fit3 = timed(lambda: fit_phase(cap3.frames.reshape(3, -1), shifts3), args.repeat)
    d3 = wrap(fit3.phase.reshape(n, n) - 2 * np.pi * xy[..., 0] / periods[-1])
    rms3 = float(np.sqrt(np.mean(d3 ** 2))) * periods[-1] / (2 * np.pi)

    print(f"# bench_decode: {n} x {n}, 48 frames (8-step, periods {periods}, x and y), 8-bit")
    print(f"machine: {platform.machine()}, {platform.python_version()}, numpy {np.__version__}")
    print()
    print("| what | time (s) | ratio to floor | RMS error x / y (screen px) |")
    print("|---|---|---|---|")
    print(f"| floor: `np.sum(stack, axis=0, dtype=float32)` | {t_floor:.3f} | 1.0 | |")
    print(f"| floor with a float32 copy of the stack | {t_floor_copy:.3f} | {t_floor_copy / t_floor:.1f} | |")
    print(f"| `defectkit.decode` (fused) | {t_dec:.3f} | {t_dec / t_floor:.1f} | {rms[0]:.4f} / {rms[1]:.4f} "
          f"(predicted {pred[0]:.4f} / {pred[1]:.4f}) |")
    print(f"| `defectkit.decode(fuse=False)` | {t_fin:.3f} | {t_fin / t_floor:.1f} | {rms_fin[0]:.4f} / {rms_fin[1]:.4f} |")
    print(f"| OpenCV PSP 3-step (x only, phase map + spatial unwrap) | {t_cv:.3f} | {t_cv / t_floor:.1f} | "
          f"{rms_cv:.4f} / - (wrapped phase, period {periods[-1]:g} px) |")
    print(f"| defectkit `fit_phase` on the same 3 frames | {t_fit3:.3f} | {t_fit3 / t_floor:.1f} | {rms3:.4f} / - |")
    if own is not None:
        P = own["period"]
        print(f"| OpenCV `computePhaseMap` alone (PSP) on its own `generate()` frames ({P} px period, 8-bit, "
              f"noise-free) | {own['t_cv']:.3f} | {own['t_cv'] / t_floor:.1f} | {own['rms_cv']:.4f} / - "
              f"(after its constant phase origin, {own['off_cv']:+.3f} px) |")
        print(f"| numpy 3-step `arctan2` (float32) on the same OpenCV frames | {own['t_np']:.3f} | "
              f"{own['t_np'] / t_floor:.1f} | {own['rms_np']:.4f} / - (origin {own['off_np']:+.3f} px) |")
        print(f"| OpenCV `computePhaseMap` on our mirror's frames without noise: whole image / 64 px inside "
              f"the border | | | {own['rms_mirror']:.4f} / {own['rms_mirror_inner']:.4f} (x only) |")
    print()
    floor = analytic_floor(xy, periods, 8, sensor)
    print(f"valid: {100 * dec.valid.mean():.2f} %; noise model: {dec.info['noise']}; analytic noise floor "
          f"{floor[0]:.4f} / {floor[1]:.4f} px\n")
    print("Reading the table:")
    print(f"- Decoding costs {t_dec / t_floor_copy:.1f}x reading the stack into float32 and summing it "
          f"({t_dec:.3f} / {t_floor_copy:.3f} s) and {t_dec / t_floor:.0f}x numpy's fused convert-and-sum.")
    print(f"- Its RMS error ({rms[0]:.4f} px) is {rms[0] / floor[0]:.2f}x the analytic floor sigma_I sqrt(2/N) / B "
          f"fused over the periods, and {rms[0] / pred[0]:.2f}x its own predicted sigma_xy.")
    if np.isfinite(rms_cv):
        print(f"- On the same three frames OpenCV's PSP has {rms_cv / rms3:.1f}x our phase error "
              f"({rms_cv:.3f} against {rms3:.3f} px RMS) and takes {t_cv / t_fit3:.0f}x longer than `fit_phase`; "
              "OpenCV unwraps spatially, so its coordinates are relative, ours absolute.\n")
    else:
        print(f"- OpenCV's PSP refused this image size ({n} px); run at 256 px or more for the comparison.\n")
    if own is not None:
        print(f"- OpenCV's phase on its own frames: its origin is {own['off_cv']:+.3f} px "
              f"({own['off_cv'] / own['period']:+.3f} period): `generate` draws sines, `computePhaseMap` returns "
              "the phase of a cosine model (the shift sign, +k 2pi/3, agrees). After that constant it is within "
              f"{own['rms_cv']:.4f} px RMS: its Fourier band-pass before the 3-step formula removes the 8-bit "
              f"quantisation that leaves a plain arctan2 of the same frames at {own['rms_np']:.4f} px "
              f"({own['t_cv'] / own['t_np']:.0f}x the arctan2's time). The same band-pass is OpenCV's error on "
              f"frames that are not periodic over the image: on our mirror without noise {own['rms_mirror']:.3f} px "
              f"RMS over the image but {own['rms_mirror_inner']:.3f} px 64 px inside its border (the DFT's "
              f"wrap-around rings ~2 px into the first and last rows), against {rms_cv:.3f} px with the noise of "
              "the table's row: the border, not the noise, makes its error.\n")

    m = max(n // 2, 64)
    rows = sweep(m, args.repeat)
    print(f"## Phase steps, noise and periods: error against time and against the noise floor ({m} x {m}, x axis)\n")
    print("| configuration | frames | time (ms) | RMS error (screen px) | analytic floor (px) | error / floor | valid |")
    print("|---|---|---|---|---|---|---|")
    for label, _, t, e, f, v, nfr in rows:
        print(f"| {label} | {nfr} | {t * 1e3:.1f} | {e:.4f} | {f:.4f} | {e / f:.2f} | {v:.3f} |")
    ok = [r for r in rows if r[5] > 0.99]
    ratios = [r[3] / r[4] for r in ok]
    lin = next(r for r in rows if r[0] == "N = 8")
    gam = next(r for r in rows if r[1] == "response")
    print(f"\nAn uncorrected gamma-2.2 screen is decoded by Gauss-Newton on the response model at "
          f"{gam[2] / lin[2]:.0f}x the time of the linear model with the same frames, to {gam[3] / gam[4]:.2f}x the "
          "floor computed from the frames' first harmonic.")
    print(f"\nWhere the capture decodes (valid > 99 %), the error is {min(ratios):.2f}-{max(ratios):.2f}x the "
          "analytic floor: the decoder is noise-limited, not method-limited."
          + (" Rows with few valid pixels are period ratios too large to unwrap at that noise: flagged, never "
             "guessed." if len(ok) < len(rows) else ""))
    plot(rows, (t_cv * (m / n) ** 2, rms_cv), args.plots)


def plot(rows, cv, plots):
    fig, (a1, a2) = figure(ncols=2, figsize=(10, 4))
    colours = {"steps": "C0", "noise": "C1", "periods": "C2", "response": "C3"}
    for label, g, t, e, f, v, _ in rows:
        if not np.isfinite(e) or v < 0.5:
            continue
        a1.scatter(t * 1e3, e, color=colours[g])
        a1.annotate(label, (t * 1e3, e), fontsize=7, xytext=(3, 3), textcoords="offset points")
        a2.scatter(f, e, color=colours[g])
    if np.isfinite(cv[1]):
        a1.scatter(cv[0] * 1e3, cv[1], marker="x", color="k")
        a1.annotate("OpenCV PSP 3-step (time scaled by area)", (cv[0] * 1e3, cv[1]), fontsize=7,
                    xytext=(3, -10), textcoords="offset points")
    loglog(a1)
    a1.set_xlabel("decode time (ms)")
    a1.set_ylabel("RMS error x (screen px)")
    a1.set_title("error against time")
    lim = [min(r[4] for r in rows) * 0.7, max(r[4] for r in rows) * 1.5]
    a2.plot(lim, lim, "k--", lw=0.8, label="error = floor")
    loglog(a2)
    a2.set_xlabel("analytic floor sigma_I sqrt(2/N) / B (px)")
    a2.set_ylabel("measured RMS error (px)")
    a2.set_title("error against the noise floor")
    for g, c in colours.items():
        a2.scatter([], [], color=c, label=g)
    a2.legend(fontsize=7)
    save(fig, plots, "decode-error.png", "decode: error against time and against the noise floor")


if __name__ == "__main__":
    main()
