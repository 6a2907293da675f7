"""Teach-in at one station: taught on N good parts, judged on held-out good and defective ones.

Issue 15's must-show: "taught on 20 good captures of one station at a 5 % target (2 % needs
>= 49), at least 100 held-out good parts pass at that rate and its defective parts fail."

A station inspects one product: here a polished (mirror) or painted door-panel-like
cylinder (radius 1.8-2.2 m) at 0.2 mm per pixel, 128 x 96 px, with its own orange peel
(0.1-0.2 µm at 1-1.5 mm) and waviness (0.5-1.5 µm at 15-25 mm). Per station three sets are
rendered (mirror parts with the exact tracer, about 1 s each; painted ones with Mitsuba,
12-29 s each on 2 cores, so the default runs the mirror station alone): ``--teach`` good parts
(seed 31), ``--good`` held-out good parts (seed 32) and ``--defective`` parts with one or two
of the default distribution's defects (seed 33). ``teach`` learns on the first set at
``--rate``; every held-out part then goes through ``defectkit.inspect`` with the taught
model, and with the shipped model for comparison. Beside them the whitened matched filter,
its threshold the same rule's (the ``1 - rate`` upper quantile of the taught parts' largest
z). Rates carry Clopper-Pearson intervals; ``error`` verdicts are counted apart (an error is
never a pass).

Run: ``python benchmarks/bench_teach.py [--teach 20] [--good 100] [--defective 40]
[--stations mirror,paint] [--data DIR]`` (``--data`` keeps the renders for a rerun).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import rate_cell  # noqa: E402  (benchmarks/ is the script's folder)

PIXEL_MM = 0.2


def station_distribution(material: str, good_fraction: float):
    from defectkit.synth.dataset import MaterialChoice, default_distribution

    mat = {"paint": MaterialChoice(type="paint", alpha=(0.0, 0.0), diffuse=(0.18, 0.22)),
           "mirror": MaterialChoice(type="mirror")}[material]
    return default_distribution().model_copy(update={
        "width": 128, "height": 96, "pixel_mm": (PIXEL_MM, PIXEL_MM), "good_fraction": good_fraction,
        "materials": (mat,), "shapes": ("cylinder",), "radius_mm": (1800.0, 2200.0),
        "orange_peel_um": (0.1, 0.2), "orange_peel_mm": (1.0, 1.5),
        "waviness_um": (0.5, 1.5), "waviness_mm": (15.0, 25.0), "read_noise_dn": (0.8, 1.2)})


def _folders(d):
    import json

    rows = [json.loads(x) for x in (Path(d) / "manifest.jsonl").read_text().splitlines() if x.strip()]
    return [Path(d) / r["path"] for r in sorted(rows, key=lambda r: r["id"])]


def _render(root, material, args):
    from defectkit.synth.dataset import generate

    sets = {"teach": (args.teach, 31, 1.0), "good": (args.good, 32, 1.0), "defective": (args.defective, 33, 0.0)}
    out = {}
    for name, (n, seed, gf) in sets.items():
        d = root / material / name
        if not (d / "manifest.jsonl").is_file() or len(_folders(d)) != n:
            shutil.rmtree(d, ignore_errors=True)
            generate(d, n, seed=seed, dist=station_distribution(material, gf), progress=False)
        out[name] = _folders(d)
    return out


def _judge(folders, taught, shipped):
    """Per capture: the taught and shipped models' verdicts and the filter's image score."""
    import defectkit
    from defectkit.classifiers.training import capture_maps, matched_image_score

    rows = []
    for f in folders:
        cap = defectkit.read_capture(f)
        vt = defectkit.inspect(cap, model=taught)
        vs = defectkit.inspect(cap, model=shipped)
        fm, _, _ = capture_maps(cap, taught.spec)
        rows.append({"taught": vt.verdict, "shipped": vs.verdict, "matched": matched_image_score(fm, taught.spec),
                     "ms": vt.timing_ms.get("total", float("nan"))})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--teach", type=int, default=20)
    ap.add_argument("--good", type=int, default=100)
    ap.add_argument("--defective", type=int, default=40)
    ap.add_argument("--rate", type=float, default=0.05, help="teach-in's target part-level false-call rate")
    ap.add_argument("--stations", default="mirror", help="comma-separated: mirror, paint")
    ap.add_argument("--data", type=Path, default=None, help="keep the renders here (reused when complete)")
    args = ap.parse_args(argv)
    import defectkit
    from defectkit.classifiers import default_model_dir, load
    from defectkit.classifiers.training import capture_maps, matched_image_score, teach

    shipped = load(default_model_dir())
    root = args.data or Path(tempfile.mkdtemp())
    stations = [s for s in args.stations.split(",") if s]
    results = {}
    try:
        for material in stations:
            t0 = time.perf_counter()
            sets = _render(root, material, args)
            t_render = time.perf_counter() - t0
            t0 = time.perf_counter()
            taught = load(teach(sets["teach"], root / material / "model", false_call_rate=args.rate,
                                overwrite=True, progress=False))
            t_teach = time.perf_counter() - t0
            z_taught = [matched_image_score(capture_maps(defectkit.read_capture(f), taught.spec)[0], taught.spec)
                        for f in sets["teach"]]
            zt = float(np.quantile(z_taught, 1 - args.rate, method="higher"))
            results[material] = dict(good=_judge(sets["good"], taught, shipped),
                                     bad=_judge(sets["defective"], taught, shipped), zt=zt,
                                     thr=taught.card.threshold, t_render=t_render, t_teach=t_teach,
                                     warnings=taught.card.metrics.get("warnings", []))
    finally:
        if args.data is None:
            shutil.rmtree(root, ignore_errors=True)

    print(f"# bench_teach: taught on {args.teach} good parts of one station at a {args.rate:g} part-level target, "
          f"judged on {args.good} held-out good and {args.defective} defective parts ({PIXEL_MM:g} mm per pixel, "
          "128 x 96 px)\n")
    print("| station | detector | threshold | held-out good parts passed (n) [95 % CI] | false calls (n) [95 % CI] "
          "| errors on good parts | defective parts failed (n) [95 % CI] |")
    print("|---|---|---|---|---|---|---|")
    for material, r in results.items():
        ng, nb = len(r["good"]), len(r["bad"])
        for name, key, thr in ((f"teach-in ({args.teach} parts)", "taught", f"{r['thr']:.3g}"),
                               ("shipped model", "shipped", f"{shipped.card.threshold:.3g}" + (
                                   f" at {shipped.card.threshold_tiles:g} tiles (moved with the part's count)"
                                   if shipped.card.threshold_log_slope > 0 else ""))):
            passed = sum(g[key] == "pass" for g in r["good"])
            fails = sum(g[key] == "fail" for g in r["good"])
            errors = sum(g[key] == "error" for g in r["good"])
            caught = sum(b[key] == "fail" for b in r["bad"])
            print(f"| {material} | {name} | {thr} | {rate_cell(passed, ng)} | {rate_cell(fails, ng)} | {errors} "
                  f"| {rate_cell(caught, nb)} |")
        zg = np.array([g["matched"] for g in r["good"]])
        zb = np.array([b["matched"] for b in r["bad"]])
        fz = int(np.sum(zg > r["zt"]))
        print(f"| {material} | whitened matched filter, threshold from the taught parts | {r['zt']:.3g} "
              f"| {rate_cell(ng - fz, ng)} | {rate_cell(fz, ng)} | - | {rate_cell(int(np.sum(zb > r['zt'])), nb)} |")
    print()
    for material, r in results.items():
        ms = np.array([g["ms"] for g in r["good"] + r["bad"]])
        note = f" Card warnings: {'; '.join(r['warnings'])}." if r["warnings"] else " The card carries no warning."
        print(f"- {material}: rendered in {r['t_render']:.0f} s; teach-in (decode, features and the cross-fitted "
              f"one-class model of {args.teach} captures) {r['t_teach']:.1f} s, {r['t_teach'] / args.teach:.2f} s "
              f"per capture; inspect with the taught model, median {np.median(ms):.0f} ms per capture.{note}")
    print(f"\nA part passes when `inspect` says pass; fail and error both count against a good part "
          f"(error apart). With N taught parts the smallest resolvable part-level rate is 1/(N+1) = "
          f"{1 / (args.teach + 1):.3f}; the card records it, and warns where it exceeds the target.\n")


if __name__ == "__main__":
    main()
