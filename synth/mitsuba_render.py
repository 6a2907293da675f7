"""Mitsuba 3 rendering of deflectometry scenes (rough, partially specular, defocused).

The part is a height-field mesh built from numpy with vertex normals from the analytic
gradient (written in the same ``update()`` as the positions, so Mitsuba does not replace
them); the screen is a rectangle area emitter whose bitmap is swapped per frame; the
scene is loaded once. Light transport is linear in the emitted radiance, so with a linear
screen every phase-shifted frame of a period is a fixed combination of three renders (a
constant screen and the two quadrature patterns); Gray codes and non-linear screens are
rendered frame by frame.

The ``llvm_ad_rgb`` variant is used when it works (LLVM >= 16; a crash inside Dr.Jit
cannot be caught in-process, so it is probed once in a subprocess), ``scalar_rgb``
otherwise. Rendered bytes are reproducible per seed within one variant.
"""

from __future__ import annotations

import functools
import glob
import os
import subprocess
import sys

import cv2
import numpy as np

from defectkit.capture import Screen
from defectkit.patterns import ScreenResponse, displayed_value

__all__ = ["choose_variant", "render_irradiance"]

_PROBE = r"""
import mitsuba as mi
mi.set_variant("llvm_ad_rgb")
s = mi.load_dict({"type": "scene", "integrator": {"type": "path"},
    "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 8, "height": 8},
               "sampler": {"type": "independent", "sample_count": 2}},
    "shape": {"type": "rectangle", "bsdf": {"type": "roughconductor", "alpha": 0.1}},
    "light": {"type": "constant"}})
mi.render(s)
print("ok")
"""


def _find_llvm() -> str | None:
    for pat in ("/usr/lib/x86_64-linux-gnu/libLLVM.so.1[6-9]*", "/usr/lib/x86_64-linux-gnu/libLLVM-1[6-9]*.so*",
                "/usr/lib/aarch64-linux-gnu/libLLVM.so.1[6-9]*", "/usr/lib/libLLVM.so.1[6-9]*",
                "/usr/lib/x86_64-linux-gnu/libLLVM.so.2[0-9]*"):
        hits = sorted(glob.glob(pat))
        if hits:
            return hits[-1]
    return None


@functools.lru_cache(maxsize=1)
def choose_variant() -> str:
    """``llvm_ad_rgb`` if a render works in a subprocess (with LLVM >= 16), else ``scalar_rgb``."""
    forced = os.environ.get("DEFECTKIT_MITSUBA_VARIANT")
    if forced:
        return forced
    env = dict(os.environ)
    if "DRJIT_LIBLLVM_PATH" not in env:
        lib = _find_llvm()
        if lib is None:
            return "scalar_rgb"
        env["DRJIT_LIBLLVM_PATH"] = lib
    try:
        out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120)
    except (subprocess.TimeoutExpired, OSError):
        return "scalar_rgb"
    if out.returncode == 0 and "ok" in out.stdout:
        os.environ.setdefault("DRJIT_LIBLLVM_PATH", env["DRJIT_LIBLLVM_PATH"])
        return "llvm_ad_rgb"
    return "scalar_rgb"


def _mesh_grid(scene, frame):
    """Vertex grid over the part: fine enough for the smallest feature (8 per sigma) and
    for two vertices per pixel footprint, capped at 1024 x 1024."""
    sx, sy = scene.part.size_mm
    foot = scene.camera.field_mm / scene.camera.width
    feats = [foot / 2.0]
    for d in scene.defects:
        if d.type == "scratch":
            # A groove's cross-profile needs ~3 vertices per sigma (0.04 mm for a 0.3 mm
            # scratch, measured); 8 per sigma is for round defects' slope accuracy.
            feats.append(d.width_mm / 2.3548 / 3)
        elif d.type == "sag":
            feats.append(min(d.length_mm / 4, d.width_mm) / 8)
        else:
            feats.append(d.radius_mm / (3 if d.type == "inclusion" else 1) / 8)
    for t in scene.textures:
        feats.append(t.scale_mm / 8)
    if scene.part.shape == "heightmap" and scene.part.heightmap_spacing_mm is not None:
        feats.append(min(scene.part.heightmap_spacing_mm) / 2)      # two vertices per grid cell
    h = max(min(feats), max(sx, sy) / 1024)
    nx = int(np.ceil(sx / h)) + 1
    ny = int(np.ceil(sy / h)) + 1
    return np.linspace(-sx / 2, sx / 2, nx), np.linspace(-sy / 2, sy / 2, ny)


#: Fresnel reflectance of a paint's clear coat (ior 1.5) at near-normal incidence.
COAT_REFLECTANCE = 0.04


def _layers(material):
    """BSDF layers rendered separately and added, with each layer's resolution divisor.

    Paint is the seed's specular + diffuse mix: a coat that reflects ``COAT_REFLECTANCE``
    (a delta lobe, or GGX of ``alpha``) over a Lambertian base of albedo ``diffuse``. The
    base is lit by the whole screen, so its image is smooth: it is rendered at a quarter
    of the resolution with 16 times the samples (the same cost, a quarter of the noise)
    and interpolated, instead of adding Monte Carlo noise to every fringe.
    """
    m = material
    if m.type == "mirror":
        return [({"type": "conductor", "material": "none",
                  "specular_reflectance": {"type": "rgb", "value": m.albedo}}, 1)]
    if m.type == "rough_conductor":
        return [({"type": "roughconductor", "material": "none", "distribution": "ggx", "alpha": m.alpha,
                  "specular_reflectance": {"type": "rgb", "value": m.albedo}}, 1)]
    coat = COAT_REFLECTANCE * m.albedo
    spec = ({"type": "conductor", "material": "none", "specular_reflectance": {"type": "rgb", "value": coat}}
            if m.alpha <= 0 else
            {"type": "roughconductor", "material": "none", "distribution": "ggx", "alpha": m.alpha,
             "specular_reflectance": {"type": "rgb", "value": coat}})
    base = {"type": "diffuse", "reflectance": {"type": "rgb", "value": m.diffuse * (1 - COAT_REFLECTANCE)}}
    return [(spec, 1), (base, 4)]


def _build(mi, scene, station, surface, frame, spp, bsdf, divisor=1):
    T = mi.ScalarTransform4f
    cam = station["camera"]
    W, H = cam["size"]
    W, H = max(1, W // divisor), max(1, H // divisor)
    fx = cam["K"][0][0] / divisor
    fov = float(np.degrees(2 * np.arctan(W / 2.0 / fx)))
    # Mitsuba's world origin sits at the part's centre, not at the camera: a ray leaving a
    # surface starts (1 + max |p|) * 8.9e-5 along the normal (float32 ray epsilon), which is
    # 0.045 mm 500 mm from the origin and shifted a 10 degree mirror's screen point by
    # 0.031 px in y (measured); at the part's centre it is ~100x smaller.
    o = np.asarray(frame.origin, np.float64)
    look = T().translate((-o).tolist()) @ T().look_at(origin=[0, 0, 0], target=[0, 0, 1], up=[0, -1, 0])
    if scene.camera.model == "thin_lens":
        focus = scene.camera.focus_distance_mm or scene.camera.distance_mm
        sensor = {"type": "thinlens", "fov": fov, "fov_axis": "x", "to_world": look,
                  "aperture_radius": scene.camera.aperture_radius_mm, "focus_distance": focus}
    else:
        sensor = {"type": "perspective", "fov": fov, "fov_axis": "x", "to_world": look}
    sensor["film"] = {"type": "hdrfilm", "width": W, "height": H, "rfilter": {"type": "box"},
                      "pixel_format": "rgb"}
    sensor["sampler"] = {"type": "multijitter", "sample_count": spp}
    scr = station["screen"]
    Ws, Hs = scr["size_px"]
    px, py = scr["pitch_mm"]
    R = np.array(scr["R"])
    t = np.array(scr["t"])
    centre = t + R @ np.array([(Ws - 1) / 2 * px, (Hs - 1) / 2 * py, 0.0])
    M = np.eye(4)
    M[:3, 0] = R[:, 0] * Ws * px / 2
    M[:3, 1] = R[:, 1] * Hs * py / 2
    M[:3, 2] = R[:, 2]
    M[:3, 3] = centre - o
    tex = mi.TensorXf(np.zeros((Hs, Ws, 1), np.float32))
    # Bilinear: the screen is the continuous pattern the exact tracer evaluates (texel i's
    # centre is screen px i, as in Mitsuba's lookup). A nearest lookup is a staircase that
    # a camera pixel's 1.25 screen px footprint does not average out: 0.055 px RMS of bias
    # on bench_synth's mirror at any spp (measured), and noisier Monte Carlo.
    d = {"type": "scene", "integrator": {"type": "path", "max_depth": 4},
         "sensor": sensor,
         "screen": {"type": "rectangle", "to_world": T(M.tolist()),
                    "emitter": {"type": "area", "radiance": {"type": "bitmap", "data": tex, "filter_type": "bilinear",
                                                             "raw": True, "wrap_mode": "clamp"}}}}
    # The part: a height-field mesh in the part frame, carried into the camera frame.
    xs, ys = _mesh_grid(scene, frame)
    X, Y = np.meshgrid(xs, ys)
    Z = surface.height(X, Y)
    gx, gy = surface.gradient(X, Y)
    P = frame.to_camera(np.stack([X, Y, Z], -1)).reshape(-1, 3) - o
    N = np.stack([-gx, -gy, np.ones_like(gx)], -1)
    N = (N / np.linalg.norm(N, axis=-1, keepdims=True)) @ frame.R.T
    ny, nx = X.shape
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, e = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    F = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, e], -1).reshape(-1, 3)])
    mesh = mi.Mesh("part", vertex_count=P.shape[0], face_count=F.shape[0], has_vertex_normals=True)
    params = mi.traverse(mesh)
    # The buffers' own types: dynamic arrays in JIT variants and in scalar ones alike
    # (mi.Float is a plain float in scalar_rgb).
    FloatBuf, IndexBuf = type(params["vertex_positions"]), type(params["faces"])
    params["vertex_positions"] = FloatBuf(P.astype(np.float32).ravel())
    params["faces"] = IndexBuf(F.astype(np.uint32).ravel())
    params["vertex_normals"] = FloatBuf(N.astype(np.float32).ravel())
    params.update()
    mesh.set_bsdf(mi.load_dict(bsdf))
    d["part"] = mesh
    d["embree_use_robust_intersections"] = True
    return mi.load_dict(d)


def _textures(scene, station):
    """(F,) list of (kind, payload): which screen radiance each frame needs, and a set of
    distinct base textures to render (linear screens: constant + quadratures per period)."""
    scr = Screen(**station["screen"])
    resp = ScreenResponse.from_screen(scr)
    Ws, Hs = scr.size_px
    v, u = np.mgrid[0:Hs, 0:Ws].astype(np.float64)
    xy = np.stack([u, v], -1)
    seq = scene.pattern_sequence()
    bases = {}
    recipe = []
    linear = resp.is_linear
    for e in seq:
        if e.type == "phase" and linear:
            c = u if e.axis == "x" else v
            kp = (e.axis, e.period_px)
            if kp not in bases:
                ph = 2 * np.pi * c / e.period_px
                bases[kp] = (0.5 + 0.5 * np.cos(ph), 0.5 + 0.5 * np.sin(ph))
            # r(v) = r0 + s v for an affine response; v = 0.5 + 0.5 cos(ph + shift)
            recipe.append(("phase", kp, e.shift_rad))
        elif e.type == "uniform":
            recipe.append(("uniform", None, float(resp(e.level))))
        else:
            recipe.append(("direct", resp(displayed_value(e, xy)), None))
    r0, r1 = float(resp(0.0)), float(resp(1.0))
    return seq, bases, recipe, (r0, r1 - r0)


def render_irradiance(scene, station, surface, frame, *, spp=None, seed=0, variant=None):
    """Clean relative irradiance ``(F, H, W)`` of every frame of ``scene``'s sequence.

    Returns the frames, the variant and the number of images rendered.
    """
    import mitsuba as mi     # optional: the 'synth' extra; choose_variant probes it in a subprocess

    var = variant or choose_variant()
    mi.set_variant(var)
    # The multi-jitter sampler rounds sample counts to a grid and says so every render.
    mi.set_log_level(mi.LogLevel.Error)
    spp = int(spp or scene.spp)
    W, H = station["camera"]["size"]
    seq, bases, recipe, (r0, rs) = _textures(scene, station)
    Hs, Ws = station["screen"]["size_px"][1], station["screen"]["size_px"][0]
    total = None
    count = 0
    for layer, (bsdf, div) in enumerate(_layers(scene.material)):
        msc = _build(mi, scene, station, surface, frame, spp * div * div, bsdf, div)
        params = mi.traverse(msc)
        key = [k for k in params.keys() if k.endswith("radiance.data")][0]

        def shoot(tex, _p=params, _k=key, _m=msc, _s=spp * div * div, _layer=layer):
            nonlocal count
            _p[_k] = mi.TensorXf(np.asarray(tex, np.float32).reshape(Hs, Ws, 1))
            _p.update()
            count += 1
            # Dr.Jit seeds are 32-bit: fold the scene seed and the render count into one.
            img = mi.render(_m, _p, spp=_s, seed=(int(seed) * 1000003 + 7919 * _layer + count) % (2 ** 32))
            img = np.array(img, dtype=np.float64)[..., :3].mean(axis=-1)
            if img.shape != (H, W):
                img = cv2.resize(img, (W, H), interpolation=cv2.INTER_LINEAR)
            return img

        frames = _frames(shoot, recipe, bases, r0, rs, Hs, Ws)
        total = frames if total is None else total + frames
    return total, var, count


def _frames(shoot, recipe, bases, r0, rs, Hs, Ws):
    need_const = any(k in ("phase", "uniform") for k, _, _ in recipe)
    A = shoot(np.ones((Hs, Ws))) if need_const else None
    base_img = {kp: (shoot(Pc), shoot(Ps)) for kp, (Pc, Ps) in bases.items()}
    frames = []
    for kind, payload, extra in recipe:
        if kind == "phase":
            Pimg, Qimg = base_img[payload]
            c, s = np.cos(extra), np.sin(extra)
            # v = 0.5 + 0.5 (cos ph cos d - sin ph sin d); cos ph -> 2P - A, sin ph -> 2Q - A
            vimg = 0.5 * A + 0.5 * c * (2 * Pimg - A) - 0.5 * s * (2 * Qimg - A)
            frames.append(r0 * A + rs * vimg)
        elif kind == "uniform":
            frames.append(extra * A)
        else:
            frames.append(shoot(payload))
    return np.stack(frames)
