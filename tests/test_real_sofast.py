"""A real station's capture (OpenCSP's SOFAST facet measurement) against the peer's decoding."""

import numpy as np
import pytest

import defectkit


@pytest.fixture(scope="module")
def sofast(shared_data):
    folder = shared_data / "sofast-facet"
    cap = defectkit.read_capture(folder)
    expected = np.load(folder / "expected.npz")
    return cap, expected


def test_capture_reads_as_described(sofast):
    cap, _ = sofast
    assert cap.frames.shape == (34, 154, 203) and cap.frames.dtype == np.uint8
    assert cap.screen.response is not None
    assert cap.prior.type == "plane"


@pytest.mark.parametrize("fuse", [True, False])
def test_decodes_like_the_peer(sofast, fuse):
    cap, expected = sofast
    mask = expected["mask"].astype(bool)
    dec = defectkit.decode(cap, fuse=fuse)
    assert dec.valid[mask].mean() >= 0.98
    both = mask & dec.valid
    err = np.abs(dec.screen_xy[both] - expected["screen_xy"][both])
    med = np.median(err, axis=0)
    assert np.all(med <= 0.05), med
    # The station shows response-compensated patterns: the decoder notices the frames are
    # sinusoidal and says so rather than forcing the stated response on them.
    assert dec.info["response_model"].startswith("linear")


def test_background_is_not_valid(sofast):
    cap, expected = sofast
    dec = defectkit.decode(cap)
    dark = cap.frames[-1] < 10     # the white frame shows nothing there
    assert dark.sum() > 1000
    assert dec.valid[dark].mean() < 0.01
