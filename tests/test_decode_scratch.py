"""The unwrapping temporaries from a shared pool (``_unwrap.Scratch``) change nothing.

The pool hands out rows it has handed out before, holding whatever the last user left:
every temporary must be written before it is read (or filled, where the fresh arrays
were zeros), and no returned array may be a row of the pool. Against fresh arrays for
every temporary (the allocation it replaced, ``rows_for`` -> 0), bit for bit, on a pool
poisoned with NaN and reused by the next call.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_array_equal

import defectkit
from defectkit import _unwrap, decoding
from defectkit.patterns import phase_sequence
from defectkit.sensor import Sensor

_spec = importlib.util.spec_from_file_location("test_unwrap_kernels", Path(__file__).with_name("test_unwrap_kernels.py"))
tuk = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tuk)


def test_scratch_hands_out_free_rows_and_takes_them_back():
    sc = _unwrap.Scratch(10, 5)
    a = sc.take(2)
    b = sc.take(1, fill=0.0)[0]
    c = sc.take(2, last=True)
    assert a.base is sc.pool and b.base is sc.pool and c.base is sc.pool
    assert np.shares_memory(a, sc.pool[0:2]) and np.shares_memory(b, sc.pool[2]) and np.shares_memory(c, sc.pool[3:5])
    assert np.all(b == 0.0)
    fresh = sc.take(1)          # the pool is full: a fresh array
    assert fresh.base is not sc.pool and not np.shares_memory(fresh, sc.pool)
    sc.give(fresh, a)
    assert sc.free == [True, True, False, False, False]
    d = sc.take(2, fill=7.0)
    assert np.shares_memory(d, sc.pool[0:2]) and np.all(d == 7.0)
    sc.give(b, c, d)
    assert all(sc.free)
    assert _unwrap.Scratch(10, 0).take(3).shape == (3, 10)


def _poisoned(monkeypatch):
    init = _unwrap.Scratch.__init__

    def poisoned(self, P, rows):
        init(self, P, rows)
        if self.pool is not None:
            self.pool.fill(np.nan)
    monkeypatch.setattr(_unwrap.Scratch, "__init__", poisoned)


@pytest.mark.parametrize("case", list(tuk.CASES))
@pytest.mark.parametrize("fuse", [True, False])
def test_unwrap_temporal_from_a_reused_pool_is_bit_identical(case, fuse, monkeypatch):
    H, W = 67, 93
    c0, v0, levels, use = tuk._field(H, W, seed=list(tuk.CASES).index(case), **tuk.CASES[case])
    kw = dict(use=use, z_order=3.0, tile=16, fuse=fuse)
    with monkeypatch.context() as m:
        m.setattr(_unwrap.Scratch, "rows_for", staticmethod(lambda K: 0))
        ref = _unwrap.unwrap_temporal(c0, v0, levels, (H, W), **kw)      # every temporary fresh
    _poisoned(monkeypatch)
    sc = _unwrap.Scratch(H * W, _unwrap.Scratch.rows_for(len(levels) + 1))
    for attempt in range(2):        # the second call gets the first one's leftovers
        out = _unwrap.unwrap_temporal(c0, v0, levels, (H, W), scratch=sc, **kw)
        assert all(sc.free)
        for a in out[:3]:
            assert not np.shares_memory(a, sc.pool)
        for a, b in zip(out[:3], ref[:3]):
            assert_array_equal(a, b)
        assert json.dumps(out[3], sort_keys=True) == json.dumps(ref[3], sort_keys=True)
    assert not np.isnan(sc.pool).all()      # the pool did serve the temporaries


def test_decode_with_axes_sharing_a_pool_is_bit_identical(make_capture, monkeypatch):
    sensor = Sensor(bit_depth=8, full_well_dn=200.0, black_dn=5.0, e_per_dn=20.0, read_noise_dn=0.8)
    cap, _ = make_capture(sequence=phase_sequence((1024.0, 128.0, 16.0), steps=8, uniform=False), h=160, w=176,
                          sensor=sensor, rng=5)
    monkeypatch.setattr(decoding, "SERIAL_AXES_PX", 0)        # the axes in turn, sharing one pool
    with monkeypatch.context() as m:
        m.setattr(_unwrap.Scratch, "rows_for", staticmethod(lambda K: 0))
        ref = defectkit.decode(cap)
    _poisoned(monkeypatch)
    d = defectkit.decode(cap)
    assert ref.valid.mean() > 0.8
    for k in ("screen_xy", "sigma_xy", "valid", "reason", "modulation", "reflectance", "offset", "noise_dn"):
        assert_array_equal(getattr(d, k), getattr(ref, k), err_msg=k)
    assert json.dumps(d.info, sort_keys=True, default=str) == json.dumps(ref.info, sort_keys=True, default=str)


@pytest.mark.parametrize("fuse", [True, False])
def test_unwrap_temporal_handed_inputs_are_the_same_and_let_go(fuse):
    """``handed=[(period, c0, v0), *levels]``: the same result as the positional inputs, and
    the list emptied (its arrays are then the call's alone, freed as it is done with them)."""
    import weakref

    H, W = 67, 93
    c0, v0, levels, use = tuk._field(H, W, seed=1, **tuk.CASES["paint bias"])
    kw = dict(use=use, z_order=3.0, tile=16, fuse=fuse)
    ref = _unwrap.unwrap_temporal(c0, v0, levels, (H, W), **kw)
    handed = [(None, c0.copy(), v0.copy())] + [(p, c.copy(), v.copy()) for p, c, v in levels]
    gone = [weakref.ref(a) for _, c, v in handed for a in (c, v)]
    out = _unwrap.unwrap_temporal(None, None, None, (H, W), handed=handed, **kw)
    assert handed == []
    assert all(r() is None for r in gone)
    for a, b in zip(out[:3], ref[:3]):
        assert_array_equal(a, b)
    assert json.dumps(out[3], sort_keys=True) == json.dumps(ref[3], sort_keys=True)
