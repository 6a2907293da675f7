"""Throughput over many captures: one process, two worker processes, a 2-worker Dask cluster.

N copies of a rendered capture (a few of them dented) in one folder, judged by
``defectkit.batch.inspect_many`` with the shipped model loaded once per worker, against
the baseline of calling ``defectkit.inspect(path)`` per capture, which loads and verifies
the model every time (what a naive station script does). Same captures, same run.

Run: ``python benchmarks/bench_throughput.py [--n 100] [--size 128]``.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import defectkit
from defectkit import batch
from defectkit.synth import Scene, render


def _scene(size, defects, seed):
    h = size * 3 // 4
    return Scene.model_validate({
        "camera": {"width": size, "height": h, "field_mm": 36.0 * size / 128},
        "part": {"shape": "sphere", "radius_mm": 2000.0, "size_mm": [60.0 * size / 128, 46.0 * size / 128]},
        "textures": [{"type": "orange_peel", "amplitude_um": 0.1, "scale_mm": 1.2, "seed": seed}],
        "sensor": {"bit_depth": 8, "full_well_dn": 200.0, "read_noise_dn": 0.8},
        "defects": defects, "seed": seed})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--size", type=int, default=128)
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp())
    try:
        good = defectkit.write_capture(tmp / "src-good", render(_scene(args.size, [], 21)).capture)
        dent = [{"type": "dent", "center_mm": [3.0, -2.0], "radius_mm": 1.5, "depth_um": 6.0}]
        bad = defectkit.write_capture(tmp / "src-dent", render(_scene(args.size, dent, 5)).capture)
        folder = tmp / "parts"
        folder.mkdir()
        for i in range(args.n):
            shutil.copytree(bad if i % 10 == 0 else good, folder / f"part{i:04d}")
        paths = batch.capture_folders(folder)
        rows = []

        def run(label, fn):
            t0 = time.perf_counter()
            verdicts = fn()
            dt = time.perf_counter() - t0
            rows.append((label, dt, [v.verdict for v in verdicts]))

        run("`defectkit.inspect(path)` per capture (model loaded each time)",
            lambda: [defectkit.inspect(p) for p in paths])
        run("`inspect_many`, 1 process (model loaded once)",
            lambda: [v for _, v in batch.inspect_many(paths, workers=1)])
        run("`inspect_many`, 2 worker processes", lambda: [v for _, v in batch.inspect_many(paths, workers=2)])
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            print("(dask.distributed not installed: no cluster row)")
        else:
            with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl, \
                    Client(cl) as client:
                client.submit(lambda: 0).result()          # workers up before the clock starts
                run("`inspect_many` on a 2-worker Dask LocalCluster",
                    lambda: [v for _, v in batch.inspect_many(paths, scheduler=client)])
        ref = rows[0][2]
        base = rows[0][1]
        w, h = args.size, args.size * 3 // 4
        print(f"# bench_throughput: {args.n} captures of {w} x {h} px, 48 frames, 10 % dented, shipped model\n")
        print("| how | time (s) | captures/s | speed-up over the baseline | verdicts equal |")
        print("|---|---|---|---|---|")
        for label, dt, verdicts in rows:
            print(f"| {label} | {dt:.2f} | {args.n / dt:.1f} | {base / dt:.2f} | {verdicts == ref} |")
        print(f"\nverdicts: {ref.count('pass')} pass, {ref.count('fail')} fail, {ref.count('error')} error "
              f"(of {args.n}; {sum(i % 10 == 0 for i in range(args.n))} dented copies).")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
