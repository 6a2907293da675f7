"""The shipped model on an independent set synthesised in the run.

``--n`` captures of the default distribution (seed 2; the model was trained on seed 1)
are rendered (mirrors traced exactly, rough conductors and paints by Mitsuba), then
``defectkit.classifiers.evaluate`` scores them with ``models/default``: image- and
pixel-level ROC AUC, false alarms on good parts, recall per defect type, and latency per
capture beside the cost of reading the capture from disk (same run).

Run: ``python benchmarks/bench_model.py [--n 200] [--plots DIR] [--data DIR]``; with ``--data``
the renders are kept there and reused by a later run whose ``--n`` and ``--seed`` they match
(the synthesiser is deterministic per seed: the same captures, to the manifest's sha256).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path


from _common import add_plot_option, timed  # noqa: E402  (benchmarks/ is the script's folder)

import defectkit


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--data", type=Path, default=None, help="keep the renders here (reused when they match)")
    add_plot_option(ap)
    args = ap.parse_args(argv)
    from defectkit.classifiers import default_model_dir, load
    from defectkit.classifiers.training import evaluate
    from defectkit.synth.dataset import generate

    tmp = Path(tempfile.mkdtemp())
    data = args.data if args.data is not None else tmp / "eval"
    try:
        t0 = time.perf_counter()
        if _matches(data, args.n, args.seed):
            how = f"renders reused from an earlier run ({data})"
        else:
            generate(data, args.n, seed=args.seed, progress=False)
            how = f"rendered in {time.perf_counter() - t0:.0f} s"
        res = evaluate(data, default_model_dir(), out=tmp / "out", progress=False)
        first = sorted(data.glob("*/capture.json"))[0].parent
        t_read, _ = timed(lambda: defectkit.read_capture(first), 5)
        card = load(default_model_dir()).card
        print(f"# bench_model: shipped model `{card.name}` on {args.n} new captures (seed {args.seed}, {how})\n")
        lat = res["latency_ms_per_capture"]
        f = lambda k: f"{res[k]:.3f}" if res.get(k) is not None else "-"  # noqa: E731
        ci = lambda k: "[{:.3f}, {:.3f}]".format(*res[k]) if res.get(k) else ""  # noqa: E731
        print("| image ROC AUC [95 % CI] | whitened matched filter: image ROC AUC [95 % CI] | pixel ROC AUC "
              "| pixel AP | false calls on good parts (n) [95 % CI] | recall on defective parts (n) [95 % CI] "
              "| latency per capture, median / p95 (ms) | latency / read |")
        print("|---|---|---|---|---|---|---|---|")
        print(f"| {f('image_roc_auc')} {ci('image_roc_auc_ci')} | {f('matched_filter_image_roc_auc')} "
              f"{ci('matched_filter_image_roc_auc_ci')} | {f('pixel_roc_auc')} | {f('pixel_average_precision')} | "
              f"{f('false_alarm_rate')} ({res['n_good']}) {ci('false_alarm_rate_ci')} | {f('image_recall')} "
              f"({res['n_defective']}) {ci('image_recall_ci')} | {lat['median']:.0f} / {lat['p95']:.0f} | "
              f"{lat['median'] / (t_read * 1e3):.0f} |")
        print("\nFalse calls per material: " + ", ".join(
            f"{m} {v['false_alarms']} of {v['n_good']}" for m, v in res["false_alarms_per_material"].items()
            if v["n_good"]) + ".")
        print("\nRecall per defect type: " + ", ".join(f"{k} {v:.2f}" for k, v in sorted(res["recall_per_type"].items()))
              + f" (threshold {res['threshold']:.3f}, set in training for a 2 % part-level false-call rate"
              + (f" at {card.threshold_tiles:g} judged tiles and moved with each part's count: "
                 f"{res['threshold_per_capture']['min']:.3f}-{res['threshold_per_capture']['max']:.3f} over these parts"
                 if "threshold_per_capture" in res else "") + "). "
              "The matched filter is the textbook baseline (`features.matched_filter_z`, whitened by the part's own "
              "curvature spectrum), which the shipped model also reads as its `matched` feature family; rates carry "
              "Clopper-Pearson intervals, AUCs bootstrap intervals over the parts. The set is the training "
              "distribution's (another seed): read it beside the transfer table below.\n")
        print(f"The model is trained over its distribution's footprints (128 x 96 px at {card.pixel_mm[0]:.3g}-"
              f"{card.pixel_mm[1]:.3g} mm per pixel) on the canonical feature grid of {card.feature_spec['grid_mm']:g} "
              f"mm per pixel (16-pixel tiles of {16 * card.feature_spec['grid_mm']:g} mm); it judges "
              f"{card.accepts_pixel_mm[0]:.3g}-{card.accepts_pixel_mm[1]:.3g} mm per pixel "
              "(`bench_scales.py`: one model at four scales). Rebuild: see `models/README.md`.\n")
        if args.plots is not None and (tmp / "out" / "roc_pr.png").exists():
            args.plots.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(tmp / "out" / "roc_pr.png", args.plots / "model-roc.png")
            print(f"![shipped model: ROC and precision-recall]({(args.plots / 'model-roc.png').as_posix()})\n")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _matches(folder, n, seed) -> bool:
    """Whether ``folder`` holds the ``n`` captures that ``generate(folder, n, seed=seed)``
    renders: the default distribution, every scene the one ``sample_scene`` draws for
    ``(seed, index)``, and every capture present."""
    import json

    from defectkit.synth.dataset import Distribution, default_distribution, sample_scene

    folder = Path(folder)
    man, dj = folder / "manifest.jsonl", folder / "distribution.json"
    if not (man.exists() and dj.exists()):
        return False
    dist = default_distribution()
    if Distribution.model_validate_json(dj.read_text()) != dist:
        return False
    rows = sorted((json.loads(x) for x in man.read_text().splitlines() if x.strip()), key=lambda r: r["id"])
    return len(rows) == n and all(
        r["id"] == i and r["scene"] == sample_scene(dist, seed, i).model_dump(mode="json")
        and (folder / r["path"] / "capture.json").exists() for i, r in enumerate(rows))


if __name__ == "__main__":
    main()
