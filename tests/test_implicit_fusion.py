"""The implicit 3-D formulation (§4.6) and the fusion of overlapping fields (§5, fig. 8)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import griddata

import defectkit
from defectkit import reconstruct
from defectkit.capture import Camera, PlanePrior, Pose
from defectkit.geometry import normals_from_decoded, part_frame
from defectkit.patterns import phase_sequence
from defectkit.sensor import Sensor
from defectkit.synth.analytic import render_mirror
from defectkit.synth.station import mirror_station
from defectkit.synth.surfaces import GaussianDent, Sphere

SENSOR = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=None, read_noise_dn=1.0)
SEQ = phase_sequence((2048, 256, 32), steps=8)


def test_implicit_surface_agrees_with_2d_on_a_sphere():
    st = mirror_station(128, 96)
    cap = render_mirror(st, Sphere(1000.0), SEQ, sensor=SENSOR, rng=3)
    dec = defectkit.decode(cap)
    nf = normals_from_decoded(cap, dec)
    imp = reconstruct.implicit_surface(cap, dec, extent_mm=(14.0, 10.0), shape=(29, 21, 9), depth_mm=0.5)
    X, Y = np.meshgrid(imp.x, imp.y, indexing="ij")
    xy = nf.frame.to_part(nf.position)[..., :2][nf.valid]
    h2 = griddata(xy, nf.height[nf.valid], (X, Y), method="linear")
    assert np.isfinite(imp.height).all()
    assert np.sqrt(np.mean((imp.height - h2) ** 2)) < 5e-3
    # The level set is the surface, not another member of the family: compare with truth.
    assert np.sqrt(np.mean((imp.height - Sphere(1000.0).height(X, Y)) ** 2)) < 5e-3
    # phi grows toward the camera along the prior normal everywhere.
    assert np.all(np.diff(imp.phi, axis=2) > 0)


def test_implicit_box_outside_the_view_is_refused():
    st = mirror_station(64, 48)
    cap = render_mirror(st, Sphere(1000.0), SEQ, sensor=SENSOR, rng=3)
    dec = defectkit.decode(cap)
    with pytest.raises(defectkit.InputError, match="extent_mm"):
        reconstruct.implicit_surface(cap, dec, extent_mm=(100.0, 100.0))


def _posed_views(surface, shifts_and_prior_errors_um, field_mm=40.0):
    """Captures of one part seen with the part moved under a fixed rig (a robot)."""
    st = mirror_station(96, 72, field_mm=field_mm)
    cam = Camera(**st["camera"])
    f_st = part_frame(PlanePrior(**st["prior"]), cam)
    caps = []
    for k, (sx, err_um) in enumerate(shifts_and_prior_errors_um):
        p_world = np.array([sx, 0.0, surface.height(sx, 0.0)])
        hx, hy = surface.gradient(sx, 0.0)
        n_world = np.array([-hx, -hy, 1.0]) / np.sqrt(1 + hx * hx + hy * hy)
        origin_k = f_st.origin - f_st.R @ p_world
        render_prior = {"type": "plane", "point": origin_k.tolist(), "normal": f_st.R[:, 2].tolist()}
        c = render_mirror({**st, "prior": render_prior}, surface, SEQ, sensor=SENSOR, rng=10 + k)
        point = origin_k + f_st.R @ (p_world + n_world * err_um * 1e-3)   # a prior that is off by err_um
        prior = PlanePrior(type="plane", point=tuple(point), normal=tuple(f_st.R @ n_world))
        pose = Pose(R=f_st.R.T.tolist(), t=(-f_st.R.T @ origin_k).tolist())
        caps.append(defectkit.Capture(frames=c.frames, meta=c.meta.model_copy(update={"prior": prior, "pose": pose}),
                                      truth=c.truth))
    return caps


def _truth_on_grid(caps, fused, frame0):
    origin_w = np.array(caps[0].meta.pose.R) @ frame0.origin + np.array(caps[0].meta.pose.t)
    axes_w = np.array(caps[0].meta.pose.R) @ frame0.R
    pts = []
    for c in caps:
        p = c.truth.position.reshape(-1, 3)
        p = p[np.isfinite(p).all(axis=1)]
        w = p @ np.array(c.meta.pose.R).T + np.array(c.meta.pose.t)
        pts.append((w - origin_w) @ axes_w)
    p = np.concatenate(pts)
    X, Y = np.meshgrid(fused.x, fused.y)
    return griddata(p[:, :2], p[:, 2], (X, Y), method="linear")


def test_two_overlapping_fields_fuse():
    surface = Sphere(2000.0) + GaussianDent((2.0, 3.0), 1.5, 4.0)
    caps = _posed_views(surface, [(-10.0, 0.0), (10.0, 50.0)])     # field 2's prior is 50 µm off
    fused = reconstruct.fuse(caps)
    frame0 = part_frame(caps[0].prior, caps[0].camera)
    truth = _truth_on_grid(caps, fused, frame0)
    overlap = fused.count == 2
    assert overlap.sum() > 1000
    rms = np.sqrt(np.nanmean((fused.height - truth)[overlap] ** 2))
    assert rms <= 2e-3
    # Without fusion, field 2 alone (its wrong prior) is tens of µm off in the overlap.
    nf2 = normals_from_decoded(caps[1], defectkit.decode(caps[1]))
    R2, t2 = np.array(caps[1].meta.pose.R), np.array(caps[1].meta.pose.t)
    origin_w = np.array(caps[0].meta.pose.R) @ frame0.origin + np.array(caps[0].meta.pose.t)
    axes_w = np.array(caps[0].meta.pose.R) @ frame0.R
    p2 = ((nf2.position[nf2.valid] @ R2.T + t2) - origin_w) @ axes_w
    X, Y = np.meshgrid(fused.x, fused.y)
    alone = griddata(p2[:, :2], p2[:, 2], (X, Y), method="linear")
    assert np.sqrt(np.nanmean((alone - truth)[overlap] ** 2)) > 20e-3
    assert max(abs(o) for o in fused.offsets_mm) < 1e-3
    assert fused.rounds >= 2


def test_fusion_needs_poses_and_overlap():
    surface = Sphere(2000.0)
    caps = _posed_views(surface, [(-10.0, 0.0), (10.0, 0.0)])
    with pytest.raises(defectkit.InputError, match="pose"):
        reconstruct.fuse([caps[0], defectkit.Capture(frames=caps[1].frames,
                                                     meta=caps[1].meta.model_copy(update={"pose": None}))])
    with pytest.raises(defectkit.InputError, match="two"):
        reconstruct.fuse(caps[:1])
    far = _posed_views(surface, [(-40.0, 0.0), (40.0, 0.0)])
    with pytest.raises(defectkit.InputError, match="overlap"):
        reconstruct.fuse(far)
