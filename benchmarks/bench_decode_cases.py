"""Decoding the cases real stations and rough surfaces give, against a textbook decoder.

The cases (issue 18; frames synthesised from the capture-format formulas by
``tests/test_decode_cases.py``, which asserts the same bars on smaller images):

- paint / rough metal: a diffuse lobe biases the coarse periods by up to a quarter of the
  next period (with and without ``camera.radiometry``);
- a screen of true gamma 1.8, 2.2, 2.6 stated as gamma 1.0 (4 and 8 shifts);
- low modulation, B/A 0.03-0.1;
- a coarse period more precise than the finest (B/A 0.05 at the finest, 0.95 at the others);
- one phase frequency (20 px, 8 and 16 shifts, no Gray code): relative decodes, the baseline
  being scikit-image's ``unwrap_phase`` of the textbook's wrapped phase with the best
  whole-period offset;
- a Gray bit blanked to mid-grey over a block;
- OpenCSP's SOFAST capture (``shared/data/sofast-facet``; the peer's decoding as reference).

The bar: coverage >= 0.97 where the textbook reads (its error below half the finest
period), RMS <= 1.02x the textbook's over the pixels both read, fringe-order errors
(more than half the finest period) <= 1e-4.

The timing table decodes 48-frame stacks of every kind (with and without radiometry, phase
only or Gray + phase, equal or unequal steps) and gives each as a ratio to the float32
floor ``frames.astype(np.float32).sum(axis=0)`` (minimum of 5 runs, same process).

The decoder uses ``defectkit.decoding.AXIS_THREADS`` threads (2): the fit's pixel blocks,
then below ``SERIAL_AXES_PX`` (2^21 px) the two axes side by side, at and above it one axis
after the other with each axis's pointwise passes split over the threads (less memory);
the floor is numpy's single-threaded pass. Under load, wall times vary several-fold: read
the ratio and the process CPU time together. Peak memory of one decode per size comes from a
process of its own (Linux ``/proc``: resident set size, the peak reset after the frames
are made).

Run: ``python benchmarks/bench_decode_cases.py [--size 256] [--timing-sizes 1024 2236]
[--baseline-ref GITREF] [--fringes PATH]``. For speed work: ``--equivalence-dump OUT.npz``
saves the outputs of 33 captures of every kind (run it with another commit's worktree first
on ``PYTHONPATH`` for a reference) and ``--equivalence-compare REF.npz NEW.npz`` lists, per
capture, the pixels whose reason differs, the largest ``|d screen_xy|`` and relative
``|d sigma_xy|``, and the ``info`` entries that differ. ``--baseline-ref`` also runs the decoder as it
was at a git ref (``defectkit/decoding.py`` of that commit); ``--fringes`` a folder where
the GPL Fringes package is installed (``pip install --target``), benchmarks only.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from _common import status_mb, timed  # noqa: E402  (benchmarks/ is the script's folder)

import defectkit
from defectkit.capture import Capture
from defectkit.patterns import phase_sequence
from defectkit.sensor import Sensor
from defectkit.synth.analytic import capture_from_screen_xy, default_camera, default_screen

ROOT = Path(__file__).resolve().parents[1]
TWO_PI = 2 * np.pi


def _load_cases():
    spec = importlib.util.spec_from_file_location("decode_cases", ROOT / "tests" / "test_decode_cases.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _load_baseline(ref):
    """``defectkit.decoding`` as it was at git ``ref``, as a module beside the current package."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{ref}:defectkit/decoding.py"], check=True,
                         capture_output=True, text=True).stdout
    path = Path("/tmp") / f"defectkit_decoding_{ref}.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location(f"defectkit._decoding_{ref}", path)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "defectkit"
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


# ----------------------------------------------------------------------------- cases

def cases(C, n):
    """(name, capture, truth xy, finest period, relative, decode kwargs) at about n x 1.25 n."""
    h, w = n, int(1.25 * n)
    out = []
    for frac in (0.1, 0.25):
        for rad in (True, False):
            cap, xy, pf = C.paint_case(h, w, bias_frac=frac, radiometry=rad, rng=1)
            out.append((f"paint, coarse bias {frac:g} of next period{'' if rad else ', no radiometry'}",
                        cap, xy, pf, False, {}))
    xy = C.field_xy(h, w)
    for steps in (4, 8):
        for g in (1.8, 2.2, 2.6):
            cap = C.synth(xy, phase_sequence((1024, 64), steps=steps), sensor=C.SENSOR8, gamma=g, stated_gamma=1.0,
                          radiometry=False, rng=2)
            out.append((f"true gamma {g} stated 1.0, {steps} shifts", cap, xy, 64.0, False, {}))
    sensor12 = Sensor(bit_depth=12, full_well_dn=3000.0, black_dn=40.0, e_per_dn=4.0, read_noise_dn=2.0)
    for ba in (0.03, 0.05, 0.1):
        albedo = 2 * ba / (1 + ba) * 0.6
        cap = C.synth(xy, phase_sequence((1024, 256, 64, 16), steps=8), sensor=sensor12, albedo=albedo,
                      ambient=0.6 - albedo / 2, rng=3)
        out.append((f"B/A {ba:g} (periods 1024/256/64/16, 8 shifts)", cap, xy, 16.0, False, {}))
    cap = C.synth(xy, phase_sequence((1024, 40, 32), steps=8), sensor=sensor12, albedo=0.95, amp={32.0: 0.05 / 0.95},
                  rng=4)
    out.append(("coarse more precise: B/A 0.05 at 32 px, 0.95 at 40 px", cap, xy, 32.0, False, {}))
    xs = C.field_xy(h, w, sx=2.5 * 64 / w, sy=2.2 * 48 / h, x0=300.0, y0=250.0)
    for steps in (8, 16):
        cap = C.synth(xs, phase_sequence((20,), steps=steps), sensor=C.SENSOR8, rng=5)
        ref = (w // 2, h // 2, *xs[h // 2, w // 2])
        out.append((f"single frequency 20 px, {steps} shifts (reference pixel)", cap, xs, 20.0, True,
                    {"reference": ref}))
    return out


def single_frequency_baseline(tb, xy, p):
    from skimage.restoration import unwrap_phase

    base = np.empty_like(tb)
    for j in range(2):
        un = unwrap_phase(tb[..., j] * TWO_PI / p) * p / TWO_PI
        base[..., j] = un + np.rint(np.median(xy[..., j] - un) / p) * p
    return base


def blanked_bit_case(C, n):
    h, w = n, int(1.25 * n)
    return C.blanked_gray_bit_case(h, w, 4, (slice(h // 5, 4 * h // 5), slice(w // 6, 5 * w // 6)))


def run_cases(C, n, baseline):
    rows = []
    for name, cap, xy, pf, relative, kw in cases(C, n):
        tb = C.textbook_decode(cap.frames, cap.sequence)
        if relative:
            tb = single_frequency_baseline(tb, xy, pf)
        t, dec = timed(lambda: defectkit.decode(cap, **kw), 1)
        s = C.score(dec.screen_xy, dec.valid, tb, xy, pf)
        old = None
        if baseline is not None:
            try:
                d0 = baseline.decode(cap)
                old = C.score(d0.screen_xy, d0.valid, tb, xy, pf)["coverage"]
            except Exception as exc:     # the old decoder may refuse what the new one reads
                old = f"error: {type(exc).__name__}"
        rows.append((name, s, old, dec.info.get("response_warning"), t))
    cap, xy, p = blanked_bit_case(C, n)
    dec = defectkit.decode(cap)
    err = np.abs(dec.screen_xy - xy)
    wrong = int(np.sum(dec.valid & np.any(err > p / 2, axis=-1)))
    old_wrong = None
    if baseline is not None:
        d0 = baseline.decode(cap)
        e0 = np.abs(d0.screen_xy - xy)
        old_wrong = (int(np.sum(d0.valid & np.any(e0 > p / 2, axis=-1))), float(np.nanmax(np.where(d0.valid[..., None], e0, 0))))
    return rows, (wrong, float(dec.valid.mean()), old_wrong)


def sofast(C, data, baseline):
    folder = data / "sofast-facet"
    if not folder.is_dir():
        return None
    cap = defectkit.read_capture(folder)
    exp = np.load(folder / "expected.npz")
    mask = exp["mask"].astype(bool)
    out = {}
    decs = {"fused": defectkit.decode(cap), "finest only": defectkit.decode(cap, fuse=False)}
    if baseline is not None:
        decs["baseline fused"] = baseline.decode(cap)
    tb = C.textbook_decode(cap.frames, cap.sequence)
    for name, d in list(decs.items()) + [("textbook", None)]:
        xyd = tb if d is None else d.screen_xy
        valid = np.ones(mask.shape, bool) if d is None else d.valid
        both = mask & valid
        e = np.abs(xyd[both] - exp["screen_xy"][both])
        sig = None if d is None else np.median(d.sigma_xy[both], axis=0)
        out[name] = (float(valid[mask].mean()), np.median(e, axis=0), np.percentile(e, 99, axis=0), sig)
    return out


# ----------------------------------------------------------------------------- timing

def timing_captures(n, rng=1):
    """Every kind of 48-frame capture at n x n: (label, capture)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_decode import mirror_xy

    xy = mirror_xy(n)
    sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=20.0, read_noise_dn=0.8)
    screen = default_screen((1920, 1080))
    unequal = np.array([0.0, 0.7, 1.5, 2.4, 3.2, 3.9, 4.8, 5.6])
    def gray_phase(shifts):
        # per axis: 6 Gray bits of 32 px stripes with inverses (12), 8 shifts of 32 px, 4 of 256 px
        seq = []
        for axis in ("x", "y"):
            seq += phase_sequence((32.0,), shifts=shifts, gray_stripe=32, gray_bits=6, axes=(axis,), uniform=False)
            seq += phase_sequence((256.0,), steps=4, axes=(axis,), uniform=False)
        return seq

    equal = np.arange(8) * TWO_PI / 8
    kinds = {
        "phase, equal steps": phase_sequence((2048.0, 256.0, 32.0), shifts=equal, uniform=False),
        "phase, unequal steps": phase_sequence((2048.0, 256.0, 32.0), shifts=unequal, uniform=False),
        "Gray + phase, equal steps": gray_phase(equal),
        "Gray + phase, unequal steps": gray_phase(unequal),
    }
    out = []
    for label, seq in kinds.items():
        assert len(seq) == 48, (label, len(seq))
        cap = capture_from_screen_xy(xy, seq, camera=default_camera(n, n), screen=screen, sensor=sensor, rng=rng)
        out.append((label, cap))
    return out


def run_timing(n, repeat, baseline):
    rows = []
    for label, cap in timing_captures(n):
        frames = cap.frames
        t_floor, _ = timed(lambda: frames.astype(np.float32).sum(axis=0), 5)
        no_rad = Capture(frames=frames, meta=cap.meta.model_copy(
            update={"camera": cap.meta.camera.model_copy(update={"radiometry": None})}))
        defectkit.decode(cap)          # warm-up
        t_r, d = timed(lambda: defectkit.decode(cap), repeat)
        t_n, _ = timed(lambda: defectkit.decode(no_rad), repeat)
        old = (None, None)
        if baseline is not None:
            baseline.decode(cap)
            o_r, _ = timed(lambda: baseline.decode(cap), repeat)
            o_n, _ = timed(lambda: baseline.decode(no_rad), repeat)
            old = (o_r / t_floor, o_n / t_floor)
        rows.append((label, n, t_floor, t_r, t_n, float(d.valid.mean()), old))
    return rows


def _rss_child(n, kind):
    """In its own process: peak resident memory of one decode (Linux /proc), MB."""
    label, cap = timing_captures(n)[kind]
    defectkit.decode(timing_captures(256)[kind][1])          # kernels compiled or loaded first
    before = status_mb("VmRSS")
    with open("/proc/self/clear_refs", "w", encoding="ascii") as fh:
        fh.write("5")                                        # reset the peak (VmHWM) to the current RSS
    defectkit.decode(cap)
    return {"label": label, "stack_mb": cap.frames.nbytes / 2 ** 20, "before_mb": before,
            "peak_mb": status_mb("VmHWM")}


def decode_peak_rss(n, kind):
    """:func:`_rss_child` in a fresh interpreter; None where /proc is not there."""
    if not Path("/proc/self/clear_refs").exists():
        return None
    out = subprocess.run([sys.executable, __file__, "--rss-child", str(n), str(kind)], capture_output=True,
                         text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- Fringes (optional, GPL)

def fringes_case(path, n, ba=1.0):
    """Fringes' own default patterns (mode 'precise') seen through the cases' mirror.

    Its patterns are sampled at the screen pixel each camera pixel sees, exposed with the
    cases' 8-bit sensor (ambient light sets B/A), decoded by Fringes; RMS against that
    pixel. Returns (first call s, second call s, RMS px, the Fringes parameters).
    """
    sys.path.append(str(path))
    import fringes   # noqa: PLC0415  (GPL: benchmarks only, never a dependency)

    h, w = n, int(1.25 * n)
    f = fringes.Fringes(X=1024, Y=768)
    f.mode = "precise"
    patt = np.asarray(f.encode(), dtype=np.float64)
    patt = patt.reshape(patt.shape[0], 768, 1024, -1)[..., 0] / 255.0
    C = _load_cases()
    xy = C.field_xy(h, w)
    xi = np.clip(np.rint(xy[..., 0]).astype(int), 0, 1023)
    yi = np.clip(np.rint(xy[..., 1]).astype(int), 0, 767)
    albedo = 2 * ba / (1 + ba) * 0.6 if ba < 1 else 1.0
    ambient = 0.6 - albedo / 2 if ba < 1 else 0.0
    I = C.SENSOR8.expose(patt[:, yi, xi] * albedo + ambient, rng=9)[..., None]
    t = time.perf_counter()
    dec = f.decode(I)
    t_first = time.perf_counter() - t
    t = time.perf_counter()
    dec = f.decode(I)
    t_second = time.perf_counter() - t
    reg = np.asarray(dec.x, dtype=np.float64).reshape(2, h, w, -1)[..., 0]
    e = np.stack([reg[0] - xi, reg[1] - yi], -1)
    return t_first, t_second, float(np.sqrt(np.mean(e ** 2))), {"N": f.N.tolist(), "v": f.v.tolist(), "T": int(f.T)}


# ----------------------------------------------------------------------------- report

def equivalence_captures(C):
    """(name, capture, decode keyword arguments) of every kind, for ``--equivalence-dump``.

    The cases of :func:`cases` at 120 x 150 px, a blanked Gray bit, the four 48-frame
    timing kinds at 200 x 200 with and without radiometry, clipped samples (8 bit, with
    and without ``e_per_dn``, equal and unequal steps) and four of them decoded with
    ``precision="float64"``: 33 captures.
    """
    spec = importlib.util.spec_from_file_location("conftest_decode", ROOT / "tests" / "conftest.py")
    conf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(conf)

    def no_radiometry(cap):
        return Capture(frames=cap.frames, meta=cap.meta.model_copy(
            update={"camera": cap.meta.camera.model_copy(update={"radiometry": None})}))

    out = [(name, cap, kw) for name, cap, _, _, _, kw in cases(C, 120)]
    out.append(("blanked gray bit", blanked_bit_case(C, 120)[0], {}))
    for label, cap in timing_captures(200):
        out += [(label, cap, {}), (label + ", no radiometry", no_radiometry(cap), {})]
    h, w = 48, 64
    xy = conf.smooth_screen_xy(h, w)
    albedo = np.ones((h, w))
    albedo[:, 20:40] = 1.3      # one or two of 8 shifts clip
    albedo[:, 40:] = 20.0       # all but one or two clip
    unequal = np.array([0.0, 0.7, 1.5, 2.4, 3.2, 3.9, 4.8, 5.6])
    for e in (None, 20.0):
        sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=e, read_noise_dn=0.8)
        for steps, tag in (({"steps": 8}, ""), ({"shifts": unequal}, ", unequal steps")):
            cap = capture_from_screen_xy(xy, phase_sequence((1024, 32), **steps), camera=default_camera(w, h),
                                         screen=default_screen(), sensor=sensor, rng=7, albedo=albedo)
            out.append((f"clipped samples, e_per_dn {e}{tag}", cap, {}))
    for name, cap, kw in out[:2] + [out[-6], out[-1]]:
        out.append((name + ", precision float64", cap, dict(kw, precision="float64")))
    return out


def equivalence_dump(path, C):
    """Decode :func:`equivalence_captures`; save screen_xy, sigma_xy, reason and info (.npz)."""
    arrays, names = {}, []
    for k, (name, cap, kw) in enumerate(equivalence_captures(C)):
        d = defectkit.decode(cap, **kw)
        arrays[f"xy{k}"], arrays[f"s{k}"], arrays[f"r{k}"] = d.screen_xy, d.sigma_xy, d.reason
        arrays[f"info{k}"] = np.array(json.dumps(d.info, sort_keys=True, default=str))
        names.append(name)
    np.savez(path, names=np.array(names), **arrays)
    print(f"{len(names)} captures -> {path}")


def _info_diff(x, y, path=""):
    if isinstance(x, dict) and isinstance(y, dict):
        return [d for k in sorted(set(x) | set(y), key=str) for d in _info_diff(x.get(k), y.get(k), f"{path}/{k}")]
    if isinstance(x, list) and isinstance(y, list) and len(x) == len(y):
        return [d for i, (u, v) in enumerate(zip(x, y)) for d in _info_diff(u, v, f"{path}[{i}]")]
    return [] if x == y else [f"{path}: {x} -> {y}"]


def equivalence_compare(ref, new):
    """Per capture of two dumps: pixels whose reason differs, the largest |d screen_xy| px and
    relative |d sigma_xy|, and the info entries that differ."""
    a, b = np.load(ref), np.load(new)
    worst = [0, 0.0, 0.0]
    for k, name in enumerate(a["names"]):
        nd = int(np.count_nonzero(a[f"r{k}"] != b[f"r{k}"]))
        dxy = np.abs(a[f"xy{k}"] - b[f"xy{k}"])
        dsg = np.abs(a[f"s{k}"] - b[f"s{k}"]) / a[f"s{k}"]
        dx = float(np.nanmax(dxy)) if np.isfinite(dxy).any() else 0.0
        ds = float(np.nanmax(dsg)) if np.isfinite(dsg).any() else 0.0
        worst = [max(worst[0], nd), max(worst[1], dx), max(worst[2], ds)]
        info = _info_diff(json.loads(str(a[f"info{k}"])), json.loads(str(b[f"info{k}"])))
        print(f"{k:2d} {str(name)[:58]:58s} reason differs {nd:4d}  max|d xy| {dx:.2e} px  max rel d sigma {ds:.2e}"
              + (f"  info: {'; '.join(info)}" if info else ""))
    print(f"worst: reason differs at {worst[0]} px, max |d screen_xy| {worst[1]:.3g} px, "
          f"max relative |d sigma_xy| {worst[2]:.3g}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=192, help="case image height (width 1.25x)")
    ap.add_argument("--timing-sizes", type=int, nargs="*", default=[1024, 2236],
                    help="square sizes of the timing table (2236: 5.0 MP)")
    ap.add_argument("--rss-child", type=int, nargs=2, default=None, metavar=("SIZE", "KIND"),
                    help=argparse.SUPPRESS)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--baseline-ref", default=None, help="also run defectkit/decoding.py at this git ref")
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--fringes", type=Path, default=None, help="folder with Fringes installed (--target)")
    ap.add_argument("--equivalence-dump", type=Path, default=None, metavar="NPZ",
                    help="only decode the 33 equivalence captures and save their outputs here")
    ap.add_argument("--equivalence-compare", type=Path, nargs=2, default=None, metavar=("REF", "NEW"),
                    help="only compare two equivalence dumps")
    args = ap.parse_args(argv)
    if args.equivalence_compare:
        equivalence_compare(*args.equivalence_compare)
        return
    if args.equivalence_dump:
        equivalence_dump(args.equivalence_dump, _load_cases())
        return
    if args.rss_child:
        print(json.dumps(_rss_child(*args.rss_child)))
        return
    C = _load_cases()
    baseline = _load_baseline(args.baseline_ref) if args.baseline_ref else None
    print(f"# bench_decode_cases: independent cases at {args.size} x {int(1.25 * args.size)} px")
    print(f"machine: {platform.machine()}, {platform.python_version()}, numpy {np.__version__}\n")
    rows, (wrong, valid, old_wrong) = run_cases(C, args.size, baseline)
    base = f" | {args.baseline_ref} coverage" if baseline else ""
    print(f"| case | coverage where the textbook reads | RMS (px) | RMS / textbook | order errors | textbook reads{base} |")
    print("|---|---|---|---|---|---|" + ("---|" if baseline else ""))
    for name, s, old, warn, t in rows:
        ok = s["coverage"] >= 0.97 and s["ratio"] <= 1.02 and s["order_err"] <= 1e-4
        o = "" if baseline is None else (f" | {old:.3f}" if isinstance(old, float) else f" | {old}")
        print(f"| {name}{'' if ok else ' **(bar missed)**'} | {s['coverage']:.4f} | {s['rms']:.4f} | {s['ratio']:.3f} | "
              f"{s['order_err']:.1e} | {s['tb_reads']:.4f}{o} |")
    warns = sorted({w for *_, w, _ in rows if w})
    if warns:
        print("\nResponse warnings printed (one line each): " + "; ".join(f"\"{w}\"" for w in warns[:3]) + " ...")
    print(f"\nBlanked Gray bit (bit 4 of 7, and its inverse, mid-grey over the middle of the field): "
          f"{wrong} pixels valid with an error above half a stripe; {100 * valid:.1f} % valid"
          + (f"; {args.baseline_ref}: {old_wrong[0]} such pixels, errors up to {old_wrong[1]:.0f} px" if old_wrong else "")
          + ".\n")
    sf = sofast(C, args.data, baseline)
    if sf:
        print("## SOFAST (OpenCSP facet): agreement with the peer's decoding\n")
        print("| decoder | valid on mask | median abs diff x / y (px) | 99th pct x / y (px) | sigma_xy median x / y (px) |")
        print("|---|---|---|---|---|")
        for name, (cov, med, p99, sig) in sf.items():
            sg = "" if sig is None else f"{sig[0]:.3f} / {sig[1]:.3f}"
            print(f"| {name} | {100 * cov:.2f} % | {med[0]:.4f} / {med[1]:.4f} | {p99[0]:.4f} / {p99[1]:.4f} | {sg} |")
        f99, n99 = sf["fused"][2], sf["finest only"][2]
        print(f"\nFused 99th percentile minus finest-only: {f99[0] - n99[0]:+.4f} / {f99[1] - n99[1]:+.4f} px "
              "(bar: <= +0.005); the peer is not ground truth.\n")
    if args.fringes:
        try:
            for ba in (1.0, 0.05):
                t1, t2, rms, par = fringes_case(args.fringes, args.size, ba)
                print(f"Fringes `precise` (GPL, benchmark only), its own default patterns {par} through the same "
                      f"mirror, B/A {ba:g}: first call {t1:.1f} s (numba compile on the first case), then {t2:.2f} s; "
                      f"RMS {rms:.3f} px against the screen pixel seen.\n")
        except Exception as exc:
            print(f"Fringes did not run: {type(exc).__name__}: {' '.join(str(exc).split())[:200]}\n")
    for n in args.timing_sizes:
        trows = run_timing(n, args.repeat, baseline)
        print(f"## Timing: 48 frames at {n} x {n} ({n * n / 1e6:.1f} MP), ratio to the float32 floor\n")
        ob = f" | {args.baseline_ref} with / without radiometry" if baseline else ""
        print(f"| kind | floor (ms) | with radiometry | without | without / with | valid{ob} |")
        print("|---|---|---|---|---|---|" + ("---|" if baseline else ""))
        for label, _, tf, tr, tn, v, old in trows:
            o = "" if baseline is None else f" | {old[0]:.1f}x / {old[1]:.1f}x"
            print(f"| {label} | {1e3 * tf:.0f} | {tr / tf:.1f}x ({1e3 * tr:.0f} ms) | {tn / tf:.1f}x ({1e3 * tn:.0f} ms) | "
                  f"{tn / tr:.2f} | {v:.3f}{o} |")
        m = decode_peak_rss(n, 0)
        if m:
            print(f"\nPeak memory of one decode ({trows[0][0]}, with radiometry), measured in a process of its own "
                  f"(resident set size, its peak reset after the frames are made): {m['peak_mb'] - m['before_mb']:.0f} MB "
                  f"above the {m['before_mb']:.0f} MB held before it, {(m['peak_mb'] - m['before_mb']) / m['stack_mb']:.1f}x "
                  f"the {m['stack_mb']:.0f} MB frame stack.")
        print()


if __name__ == "__main__":
    main()
