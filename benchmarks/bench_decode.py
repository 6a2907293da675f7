"""Decode speed and error against the floor and against OpenCV's structured_light PSP.

A 1024 x 1024 camera sees a gently curved mirror; the stack has 48 frames (8-step, three
periods, both axes) with 8-bit EMVA noise. Reported, all from one run:

- decode time, and the floor: one pass reading the stack into float32 and summing it;
- their ratio (the goal is decode <= 4 x floor);
- OpenCV's 3-step PSP (``cv2.structured_light``, spatial unwrapping) on the same image
  size, its time and its RMS phase error at the finest period, beside ours;
- the decoder's RMS error against the truth and against its own predicted sigma.

Run: ``python benchmarks/bench_decode.py [--size 1024] [--repeat 3]``. Prints a Markdown
table (for ``docs/benchmarks.md``).
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

import defectkit
from defectkit.patterns import phase_sequence
from defectkit.sensor import Sensor
from defectkit.synth.analytic import capture_from_screen_xy, default_camera, default_screen


def best_of(fn, repeat):
    times = []
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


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

    t, (wrapped, _) = best_of(run, 2)
    truth = 2 * np.pi * xy[..., 0] / period
    best = None
    for sign in (1.0, -1.0):
        d = wrap(sign * wrapped.astype(np.float64) - truth)
        d = wrap(d - np.angle(np.mean(np.exp(1j * d))))
        rms = float(np.sqrt(np.mean(d ** 2)))
        best = rms if best is None else min(best, rms)
    return t, best * period / (2 * np.pi)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    n = args.size
    v, u = np.mgrid[0:n, 0:n].astype(np.float64)
    # A curved mirror: screen coordinates vary non-linearly over the field (1920 x 1080 screen).
    xy = np.stack([60 + 1.75 * u + 40 * np.sin(v / n * 2.0), 40 + 0.95 * v + 3e-5 * (u - n / 2) ** 2], -1)
    sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=20.0, read_noise_dn=0.8)
    periods = (2048.0, 256.0, 32.0)
    seq = phase_sequence(periods, steps=8, uniform=False)
    cap = capture_from_screen_xy(xy, seq, camera=default_camera(n, n), screen=default_screen((1920, 1080)),
                                 sensor=sensor, rng=1)
    frames = cap.frames
    assert frames.shape == (48, n, n)

    t_floor, _ = best_of(lambda: np.sum(frames, axis=0, dtype=np.float32), args.repeat)
    t_floor_copy, _ = best_of(lambda: frames.astype(np.float32).sum(axis=0), args.repeat)
    t_dec, dec = best_of(lambda: defectkit.decode(cap), args.repeat)
    err = dec.screen_xy - xy
    rms = np.sqrt(np.nanmean(err ** 2, axis=(0, 1)))
    pred = np.sqrt(np.nanmean(dec.sigma_xy ** 2, axis=(0, 1)))
    t_fin, dec_fin = best_of(lambda: defectkit.decode(cap, fuse=False), 1)
    rms_fin = np.sqrt(np.nanmean((dec_fin.screen_xy - xy) ** 2, axis=(0, 1)))
    t_cv, rms_cv = opencv_psp(xy, periods[-1], sensor, rng=2)

    # Our decoder on the same three frames OpenCV gets (3-step, one period).
    shifts3 = np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])
    seq3 = phase_sequence([periods[-1]], shifts=shifts3, axes=("x",), uniform=False)
    cap3 = capture_from_screen_xy(xy, seq3, camera=default_camera(n, n), screen=default_screen((1920, 1080)),
                                  sensor=sensor, rng=2)
    from defectkit.decoding import fit_phase

    t_fit3, fit3 = best_of(lambda: fit_phase(cap3.frames.reshape(3, -1), shifts3), args.repeat)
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
    print(f"valid: {100 * dec.valid.mean():.2f} %; noise model: {dec.info['noise']}")


if __name__ == "__main__":
    main()
