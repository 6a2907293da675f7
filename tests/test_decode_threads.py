"""The decoder's result does not depend on how it shares the work between threads.

Small fields unwrap the two axes side by side; fields of ``SERIAL_AXES_PX`` or more one
axis after the other, each axis's pointwise passes split over contiguous pixel ranges
(``defectkit._unwrap.split_pixels``). Both, and one thread, must give the same arrays and
the same ``info``, bit for bit, on fields large enough (>= 2^16 px) for the split to run.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.testing import assert_array_equal

import defectkit
from defectkit import decoding
from defectkit.patterns import phase_sequence
from defectkit.sensor import Sensor

SENSOR8 = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=20.0, read_noise_dn=0.8)


def _sequences():
    gray = []
    for axis in ("x", "y"):
        gray += phase_sequence((32.0,), steps=8, gray_stripe=32, gray_bits=5, axes=(axis,), uniform=False)
        gray += phase_sequence((256.0,), steps=4, axes=(axis,), uniform=False)
    unequal = np.array([0.0, 0.7, 1.5, 2.4, 3.2, 3.9, 4.8, 5.6])
    return {"phase, unequal steps": phase_sequence((1024.0, 128.0, 16.0), shifts=unequal, uniform=False),
            "gray + phase": gray}


@pytest.mark.parametrize("kind", list(_sequences()))
def test_thread_split_is_bit_identical(make_capture, monkeypatch, kind):
    cap, _ = make_capture(sequence=_sequences()[kind], h=256, w=288, sensor=SENSOR8, rng=3)
    assert cap.frames.shape[1] * cap.frames.shape[2] >= 1 << 16
    out = {}
    for name, threads, serial in (("one thread", 1, 1 << 40), ("axes side by side", 2, 1 << 40),
                                  ("axes in turn, passes split", 2, 0), ("split in three", 3, 0)):
        monkeypatch.setattr(decoding, "AXIS_THREADS", threads)
        monkeypatch.setattr(decoding, "SERIAL_AXES_PX", serial)
        out[name] = defectkit.decode(cap)
    ref = out.pop("one thread")
    assert ref.valid.mean() > 0.8
    for name, d in out.items():
        for k in ("screen_xy", "sigma_xy", "reason", "modulation", "reflectance", "offset", "noise_dn"):
            assert_array_equal(getattr(d, k), getattr(ref, k), err_msg=f"{name}: {k}")
        assert json.dumps(d.info, sort_keys=True, default=str) == json.dumps(ref.info, sort_keys=True, default=str)
