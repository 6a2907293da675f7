"""Sensor planning (seed §3) against decoded synthetic captures of three stations."""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.testing import assert_allclose
from typer.testing import CliRunner

import defectkit
from defectkit.cli import app
from defectkit.geometry import normals_from_decoded, slopes_from_normals
from defectkit.plan import Station, plan, sweep_distance
from defectkit.synth import Scene, render

W, H, Z, FIELD = 128, 96, 500.0, 40.0
STATIONS = [  # screen distance, periods, steps, full well, read noise, aperture radius, fine period for blur
    (450.0, [2048, 256, 32], 4, 2000.0, 2.0, 2.0, 32),
    (600.0, [2048, 128, 24], 8, 1000.0, 3.0, 1.5, 24),
    (800.0, [2048, 256, 48], 4, 3000.0, 1.0, 1.5, 48),
]


def _pair(d, periods, steps, fw, read, aperture_radius=0.0, w=W, h=H, axes=("x", "y")):
    cam = {"width": w, "height": h, "field_mm": FIELD, "distance_mm": Z}
    if aperture_radius:
        cam.update(model="thin_lens", aperture_radius_mm=aperture_radius)
    sc = Scene.model_validate({
        "camera": cam, "screen": {"distance_mm": d, "size_px": [1920, 1080], "pitch_mm": [0.25, 0.25]},
        "part": {"size_mm": [80, 60]},
        "sensor": {"bit_depth": 12, "full_well_dn": fw, "e_per_dn": 8.0, "read_noise_dn": read, "black_dn": 10},
        "sequence": {"periods_px": periods, "steps": steps, "axes": list(axes)}, "supersample": 2, "spp": 128,
        "seed": 1})
    f_px = w * Z / FIELD
    st = Station.model_validate({
        "camera": {"width_px": w, "height_px": h, "pixel_um": 5.0, "focal_mm": f_px * 0.005,
                   "aperture_diameter_mm": 2 * aperture_radius},
        "screen": {"size_px": [1920, 1080], "pitch_mm": 0.25, "distance_mm": d}, "part_distance_mm": Z,
        "sensor": {"full_well_dn": fw, "e_per_dn": 8.0, "read_noise_dn": read},
        "pattern": {"periods_px": periods, "steps": steps}})
    return sc, st


def measure_pinhole(d, periods, steps, fw, read):
    """Decoded slope noise (µrad, x and y), median modulation and the plan of one station.

    Shared with ``benchmarks/validate_plan.py``, which tabulates the same comparison.
    """
    sc, st = _pair(d, periods, steps, fw, read)
    cap = render(sc).capture
    dec = defectkit.decode(cap)
    nf = normals_from_decoded(cap, dec)
    n_true = nf.frame.vectors_to_part(cap.truth.normal)
    s_true = slopes_from_normals(n_true)
    measured = np.sqrt(np.mean((nf.slopes - s_true)[nf.valid] ** 2, axis=0)) * 1e6
    return measured, float(np.nanmedian(dec.modulation)), plan(st)


def measure_defocus(d, period, r_ap):
    """{period: (measured, predicted)} fringe modulation B/A through a thin lens focused
    on the part (Mitsuba, noise-free 16-bit sensor)."""
    from defectkit.decoding import _plan, fit_phase

    sc, st = _pair(d, [2048, period], 4, 40000.0, 0.0, aperture_radius=r_ap, w=64, h=48, axes=("x",))
    sc = sc.model_copy(update={"sensor": sc.sensor.model_copy(update={"bit_depth": 16, "e_per_dn": None,
                                                                       "black_dn": 100})})
    cap = render(sc).capture
    plans, _ = _plan(cap)
    flat = cap.frames.reshape(cap.frames.shape[0], -1)
    per_period = {q["period_px"]: q["modulation"] for q in plan(st).per_period}
    out = {}
    for p_px, idx, sh in plans["x"].phases:
        f = fit_phase(flat[idx], sh)
        out[p_px] = (float(np.nanmedian(f.amplitude / (f.offset - 100.0))), per_period[p_px])
    return out


# README: "validated against synthesis within 2 %". Measured (render seeds 1-3), decoded
# over predicted slope noise: x 1.001-1.024, y 0.982-1.002 (an RMS over 12288 pixels
# scatters by 0.6 %, so 2 % is about 3x that); fine-fringe modulation 1.002-1.006.
_OVER_CLAIM = pytest.mark.xfail(strict=True, reason="the 800 mm station's x slope noise is 2.4 % above the plan "
                                                    "(render seed 1; 1.9-2.4 % over seeds 1-3): the README's 2 % "
                                                    "is not met there")


@pytest.mark.parametrize("d, periods, steps, fw, read, _r, _p",
                         [*STATIONS[:2], pytest.param(*STATIONS[2], marks=_OVER_CLAIM)])
def test_predicted_slope_noise_matches_decoded(d, periods, steps, fw, read, _r, _p):
    measured, modulation, p = measure_pinhole(d, periods, steps, fw, read)
    fine = p.per_period[-1]["modulation"]
    assert_allclose(modulation, fine, rtol=0.02, atol=0)
    assert_allclose(measured, p.sigma_slope_urad, rtol=0.02, atol=0)


@pytest.mark.slow
@pytest.mark.parametrize("d, periods, steps, fw, read, r_ap, period", STATIONS)
def test_predicted_defocus_modulation_matches_thin_lens(d, periods, steps, fw, read, r_ap, period):
    # Measured: within 0.2 % for every station and period (Mitsuba, spp 128).
    for measured, predicted in measure_defocus(d, period, r_ap).values():
        assert_allclose(measured, predicted, rtol=0.01, atol=0)


def test_trade_offs_follow_seed_section_3():
    rows = sweep_distance(Station())
    d = np.array([r["distance_mm"] for r in rows])
    s = np.array([r["sigma_slope_urad"] for r in rows])
    rng = np.array([r["range_mrad"] for r in rows])
    assert np.all(np.diff(s) < 0)                      # resolution grows with d
    assert_allclose(rng * d, rng[0] * d[0], rtol=1e-9, atol=0)   # range ~ 1/d
    f = np.array([r["field_mm"] for r in rows])
    assert np.all(np.diff(f) <= 1e-9)                  # field shrinks with d


def test_texture_dominates_smallest_dent():
    quiet = plan(Station())
    peel = plan(Station(texture={"slope_rms_urad": 100.0}))
    assert peel.smallest_dent_um > 5 * quiet.smallest_dent_um
    fine_blur = plan(Station(camera={"aperture_diameter_mm": 8.0}, pattern={"periods_px": [2048, 64, 8]}))
    mods = [q["modulation"] for q in fine_blur.per_period]
    assert mods[2] < mods[1] < mods[0]                 # fine fringes lose more to defocus


def test_plan_cli_and_bad_station(tmp_path):
    f = tmp_path / "st.json"
    f.write_text(json.dumps({"screen": {"distance_mm": 600}}))
    res = CliRunner().invoke(app, ["plan", str(f), "--plot", str(tmp_path / "p.png")])
    assert res.exit_code == 0, res.output
    assert "slope noise" in res.output and (tmp_path / "p.png").stat().st_size > 1000
    f.write_text(json.dumps({"screen": {"distance_mm": -5}}))
    res = CliRunner().invoke(app, ["plan", str(f)])
    assert res.exit_code == 2 and "screen.distance_mm" in res.stderr
    f.write_text(json.dumps({"camera": {"zoom": 2}}))
    res = CliRunner().invoke(app, ["plan", str(f)])
    assert res.exit_code == 2 and "camera.zoom" in res.stderr
