"""Screen pose: the marker method against the fringe flat-mirror method (issue 16, item 7).

One station geometry for both (``synth.station.mirror_station``: mirror 500 mm from the
camera, screen 500 mm from the mirror, 1920 x 1080 px at 0.25 mm), the same five mirror
poses (tilts up to 6°, shifts up to 40 mm):

1. Marker method, exact corners plus 0.1 px noise, ``--trials`` solves: time per solve,
   pose error and the fraction of errors within 2 sigma of the solver's covariance.
   The camera (1280 x 960, 300 mm field on the mirror) sees the whole screen.
2. Marker method from rendered images (ChArUco 22 x 12 squares of 80 px): detection plus
   solve, per solve, and its pose error.
3. The fringe method (``calibrate_screen``) on its own test setup (128 x 96 camera, 40 mm
   field, 8-step phase shifts at three periods): decode and solve times and pose error.
   Skip it with ``--no-fringe`` (it takes minutes).

Run: ``python benchmarks/bench_calibrate.py [--trials 50] [--no-fringe]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def _err(R_true, t_true, R, t):
    return np.concatenate([Rotation.from_matrix(R_true @ R.T).as_rotvec(), t_true - t])


def markers(trials):
    from test_calibrate_markers import CAM, POSES, R_TRUE, ST, T_TRUE, TARGET, corner_views, mirrors

    from defectkit.calibrate import calibrate_screen_markers, screen_pose_from_corners
    from defectkit.synth.targets import render_mirror_target

    z, errs, secs = [], [], []
    for k in range(trials):
        views = corner_views(0.1, seed=100 + k)
        t0 = time.perf_counter()
        sc = screen_pose_from_corners(views, CAM, (0.25, 0.25))
        secs.append(time.perf_counter() - t0)
        e = _err(R_TRUE, T_TRUE, sc.R, sc.t)
        errs.append(e)
        z.append(np.abs(e) / np.sqrt(np.diag(sc.cov)))
    errs, z = np.array(errs), np.array(z)
    print(f"## marker method, exact corners + 0.1 px noise, {trials} solves, {sc.n_points} corners in 5 poses")
    print(f"solve time: median {np.median(secs) * 1e3:.1f} ms, max {max(secs) * 1e3:.1f} ms")
    print(f"RMS error: rotation {np.sqrt((errs[:, :3] ** 2).mean(0)) * 1e3} mrad, t {np.sqrt((errs[:, 3:] ** 2).mean(0))} mm")
    print(f"solver 1-sigma (last): rotation {sc.std_rot_rad * 1e3} mrad, t {sc.std_t_mm} mm")
    print(f"within 2 sigma per component (rx ry rz tx ty tz): {(z < 2).mean(0)}; all: {(z < 2).mean():.3f}")
    imgs = [render_mirror_target(CAM, ST["screen"], m, TARGET, rng=k, supersample=3)
            for k, m in enumerate(mirrors(POSES))]
    t0 = time.perf_counter()
    sc = calibrate_screen_markers(imgs, TARGET, CAM)
    total = time.perf_counter() - t0
    e = _err(R_TRUE, T_TRUE, sc.R, sc.t)
    print(f"## marker method from 5 rendered 1280 x 960 images")
    print(f"detect + solve {total:.2f} s (solve {sc.seconds * 1e3:.0f} ms), {sc.n_points} corners, RMS {sc.rms_px:.3f} px")
    print(f"error: rotation {np.linalg.norm(e[:3]) * 1e3:.3f} mrad, t {e[3:]} mm; in sigmas {e / np.sqrt(np.diag(sc.cov))}")


def fringe():
    from test_calibrate import POSES, _mirror_views

    import defectkit
    from defectkit.calibrate import calibrate_screen

    t0 = time.perf_counter()
    caps, st, R_true, t_true = _mirror_views(POSES)
    t_render = time.perf_counter() - t0
    t0 = time.perf_counter()
    decs = [defectkit.decode(c) for c in caps]
    t_dec = time.perf_counter() - t0
    t0 = time.perf_counter()
    sc = calibrate_screen(caps, decoded=decs)
    t_solve = time.perf_counter() - t0
    e = _err(R_true, t_true, sc.R, sc.t)
    print("## fringe flat-mirror method (calibrate_screen), 5 poses, 128 x 96, 48 frames each")
    print(f"render {t_render:.1f} s, decode {t_dec:.1f} s, solve {t_solve:.1f} s ({sc.n_points} points)")
    print(f"error: rotation {np.linalg.norm(e[:3]) * 1e3:.4f} mrad, t {e[3:]} mm; residual RMS {sc.rms_mm * 1e3:.2f} µm")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--no-fringe", action="store_true")
    a = ap.parse_args()
    markers(a.trials)
    if not a.no_fringe:
        fringe()


if __name__ == "__main__":
    main()
