"""Integrators: speed against error, on synthetic fields and on public benchmark data.

Two parts, one run:

1. ``--size`` x ``--size`` (default 1024) slopes of a smooth analytic surface: time and
   RMS height error of each method, beside the cost of one 2-D DCT of the same size
   (the DCT Poisson solve is two of them plus a division; goal <= 5x one DCT).
2. DiLiGenT normal maps (``shared/data/normal-integration/bini_diligent``) through
   ``integrate_normals`` (perspective, the recommended default), scored with BiNI's
   metric (median scaling, mean absolute depth error, mm), beside BiNI's published errors.

3. Queau's analytic vase (orthographic, masked) through ``integrate``: RMS height error.

Every method's error against its time goes into one figure (``--plots``).

Run: ``python benchmarks/bench_reconstruct.py [--size 1024] [--data ../shared/data] [--plots DIR]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from _common import add_plot_option, figure, loglog, save, timed  # noqa: E402  (benchmarks/ is the script's folder)

from defectkit.reconstruct import integrate, integrate_normals

BINI_PUBLISHED = {"bear": 0.334, "buddha": 1.098, "cat": 0.074, "cow": 0.058, "goblet": 9.018,
                  "harvest": 1.838, "pot1": 0.635, "pot2": 0.220, "reading": 0.257}




def synthetic(n):
    h = 40.0 / (n - 1)
    y, x = np.mgrid[0:n, 0:n].astype(np.float64) * h
    z = 0.05 * np.sin(x / 6.0) * np.cos(y / 9.0) + 0.002 * (x - 20) ** 2
    gx = 0.05 / 6.0 * np.cos(x / 6.0) * np.cos(y / 9.0) + 0.004 * (x - 20)
    gy = -0.05 / 9.0 * np.sin(x / 6.0) * np.sin(y / 9.0)
    return z, gx, gy, h


def part_synthetic(n, repeat):
    from scipy.fft import dctn

    z, gx, gy, h = synthetic(n)
    ref = z - z.mean()
    dctn(gx, type=2, norm="ortho", workers=-1)     # warm-up: FFT planning is not the transform
    integrate(gx, gy, method="dct", spacing=(h, h))
    t_dct, _ = timed(lambda: dctn(gx, type=2, norm="ortho", workers=-1), max(repeat, 3))
    rows = [("one 2-D DCT-II (baseline)", t_dct, None)]
    for method, kw in (("dct", {}), ("fc", {}), ("lsq", {}), ("fem", {})):
        if method == "fem" and n > 512:
            # P1 assembly is O(n^2) too, but its direct solve on 1 MP takes minutes: time it
            # at 512^2 and say so.
            zz, ggx, ggy, hh = synthetic(512)
            t, out = timed(lambda: integrate(ggx, ggy, method="fem", spacing=(hh, hh)))
            err = np.sqrt(np.mean((out - (zz - zz.mean())) ** 2))
            rows.append(("fem (512 x 512)", t, err))
            continue
        t, out = timed(lambda: integrate(gx, gy, method=method, spacing=(h, h), **kw), repeat)
        rows.append((method, t, np.sqrt(np.mean((out - ref) ** 2))))
    print(f"## {n} x {n} synthetic slopes (heights up to {np.ptp(z):.3f} mm, spacing {h * 1e3:.1f} µm)\n")
    print("| method | time (s) | ratio to one DCT | RMS height error (µm) |")
    print("|---|---|---|---|")
    for name, t, err in rows:
        e = "" if err is None else f"{err * 1e3:.4f}"
        print(f"| {name} | {t:.3f} | {t / t_dct:.1f} | {e} |")
    print()
    return rows


def part_convergence():
    """RMS error of a smooth bump at three spacings and the observed order per method."""
    print("## Convergence order (Gaussian bump on 4 x 4 mm, RMS height error)\n")
    print("| method | n = 33 | n = 65 | n = 129 | observed order |")
    print("|---|---|---|---|---|")
    for method in ("dct", "lsq", "fem", "fc"):
        errs = []
        for n in (33, 65, 129):
            h = 4.0 / (n - 1)
            y, x = np.mgrid[0:n, 0:n].astype(np.float64) * h
            e = np.exp(-((x - 2.1) ** 2 + (y - 1.9) ** 2) / 0.5)
            gx, gy = -2 * (x - 2.1) / 0.5 * e, -2 * (y - 1.9) / 0.5 * e
            out = integrate(gx, gy, method=method, spacing=(h, h))
            errs.append(float(np.sqrt(np.mean((out - (e - e.mean())) ** 2))))
        order = np.log2(errs[1] / errs[2])
        print(f"| {method} | {errs[0]:.2e} | {errs[1]:.2e} | {errs[2]:.2e} | {order:.2f} |")
    print()


def _method(name):
    """(method, robust) of a benchmark label: `lsq` is the robust default, `lsq-plain` without weights."""
    return ("lsq", False) if name == "lsq-plain" else (name, name == "lsq")


def load_diligent(folder: Path):
    import cv2

    n = cv2.imread(str(folder / "normal_map.png"), cv2.IMREAD_UNCHANGED)[..., ::-1].astype(np.float64)
    n = n / 65535.0 * 2.0 - 1.0
    # BiNI's data: x right, y up, z toward the camera; ours (OpenCV): x right, y down, z forward.
    n[..., 1] *= -1
    n[..., 2] *= -1
    mask = cv2.imread(str(folder / "mask.png"), cv2.IMREAD_UNCHANGED)
    mask = (mask[..., 0] if mask.ndim == 3 else mask) > 0
    K = np.loadtxt(folder / "K.txt")
    depth = np.load(folder / "depth_gt.npz")["depth_gt"].astype(np.float64)
    return n, mask, K, depth


def bini_error(est, gt, mask):
    sel = mask & np.isfinite(gt) & np.isfinite(est)
    s = np.nanmedian(gt[sel] / est[sel])
    return float(np.nanmean(np.abs(s * est[sel] - gt[sel])))


def part_diligent(data: Path, methods):
    root = data / "normal-integration" / "bini_diligent"
    if not root.is_dir():
        print(f"(DiLiGenT data not found at {root}; part 2 skipped)")
        return {}
    print("## DiLiGenT (perspective `integrate_normals`, BiNI's metric: mean |s est - gt|, mm)\n")
    print("`lsq` is the default (robust, discontinuity-preserving); `lsq-plain` the same least squares without "
          "robust weights; `dct` the plain Poisson solve; `fc` Frankot-Chellappa; `fem` P1 elements.\n")
    head = " | ".join(f"{m} error (mm) | {m} time (s)" for m in methods)
    print(f"| object | BiNI published (mm) | {head} |")
    print("|---|---|" + "---|---|" * len(methods))
    totals = {m: [0.0, 0.0] for m in methods}
    for obj in BINI_PUBLISHED:
        n, mask, K, gt = load_diligent(root / obj)
        cells = []
        for m in methods:
            method, robust = _method(m)
            t, depth = timed(lambda: integrate_normals(n, mask, K=K, method=method, robust=robust))
            e = bini_error(depth, gt, mask)
            totals[m][0] += e
            totals[m][1] += t
            cells.append(f"{e:.3f} | {t:.2f}")
        print(f"| {obj} | {BINI_PUBLISHED[obj]:.3f} | " + " | ".join(cells) + " |")
    k = len(BINI_PUBLISHED)
    cells = " | ".join(f"{totals[m][0] / k:.3f} | {totals[m][1]:.2f} (all nine)" for m in methods)
    print(f"| **mean** | {np.mean(list(BINI_PUBLISHED.values())):.3f} | {cells} |")
    print()
    return {m: (totals[m][1], totals[m][0] / k) for m in methods}


def part_vase(data: Path, methods):
    import scipy.io as sio

    f = data / "normal-integration" / "queau_vase" / "vase.mat"
    if not f.is_file():
        print(f"(vase data not found at {f}; part 3 skipped)")
        return {}
    d = sio.loadmat(f)
    mask = d["mask"] > 0
    truth = np.where(mask, d["u"], np.nan)
    print("## Queau's analytic vase (320 x 320, masked, orthographic; RMS height error after removing the mean)\n")
    print("| method | time (s) | RMS error (px units) | error / height range |")
    print("|---|---|---|---|")
    out = {}
    for m in methods:
        method, robust = _method(m)
        # The file's p = du/drow, q = du/dcol.
        t, z = timed(lambda: integrate(d["q"], d["p"], mask, method=method, robust=robust), 2)
        e = z[mask] - (truth[mask] - truth[mask].mean())
        e -= e.mean()
        rms = float(np.sqrt(np.mean(e ** 2)))
        out[m] = (t, rms)
        print(f"| {m} | {t:.3f} | {rms:.4f} | {rms / np.ptp(truth[mask]):.1e} |")
    print()
    return out


def plot(synth_rows, n, dili, vase, plots):
    fig, axes = figure(ncols=3, figsize=(12, 3.8))
    panels = [(f"synthetic {n} x {n} (RMS µm)", {r[0]: (r[1], r[2] * 1e3) for r in synth_rows if r[2] is not None}),
              ("DiLiGenT, nine objects (mean abs mm)", dili), ("Queau vase (RMS)", vase)]
    for ax, (title, pts) in zip(axes, panels):
        for i, (m, (t, e)) in enumerate(pts.items()):
            ax.scatter(t, max(e, 1e-9), color=f"C{i}")
            ax.annotate(m, (t, max(e, 1e-9)), fontsize=7, xytext=(3, 3), textcoords="offset points")
        loglog(ax)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("error")
        ax.set_title(title, fontsize=9)
    if dili:
        axes[1].axhline(np.mean(list(BINI_PUBLISHED.values())), color="k", ls="--", lw=0.8)
        axes[1].annotate("BiNI published (not run here)", (axes[1].get_xlim()[0], np.mean(list(BINI_PUBLISHED.values()))),
                         fontsize=7, xytext=(3, 3), textcoords="offset points")
    save(fig, plots, "integrators-error.png", "integrators: error against time")


def reading(synth_rows, dili, vase):
    d = dict((r[0], r) for r in synth_rows)
    print("Reading the tables:")
    if "dct" in d:
        print(f"- The DCT Poisson solve costs {d['dct'][1] / synth_rows[0][1]:.1f}x one 2-D DCT of the same size "
              "(goal <= 5x); with holes it runs preconditioned CG on the masked problem instead.")
    if "fc" in d:
        print(f"- Frankot-Chellappa's periodic continuation costs {d['fc'][2] * 1e3:.1f} µm RMS on this non-periodic "
              "surface; the other methods reach the discretisation error.")
    if "lsq" in dili:
        t, e = dili["lsq"]
        bini = np.mean(list(BINI_PUBLISHED.values()))
        print(f"- DiLiGenT: the default `integrate_normals` (robust, discontinuity-preserving sparse LSQ) has a mean "
              f"error of {e:.3f} mm against BiNI's published {bini:.2f} mm, in {t:.1f} s for all nine objects. BiNI's "
              "own code was not run here (no copy of it may be fetched); the data README records 23-34 s for it "
              "on a 2-core machine, so the comparison of time is against that record, not a run beside ours.")
        others = [f"`{m}` {dili[m][1]:.3f} mm in {dili[m][0]:.1f} s" for m in dili if m != "lsq"]
        if others:
            print(f"- Without robust weights the errors are larger ({', '.join(others)}): the objects' depth "
                  "discontinuities are what the robust weights handle.")
    if vase:
        cells = ", ".join(f"`{m}` {vase[m][1]:.4f} in {vase[m][0]:.2f} s" for m in sorted(vase, key=lambda m: vase[m][1]))
        print(f"- The vase (smooth, masked; RMS error, best first): {cells}. Its slopes are steep at the "
              "silhouette, where the robust weights discount the worst-integrable edges.")
    print()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    ap.add_argument("--methods", default="lsq,lsq-plain,dct,fc,fem", help="methods for the public data")
    add_plot_option(ap)
    args = ap.parse_args(argv)
    methods = args.methods.split(",")
    rows = part_synthetic(args.size, args.repeat)
    part_convergence()
    dili = part_diligent(args.data, methods)
    vase = part_vase(args.data, methods)
    reading(rows, dili, vase)
    plot(rows, args.size, dili, vase, args.plots)


if __name__ == "__main__":
    main()
