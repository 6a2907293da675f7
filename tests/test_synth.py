"""Synthesis: truth, renderers, defects, determinism, datasets and bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from numpy.testing import assert_allclose

import defectkit
from defectkit.geometry import normals_from_decoded, part_frame, reflection_normals, screen_to_camera
from defectkit.synth import Scene, choose_renderer, generate, load_scene, render
from defectkit.synth.scene import DEFECT_TYPES

QUIET16 = {"bit_depth": 16, "full_well_dn": 40000.0, "black_dn": 100.0, "e_per_dn": None, "read_noise_dn": 0.0}
LOWNOISE12 = {"bit_depth": 12, "full_well_dn": 3500.0, "black_dn": 40.0, "e_per_dn": 8.0, "read_noise_dn": 1.0}

DEFECTS = {
    "dent": {"type": "dent", "center_mm": [3.0, 2.0], "radius_mm": 1.2, "depth_um": 5.0},
    "bump": {"type": "bump", "center_mm": [3.0, 2.0], "radius_mm": 1.2, "depth_um": 5.0},
    "crater": {"type": "crater", "center_mm": [3.0, 2.0], "radius_mm": 1.5, "depth_um": 5.0},
    "pore": {"type": "pore", "center_mm": [3.0, 2.0], "radius_mm": 0.8, "depth_um": 8.0},
    "inclusion": {"type": "inclusion", "center_mm": [3.0, 2.0], "radius_mm": 1.2, "depth_um": 5.0},
    "scratch": {"type": "scratch", "start_mm": [-2.0, 2.0], "end_mm": [6.0, 3.0], "width_mm": 0.6, "depth_um": 3.0},
    "sag": {"type": "sag", "center_mm": [3.0, 2.0], "length_mm": 2.5, "width_mm": 1.0, "height_um": 5.0},
}


def small(**kw):
    base = {"camera": {"width": 96, "height": 72}, "sequence": {"periods_px": [2048, 256, 32], "steps": 4}}
    base.update(kw)
    return Scene.model_validate(base)


def test_mitsuba_not_imported_by_synth_package(tmp_path):
    code = "import sys, defectkit.synth; print('mitsuba' in sys.modules or 'drjit' in sys.modules)"
    # From a neutral folder: the repo root's defectkit/ lacks the mapped subpackages.
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=tmp_path)
    assert out.stdout.strip() == "False"


def test_renderer_choice_says_why():
    assert choose_renderer(small())[0] == "analytic"
    name, why = choose_renderer(small(material={"type": "paint", "diffuse": 0.2}))
    assert name == "mitsuba" and "paint" in why
    name, why = choose_renderer(small(camera={"model": "thin_lens", "aperture_radius_mm": 2.0}))
    assert name == "mitsuba" and "thin-lens" in why
    with pytest.raises(defectkit.InputError, match="analytic renderer cannot"):
        render(small(material={"type": "rough_conductor", "alpha": 0.001}), "analytic")


@pytest.mark.parametrize("shape", [{"shape": "plane"}, {"shape": "sphere", "radius_mm": 900.0},
                                   {"shape": "cylinder", "radius_mm": 1200.0, "concave": True}])
def test_truth_obeys_law_of_reflection(shape):
    r = render(small(part=shape, defects=[DEFECTS["dent"]]))
    t = r.capture.truth
    hit = np.isfinite(t.screen_xy).all(-1)
    assert hit.mean() > 0.95
    n = reflection_normals(t.position, screen_to_camera(r.capture.screen, t.screen_xy))
    assert np.nanmax(np.linalg.norm(n - t.normal, axis=-1)) <= 1e-9
    assert_allclose(np.linalg.norm(t.normal[hit], axis=-1), 1.0, rtol=0, atol=1e-12)
    # One NaN pattern across the truth arrays.
    for a in (t.normal, t.position):
        assert np.array_equal(np.isfinite(a).all(-1), hit)


def test_decode_recovers_truth_of_rendered_mirror():
    r = render(small(sensor=LOWNOISE12, sequence={"periods_px": [2048, 256, 32], "steps": 8}))
    d = defectkit.decode(r.capture)
    assert d.valid.mean() > 0.99
    e = d.screen_xy - r.capture.truth.screen_xy
    assert np.sqrt(np.nanmean(e ** 2)) <= 0.05


@pytest.mark.parametrize("kind", DEFECT_TYPES)
def test_defect_truth_profile_and_visible_signature(kind):
    """Truth heights follow the analytic profile; the decoded slopes show the defect."""
    sc = small(defects=[DEFECTS[kind]], sensor={"bit_depth": 8, "full_well_dn": 200.0, "read_noise_dn": 0.8},
               camera={"width": 160, "height": 120}, sequence={"periods_px": [2048, 256, 32], "steps": 8})
    r = render(sc)
    cap = r.capture
    frame = part_frame(cap.prior, cap.camera)
    p = frame.to_part(cap.truth.position)
    surf = sc.surface()
    assert_allclose(p[..., 2], surf.height(p[..., 0], p[..., 1]), rtol=0, atol=1e-9)
    dsurf = sc.defect_surfaces()[0]
    mask = cap.truth.defect_mask == 1
    assert mask.any()
    # Truth slopes are the analytic ones (the normals come from the exact gradient).
    n_part = frame.vectors_to_part(cap.truth.normal)
    gx, gy = surf.gradient(p[..., 0], p[..., 1])
    assert_allclose(-n_part[..., 0] / n_part[..., 2], gx, rtol=0, atol=1e-9)
    # Decoded: the slope deviation on the defect stands above the noise elsewhere.
    nf = normals_from_decoded(cap, defectkit.decode(cap))
    dgx, dgy = dsurf.gradient(p[..., 0], p[..., 1])
    sig = np.hypot(dgx, dgy)
    noise = nf.slopes[..., 0] - gx
    away = ~mask & (sig < 1e-6) & nf.valid
    on = mask & nf.valid & (sig > 0.5 * np.nanmax(sig))
    assert on.any()
    assert np.nanmax(sig[on]) > 5 * np.nanstd(noise[away])


def test_masks_exactly_when_defects_present():
    good = render(small())
    assert good.capture.truth.defect_mask.max() == 0 and good.capture.truth.defects == ()
    bad = render(small(defects=[DEFECTS["dent"], DEFECTS["scratch"]]))
    m = bad.capture.truth.defect_mask
    assert set(np.unique(m)) == {0, 1, 2}
    assert [d["type"] for d in bad.capture.truth.defects] == ["dent", "scratch"]


def test_same_seed_same_bytes_analytic():
    a = render(small(defects=[DEFECTS["dent"]], seed=5)).capture.frames
    b = render(small(defects=[DEFECTS["dent"]], seed=5)).capture.frames
    c = render(small(defects=[DEFECTS["dent"]], seed=6)).capture.frames
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_bad_scene_files(tmp_path):
    p = tmp_path / "s.json"
    p.write_text(json.dumps({"part": {"shape": "sphere"}}))
    with pytest.raises(defectkit.InputError, match=r"s\.json: part: radius_mm"):
        load_scene(p)
    p.write_text(json.dumps({"defects": [{"type": "dent", "radius_mm": 1, "depth_um": -3}]}))
    with pytest.raises(defectkit.InputError, match=r"defects\[0\]\.depth_um"):
        load_scene(p)
    p.write_text(json.dumps({"camera": {"zoom": 3}}))
    with pytest.raises(defectkit.InputError, match="camera.zoom"):
        load_scene(p)
    p.write_text("{not json")
    with pytest.raises(defectkit.InputError, match=r"s\.json: invalid JSON at line 1"):
        load_scene(p)
    y = tmp_path / "s.yaml"
    y.write_text("part:\n  shape: sphere\n  radius_mm: 900\n")
    assert load_scene(y).part.radius_mm == 900


def test_impossible_geometry_is_refused_before_rendering():
    sc = small(screen={"distance_mm": 500.0, "size_px": [40, 20], "pitch_mm": [0.25, 0.25]},
               part={"tilt_deg": 40.0})
    with pytest.raises(defectkit.InputError, match="sees the screen"):
        render(sc)


def test_dataset_is_deterministic_and_labelled(tmp_path):
    from defectkit.synth.dataset import Distribution

    dist = Distribution(width=48, height=40, materials=({"type": "mirror"},), good_fraction=0.5)
    a = generate(tmp_path / "a", 4, seed=11, dist=dist, workers=2, progress=False)
    b = generate(tmp_path / "b", 4, seed=11, dist=dist, workers=1, progress=False)
    ra = [json.loads(x) for x in (a / "manifest.jsonl").read_text().splitlines()]
    rb = [json.loads(x) for x in (b / "manifest.jsonl").read_text().splitlines()]
    assert [r["sha256"] for r in ra] == [r["sha256"] for r in rb]
    assert [r["id"] for r in ra] == [0, 1, 2, 3]
    for r in ra:
        cap = defectkit.read_capture(a / r["path"])
        assert (cap.truth.defect_mask.max() > 0) == (not r["good"])
        assert r["renderer"] == "analytic"
    with pytest.raises(defectkit.InputError, match="exists already"):
        generate(a, 1, seed=1, dist=dist)


def test_synth_cli(tmp_path):
    from typer.testing import CliRunner

    from defectkit.cli import app

    res = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "d"), "--n", "1", "--print-config"])
    assert res.exit_code == 0 and '"defectkit.distribution/1"' in res.output
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"width": 40, "height": 32, "materials": [{"type": "mirror"}]}))
    res = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "d"), "--n", "2", "--config", str(cfg),
                                   "--workers", "1"])
    assert res.exit_code == 0, res.output
    assert len((tmp_path / "d" / "manifest.jsonl").read_text().splitlines()) == 2
    cfg.write_text(json.dumps({"width": 40, "colour": "red"}))
    res = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "e"), "--n", "1", "--config", str(cfg)])
    assert res.exit_code == 2 and "colour" in res.stderr


# ------------------------------------------------------------------ Mitsuba (slow)

@pytest.mark.slow
def test_renderers_agree_on_a_mirror():
    sc = small(sensor=QUIET16, defects=[DEFECTS["dent"]], spp=64, supersample=4)
    ra = render(sc, "analytic")
    rm = render(sc, "mitsuba")
    # The 16-bit frames have no sensor noise; the render's own noise (~0.1 % of full
    # scale at 64 spp) is what the decoder must be told.
    da = defectkit.decode(ra.capture, noise_dn=40.0)
    dm = defectkit.decode(rm.capture, noise_dn=40.0)
    both = da.valid & dm.valid
    assert both.mean() > 0.95
    assert np.sqrt(np.mean((da.screen_xy[both] - dm.screen_xy[both]) ** 2)) <= 0.05
    print(f"speed: analytic {ra.seconds:.2f} s, mitsuba ({rm.variant}) {rm.seconds:.2f} s, "
          f"ratio {rm.seconds / ra.seconds:.0f}x")


@pytest.mark.slow
def test_same_seed_same_bytes_mitsuba():
    sc = small(material={"type": "rough_conductor", "alpha": 0.001}, spp=4, seed=3,
               camera={"width": 48, "height": 36})
    a = render(sc).capture.frames
    b = render(sc).capture.frames
    assert np.array_equal(a, b)


@pytest.mark.slow
def test_thin_lens_defocus_lowers_fine_fringes_more():
    """Focused on the surface with a wide aperture, the screen blurs: fine fringes lose
    more modulation than coarse ones (seed §3)."""
    seq = {"periods_px": [2048, 32, 12], "steps": 4, "axes": ["x"]}
    sharp = render(small(sequence=seq, sensor=QUIET16, spp=16), "mitsuba")
    blur = render(small(sequence=seq, sensor=QUIET16, spp=64,
                        camera={"width": 96, "height": 72, "model": "thin_lens", "aperture_radius_mm": 4.0}))
    from defectkit.decoding import _plan, fit_phase

    def mod(cap, period):
        plans, _ = _plan(cap)
        for p, idx, sh in plans["x"].phases:
            if p == period:
                f = fit_phase(cap.frames.reshape(cap.frames.shape[0], -1)[idx], sh)
                return np.nanmedian(f.amplitude / (f.offset - 100.0))

    ratios = {p: mod(blur.capture, p) / mod(sharp.capture, p) for p in (2048, 32, 12)}
    assert ratios[12] < ratios[32] < ratios[2048] + 0.02
    assert ratios[12] < 0.9


@pytest.mark.slow
@pytest.mark.parametrize("material", [{"type": "paint", "diffuse": 0.2},
                                      {"type": "rough_conductor", "alpha": 0.001}])
def test_mitsuba_materials_decode(material):
    gain = 1.0 / (0.04 + 0.16 * 0.2) if material["type"] == "paint" else 1.0
    sc = small(material=material, spp=16, sensor={"bit_depth": 8, "full_well_dn": 200.0 * gain, "read_noise_dn": 0.8})
    r = render(sc)
    assert r.renderer == "mitsuba"
    d = defectkit.decode(r.capture)
    assert d.valid.mean() > 0.5
    e = np.abs(d.screen_xy - r.capture.truth.screen_xy)[d.valid]
    # Valid pixels are right to a tenth of the finest period (32 px): never an order off.
    assert np.max(e) < 3.2


@pytest.mark.slow
def test_dask_local_cluster(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    from defectkit.synth.dataset import Distribution

    dist = Distribution(width=40, height=32, materials=({"type": "mirror"},))
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        addr = cl.scheduler_address.replace("tcp://", "dask://")
        out = generate(tmp_path / "dk", 2, seed=4, dist=dist, scheduler=addr, progress=False)
    local = generate(tmp_path / "lc", 2, seed=4, dist=dist, workers=1, progress=False)
    h1 = [json.loads(x)["sha256"] for x in (out / "manifest.jsonl").read_text().splitlines()]
    h2 = [json.loads(x)["sha256"] for x in (local / "manifest.jsonl").read_text().splitlines()]
    assert h1 == h2


def test_screen_fill_factor_darkens_and_still_decodes():
    """Pixel apertures of 50 % area: the screen emits half as much on average (over a
    footprint spanning several screen pixels), and the decoder tolerates the pixelation."""
    full = render(small(sensor=LOWNOISE12, supersample=4))
    half = render(small(sensor=LOWNOISE12, supersample=4, screen={"fill_factor": 0.5}))
    from defectkit.patterns import pixel_aperture

    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 100, (20000, 2))
    assert abs(pixel_aperture(pts, 0.5).mean() - 0.5) < 0.02
    d_full = defectkit.decode(full.capture)
    d_half = defectkit.decode(half.capture)
    assert d_half.valid.mean() > 0.9
    ratio = np.nanmedian(d_half.offset) / np.nanmedian(d_full.offset)
    assert 0.3 < ratio < 0.7
    assert np.sqrt(np.nanmean((d_half.screen_xy - half.capture.truth.screen_xy) ** 2)) < 0.5
    with pytest.raises(defectkit.InputError, match="fill_factor"):
        render(small(screen={"fill_factor": 0.5}, material={"type": "paint", "diffuse": 0.2}))


def test_free_form_height_map_part(tmp_path):
    """A free-form part from a height grid: truth obeys reflection, heights follow the grid."""
    y, x = np.mgrid[-30:30.1:0.5, -40:40.1:0.5]
    grid = 0.02 * np.sin(x / 7.0) * np.cos(y / 9.0) - (x ** 2 + y ** 2) / 6000.0
    f = tmp_path / "h.npy"
    np.save(f, grid)
    sc = small(part={"shape": "heightmap", "heightmap": str(f), "heightmap_spacing_mm": [0.5, 0.5],
                     "size_mm": [70.0, 50.0]})
    r = render(sc)
    t = r.capture.truth
    n = reflection_normals(t.position, screen_to_camera(r.capture.screen, t.screen_xy))
    assert np.nanmax(np.linalg.norm(n - t.normal, axis=-1)) <= 1e-9
    frame = part_frame(r.capture.prior, r.capture.camera)
    p = frame.to_part(t.position)
    from scipy.interpolate import RegularGridInterpolator

    lin = RegularGridInterpolator((y[:, 0], x[0]), grid)(np.stack([p[..., 1], p[..., 0]], -1).reshape(-1, 2))
    assert np.nanmax(np.abs(lin.reshape(p.shape[:2]) - p[..., 2])) < 2e-4      # spline vs linear, mm
    d = defectkit.decode(r.capture)
    assert d.valid.mean() > 0.95
    with pytest.raises(defectkit.InputError, match="part: heightmap"):
        load_scene(text='{"part": {"shape": "heightmap"}}', source="s.json")
    missing = small(part={"shape": "heightmap", "heightmap": str(tmp_path / "nope.npy"),
                          "heightmap_spacing_mm": [0.5, 0.5]})
    with pytest.raises(defectkit.InputError, match="nope.npy"):
        render(missing)


@pytest.mark.slow
def test_mitsuba_mirror_has_no_bias_against_the_exact_tracer():
    """Mitsuba's mirror agrees with the exact tracer to within its Monte Carlo noise.

    A camera pixel sees 1.25 screen px here (bench_synth's 256² geometry at 64²), where a
    nearest-neighbour screen texture left 0.055 px of bias at any spp, and Mitsuba's ray
    epsilon 500 mm from the world origin a -0.031 px offset in y. Bias is what the mean of
    two seeds keeps beyond their noise: sqrt(mean sq - noise² / 2), noise = RMS(A - B) / sqrt 2.
    """
    def scene(seed):
        return small(camera={"width": 64, "height": 64, "field_mm": 10.0}, sensor=QUIET16, spp=16, seed=seed)

    truth = render(scene(0), "analytic").capture.truth.screen_xy
    xy = []
    for seed in (0, 1):
        r = render(scene(seed), "mitsuba")
        xy.append(defectkit.decode(r.capture, noise_dn=0.01 * float(np.median(r.capture.frames))).screen_xy)
    a, b = xy
    assert np.isfinite(a).mean() > 0.99 and np.isfinite(b).mean() > 0.99
    noise = np.sqrt(np.nanmean((a - b) ** 2) / 2)
    err = (a + b) / 2 - truth
    bias = np.sqrt(max(0.0, np.nanmean(err ** 2) - noise ** 2 / 2))
    mean_xy = np.nanmean(err.reshape(-1, 2), axis=0)
    print(f"noise {noise:.4f} px, bias {bias:.4f} px, mean signed x {mean_xy[0]:+.4f} y {mean_xy[1]:+.4f}")
    assert noise < 0.03                     # the split means something
    # Measured: noise 0.0048 px, bias 0.0003, mean y -0.0002; with the nearest texture and
    # the camera at the world origin, noise 0.024, bias 0.056, mean y -0.031.
    assert_allclose(bias, 0.0, rtol=0, atol=0.005)
    assert_allclose(mean_xy, 0.0, rtol=0, atol=0.003)
