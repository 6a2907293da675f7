"""Decode speed and error against the floor and against OpenCV's structured_light PSP.

A 1024 x 1024 camera sees a gently curved mirror; the stack has 48 frames (8-step, three
periods, both axes) with 8-bit EMVA noise. Reported, all from one run:

- decode time, and the floor: one pass reading the stack into float32 and summing it;
- their ratio (the goal is decode <= 4 x floor);
- OpenCV's 3-step PSP (``cv2.structured_light``, spatial unwrapping) on the same image
  size, its time and its RMS phase error at the finest period, beside ours;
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
        d = wrap(sign * wrapped.astype(np.float64) - truth)
        d = wrap(d - np.angle(np.mean(np.exp(1j * d))))
        rms = float(np.sqrt(np.mean(d ** 2)))
        best = rms if best is None else min(best, rms)
    return t, best * period / (2 * np.pi)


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
    except cv2.error:        # OpenCV's PSP refuses small images (its ROI assertion below ~256 px)
        t_cv, rms_cv = float("nan"), float("nan")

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
