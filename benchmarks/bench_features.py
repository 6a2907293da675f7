"""Feature extraction on a 1024 x 1024 field: time per family, against naive per-tile loops.

The field is a painted-panel-like surface (a gentle curvature, orange-peel texture and a
dent) given directly as part-frame slopes on a 40 µm grid, with reflectance and
modulation maps; decoding and normals are not part of this benchmark.

For LBP and GLCM the baseline is what a user would write with scikit-image: a loop over
tiles calling ``local_binary_pattern`` + ``np.histogram`` and ``graycomatrix`` +
``graycoprops`` per tile, timed in the same run. The dense families have no per-tile
baseline; their time is given beside the cost of one Gaussian filter of the field.

Run: ``python benchmarks/bench_features.py [--size 1024]``.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np

from _common import timed  # noqa: E402  (benchmarks/ is the script's folder)

from defectkit.features import FeatureSpec, feature_maps, tile_features
from defectkit.features import FAMILIES
from defectkit.features import GLCM_PROPERTIES, quantize
from defectkit.geometry import NormalField, PartFrame


class _Decoded:
    def __init__(self, reflectance, modulation):
        self.reflectance = reflectance
        self.modulation = modulation


def field(n, rng):
    dx = 0.04
    v, u = np.mgrid[0:n, 0:n].astype(np.float64)
    x, y = (u - n / 2) * dx, -(v - n / 2) * dx
    # Orange peel: band-limited slope noise of ~30 µrad rms; a 3 µm dent of sigma 0.8 mm.
    from scipy.ndimage import gaussian_filter

    peel = gaussian_filter(rng.normal(size=(n, n)), 6.0)
    peel *= 3e-5 / peel.std()
    e = 3e-3 * np.exp(-((x - 4) ** 2 + (y - 2) ** 2) / (2 * 0.8 ** 2))
    gx = -x / 3000.0 + peel + (x - 4) / 0.64 * e
    gy = -y / 3000.0 + np.roll(peel, 7, axis=0) + (y - 2) / 0.64 * e
    pos = np.stack([x, y, np.zeros_like(x)], -1)
    nf = NormalField(normal=np.zeros((n, n, 3)), position=pos, valid=np.ones((n, n), bool),
                     slopes=np.stack([gx, gy], -1), height=np.zeros((n, n)),
                     frame=PartFrame(origin=np.zeros(3), R=np.eye(3)), iterations=0, final_change_mm=0.0)
    refl = 0.4 + 0.002 * rng.normal(size=(n, n))
    mod = np.stack([0.95 + 0.005 * rng.normal(size=(n, n))] * 2, -1)
    return _Decoded(refl, mod), nf




def naive_lbp(z, mask, tile, radii):
    from skimage.feature import local_binary_pattern

    H, W = z.shape
    out = []
    img = np.clip(np.rint(np.where(mask, z, 0) / 0.25), -32000, 32000).astype(np.int32)
    for i in range(H // tile):
        for j in range(W // tile):
            sub = img[i * tile:(i + 1) * tile, j * tile:(j + 1) * tile]
            row = []
            for R in radii:
                P = 8 * R
                codes = local_binary_pattern(sub, P, R, method="uniform")
                row.append(np.histogram(codes, bins=P + 2, range=(0, P + 2), density=True)[0])
            out.append(np.concatenate(row))
    return np.array(out)


def naive_glcm(q, tile, levels, distances, angles):
    from skimage.feature import graycomatrix, graycoprops

    H, W = q.shape
    out = []
    for i in range(H // tile):
        for j in range(W // tile):
            sub = np.clip(q[i * tile:(i + 1) * tile, j * tile:(j + 1) * tile], 0, levels - 1).astype(np.uint8)
            g = graycomatrix(sub, distances, angles, levels=levels, symmetric=True, normed=True)
            out.append(np.concatenate([graycoprops(g, p).mean(axis=1) for p in GLCM_PROPERTIES]))
    return np.array(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1024)
    args = ap.parse_args(argv)
    n = args.size
    rng = np.random.default_rng(0)
    dec, nf = field(n, rng)
    spec = FeatureSpec()
    from scipy.ndimage import gaussian_filter

    t_gauss, _ = timed(lambda: gaussian_filter(nf.slopes[..., 0], 2.0), 3)
    t_all, fm = timed(lambda: feature_maps(dec, nf, spec=spec))
    t_tiles, tf = timed(lambda: tile_features(fm, spec=spec))
    rows = []
    for fam in FAMILIES:
        s = FeatureSpec(families=(fam,))
        t_m, fmm = timed(lambda: feature_maps(dec, nf, spec=s))
        t_t, _ = timed(lambda: tile_features(fmm, spec=s))
        rows.append((fam, t_m, t_t))
    z = fm.maps[f"curv_s{spec.scales_mm[0]:g}"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t_lbp_naive, _ = timed(lambda: naive_lbp(z, fm.mask, spec.tile_px, spec.lbp_radii))
    from defectkit.features import glcm_properties, glcm_tiles, lbp_histograms

    t_lbp, _ = timed(lambda: lbp_histograms(z, fm.mask, spec.tile_px, radii=spec.lbp_radii), 3)
    q = quantize(z, fm.mask, spec.glcm_levels, lo=-spec.glcm_range_z, hi=spec.glcm_range_z)
    ang = tuple(np.deg2rad(spec.glcm_angles_deg))
    t_glcm_naive, _ = timed(lambda: naive_glcm(q, spec.tile_px, spec.glcm_levels, spec.glcm_distances, ang))
    t_glcm, _ = timed(lambda: glcm_properties(glcm_tiles(q, spec.tile_px, spec.glcm_levels,
                                                          distances=spec.glcm_distances, angles=ang)), 3)
    print(f"# bench_features: {n} x {n} field, default FeatureSpec (tile {spec.tile_px} px, "
          f"{len(tf.names)} features, {tf.X.shape[0]} tiles)\n")
    print("| what | time (s) | ratio |")
    print("|---|---|---|")
    print(f"| baseline: one Gaussian filter (sigma 2 px) of one slope map | {t_gauss:.3f} | 1.0 |")
    print(f"| all default maps (`feature_maps`) | {t_all:.3f} | {t_all / t_gauss:.1f} |")
    print(f"| all tile features (`tile_features`) | {t_tiles:.3f} | {t_tiles / t_gauss:.1f} |")
    for fam, t_m, t_t in rows:
        print(f"| family `{fam}`: maps + tiles | {t_m + t_t:.3f} | {(t_m + t_t) / t_gauss:.1f} |")
    print()
    print("| per-tile texture statistics | defectkit (s) | scikit-image per-tile loop (s) | speed-up |")
    print("|---|---|---|---|")
    print(f"| LBP histograms, radii {spec.lbp_radii} | {t_lbp:.3f} | {t_lbp_naive:.3f} | {t_lbp_naive / t_lbp:.1f}x |")
    print(f"| GLCM + 7 Haralick properties, {len(spec.glcm_distances)} distances x {len(ang)} angles | "
          f"{t_glcm:.3f} | {t_glcm_naive:.3f} | {t_glcm_naive / t_glcm:.1f}x |")
    fam_t = {fam: t_m + t_t for fam, t_m, t_t in rows}
    print(f"\nReading the tables: the full default extraction costs {t_all:.2f} s for the maps and {t_tiles:.2f} s "
          f"for the tile matrix at {n} x {n}; each family alone costs {min(fam_t.values()):.3f}-"
          f"{max(fam_t.values()):.3f} s (most: {max(fam_t, key=fam_t.get)}), and a model's spec names only the "
          f"families it needs. Whole-image LBP and GLCM with one `bincount` per tile grid are "
          f"{t_lbp_naive / t_lbp:.1f}x and {t_glcm_naive / t_glcm:.1f}x scikit-image called per tile, and equal its "
          "GLCM values to 1e-12 (test); masks, tile borders and constant tiles are handled in one place.")


if __name__ == "__main__":
    main()
