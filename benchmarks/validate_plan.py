"""Validation of ``defectkit.plan`` against decoded synthetic captures of three stations.

Slope noise and fringe modulation (pinhole, exact tracer) and defocus modulation
(thin lens focused on the part, Mitsuba) predicted by the plan against what decoding the
synthesised captures gives. Run: ``python benchmarks/validate_plan.py``.
"""

import importlib.util
from pathlib import Path

# The measurements are the test's own (tests/test_plan.py), tabulated here.
spec = importlib.util.spec_from_file_location("tp", Path(__file__).resolve().parents[1] / "tests" / "test_plan.py")
tp = importlib.util.module_from_spec(spec)
spec.loader.exec_module(tp)

print("| screen d (mm) | periods (px) | steps | slope noise predicted (µrad) | measured x / y (µrad) | "
      "B/A finest predicted / measured (pinhole) | aperture (mm) | B/A defocused predicted / measured |")
print("|---|---|---|---|---|---|---|---|")
dev_slope, dev_mod = [], []
for d, periods, steps, fw, read, r_ap, period in tp.STATIONS:
    meas, mod, p = tp.measure_pinhole(d, periods, steps, fw, read)
    m_def, p_def = tp.measure_defocus(d, period, r_ap)[period]
    dev_slope += [abs(m / p.sigma_slope_urad - 1) for m in meas]
    dev_mod += [abs(mod / p.per_period[-1]["modulation"] - 1), abs(m_def / p_def - 1)]
    print(f"| {d:.0f} | {periods} | {steps} | {p.sigma_slope_urad:.2f} | {meas[0]:.2f} / {meas[1]:.2f} | "
          f"{p.per_period[-1]['modulation']:.3f} / {mod:.3f} | {2 * r_ap:.1f} | "
          f"{p_def:.3f} / {m_def:.3f} |")
print(f"\nPredictions and decoded synthetic captures agree within {100 * max(dev_slope):.1f} % for slope noise "
      f"and within {100 * max(dev_mod):.1f} % for modulation (the test's limit is 20 %). The model is the seed's §3 "
      "geometry: slope noise `p sigma_phi / (4 pi d)` fused over periods, a disk blur of diameter `D d / z` on the "
      "screen for a camera focused on the part, and the pixel footprint's box blur. Stations: 128 x 96 camera at "
      "500 mm over a 40 mm field, flat mirror, 12-bit EMVA noise; defocus rendered by Mitsuba at 128 spp.")
