"""Validation of ``defectkit.plan`` against decoded synthetic captures of three stations.

Slope noise and fringe modulation (pinhole, exact tracer) and defocus modulation
(thin lens focused on the part, Mitsuba) predicted by the plan against what decoding the
synthesised captures gives. Run: ``python benchmarks/validate_plan.py``.
"""

import importlib.util
from pathlib import Path

import numpy as np

import defectkit
from defectkit.decoding import _plan, fit_phase
from defectkit.geometry import normals_from_decoded, slopes_from_normals
from defectkit.plan import plan
from defectkit.synth import render

spec = importlib.util.spec_from_file_location("tp", Path(__file__).resolve().parents[1] / "tests" / "test_plan.py")
tp = importlib.util.module_from_spec(spec)
spec.loader.exec_module(tp)

print("| screen d (mm) | periods (px) | steps | slope noise predicted (µrad) | measured x / y (µrad) | "
      "B/A finest predicted / measured (pinhole) | aperture (mm) | B/A defocused predicted / measured |")
print("|---|---|---|---|---|---|---|---|")
dev_slope, dev_mod = [], []
for d, periods, steps, fw, read, r_ap, period in tp.STATIONS:
    sc, st = tp._pair(d, periods, steps, fw, read)
    cap = render(sc).capture
    dec = defectkit.decode(cap)
    nf = normals_from_decoded(cap, dec)
    nt = nf.frame.vectors_to_part(cap.truth.normal)
    s_true = slopes_from_normals(nt)
    meas = np.sqrt(np.mean((nf.slopes - s_true)[nf.valid] ** 2, axis=0)) * 1e6
    p = plan(st)
    sc2, st2 = tp._pair(d, [2048, period], 4, 40000.0, 0.0, aperture_radius=r_ap, w=64, h=48, axes=("x",))
    sc2 = sc2.model_copy(update={"sensor": sc2.sensor.model_copy(update={"bit_depth": 16, "e_per_dn": None,
                                                                         "black_dn": 100})})
    cap2 = render(sc2).capture
    plans, _ = _plan(cap2)
    flat = cap2.frames.reshape(cap2.frames.shape[0], -1)
    idx, sh = [(i, s) for pp, i, s in plans["x"].phases if pp == period][0]
    f = fit_phase(flat[idx], sh)
    m_def = np.nanmedian(f.amplitude / (f.offset - 100.0))
    p_def = [q["modulation"] for q in plan(st2).per_period if q["period_px"] == period][0]
    dev_slope += [abs(m / p.sigma_slope_urad - 1) for m in meas]
    dev_mod += [abs(np.nanmedian(dec.modulation) / p.per_period[-1]["modulation"] - 1), abs(m_def / p_def - 1)]
    print(f"| {d:.0f} | {periods} | {steps} | {p.sigma_slope_urad:.2f} | {meas[0]:.2f} / {meas[1]:.2f} | "
          f"{p.per_period[-1]['modulation']:.3f} / {np.nanmedian(dec.modulation):.3f} | {2 * r_ap:.1f} | "
          f"{p_def:.3f} / {m_def:.3f} |")
print(f"\nPredictions and decoded synthetic captures agree within {100 * max(dev_slope):.1f} % for slope noise "
      f"and within {100 * max(dev_mod):.1f} % for modulation (the test's limit is 20 %). The model is the seed's §3 "
      "geometry: slope noise `p sigma_phi / (4 pi d)` fused over periods, a disk blur of diameter `D d / z` on the "
      "screen for a camera focused on the part, and the pixel footprint's box blur. Stations: 128 x 96 camera at "
      "500 mm over a 40 mm field, flat mirror, 12-bit EMVA noise; defocus rendered by Mitsuba at 128 spp.")
