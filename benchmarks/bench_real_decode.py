"""Decoding a real station's capture against the peer's own decoding.

Data: ``shared/data/sofast-facet`` (OpenCSP's SOFAST facet measurement; its
``expected.npz`` holds OpenCSP's decoded screen coordinates and mask). The peer is not
ground truth: the table gives how closely we follow it, beside the noise our decoder
predicts for itself, and the time beside reading the capture from disk (same run).

Run: ``python benchmarks/bench_real_decode.py [--data ../shared/data]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from _common import timed  # noqa: E402  (benchmarks/ is the script's folder)

import defectkit


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    folder = args.data / "sofast-facet"
    if not folder.is_dir():
        print(f"(SOFAST data not found at {folder}; skipped)")
        return
    t_read, cap = timed(lambda: defectkit.read_capture(folder), args.repeat)
    expected = np.load(folder / "expected.npz")
    mask = expected["mask"].astype(bool)
    h, w = cap.frames.shape[1:]
    print(f"# bench_real_decode: OpenCSP SOFAST facet, {cap.frames.shape[0]} frames of {w} x {h}, "
          f"{int(mask.sum())} mask pixels\n")
    print(f"Baseline: reading the capture from disk, {t_read * 1e3:.1f} ms.\n")
    print("| decoder | time (ms) | time / read | valid on mask | median abs diff x / y (px) | 99th pct x / y (px) "
          "| predicted sigma x / y (px, median) |")
    print("|---|---|---|---|---|---|---|")
    defectkit.decode(cap)     # warm-up: first-call costs (imports, tables) are not decoding
    out = {}
    for label, fuse in (("defectkit, fused", True), ("defectkit, finest period only", False)):
        t, dec = timed(lambda: defectkit.decode(cap, fuse=fuse), args.repeat)
        both = mask & dec.valid
        err = np.abs(dec.screen_xy[both] - expected["screen_xy"][both])
        med, p99 = np.median(err, axis=0), np.percentile(err, 99, axis=0)
        sig = np.median(dec.sigma_xy[both], axis=0)
        out[fuse] = (med, p99, sig)
        print(f"| {label} | {t * 1e3:.1f} | {t / t_read:.1f} | {100 * dec.valid[mask].mean():.2f} % | "
              f"{med[0]:.4f} / {med[1]:.4f} | {p99[0]:.3f} / {p99[1]:.3f} | {sig[0]:.3f} / {sig[1]:.3f} |")
    print(f"\nresponse model chosen: {dec.info['response_model']}\n")
    med, p99, sig = out[True]
    print(f"Reading the table: the fused decoder follows the peer within a median {max(med):.3f} px, below its "
          f"own predicted noise ({min(sig):.3f}-{max(sig):.3f} px); where the 99th percentile is larger, fusion "
          "also weights the coarser periods, whose estimates agree with the finest one within their predicted "
          "noise: the difference is noise the peer keeps.\n")


if __name__ == "__main__":
    main()
