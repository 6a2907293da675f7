"""Decoding a capture: which screen point each camera pixel sees.

The public face of the decoder (``defectkit.decode``); the work is done along its seams:

- :mod:`defectkit._phase`: the phase fit per pixel and period (any set of at least three
  shifts, clipped samples refitted) and the screen response model, checked against the
  harmonics the frames show;
- :mod:`defectkit._noise`: the intensity noise, from the stated radiometry (checked against
  the residuals), from fit residuals on a sample of pixels, or spatially;
- :mod:`defectkit._unwrap`: fringe orders by joint maximum likelihood over the periods with
  empirical errors (temporal), or spatial unwrapping for relative decodes, and the fusion;
- :mod:`defectkit._graycode`: Gray-code bits and their margins;
- :mod:`defectkit._diagnosis`: the sequence checked against the frames (input mistakes
  named in one line).

The route each axis takes (temporal, Gray code, spatial, ambiguous) is decided once, from
the sequence and :class:`DecodeOptions`, and recorded in ``Decoded.info`` with the options.
Every pixel gets a reason code (``shared/interfaces.md``); nothing that fails a check is
reported valid.

Noise floor: with N equally spaced shifts, intensity noise sigma_I and fringe amplitude B,
the phase noise is ``sigma_phi = sigma_I * sqrt(2 / N) / B`` (DESIGN.md); the fit reaches it
and ``sigma_xy`` reports it per pixel, with the errors the period pairs show beyond it.
"""

from __future__ import annotations

import dataclasses
import math
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from . import _diagnosis
from ._errors import CaptureError
from ._graycode import _gray_decode, _gray_reference, _gray_span, gray_to_phase, weak_bits
from ._noise import LevelModel, _chi2_median_ratio, _noise_from_residuals, _noise_spatial  # noqa: F401  (re-exported)
from ._phase import (_BLOCK, _PhaseFit, _design, _profile_at, _projector, fit_from_projection, fit_phase,  # noqa: F401  (re-exported)
                     gamma_from_ratio, harmonic_evidence, profile_harmonic_ratio,
                     refit_clipped, rss_without_harmonic)
from ._unwrap import Scratch, region_offsets, split_pixels, unwrap_spatial, unwrap_temporal
from .capture import Capture, GrayPattern, PhasePattern, UniformPattern
from .geometry import prior_screen_xy  # noqa: F401  (re-exported: the tests and diagnoses use it)
from .patterns import ScreenResponse

__all__ = ["Decoded", "DecodeOptions", "decode", "REASONS", "fit_phase"]

#: Reason codes of ``Decoded.reason`` (interfaces.md).
REASONS = {
    0: "ok",
    1: "no signal",
    2: "low modulation",
    3: "saturated",
    4: "fringe order inconsistent",
    5: "off the screen",
    6: "ambiguous",
    7: "spatial unwrapping unreliable",
}
OK, NO_SIGNAL, LOW_MODULATION, SATURATED, ORDER, OFF_SCREEN, AMBIGUOUS, SPATIAL = range(8)

_TWO_PI = 2.0 * np.pi
#: Variance (px^2) of a period that shows no fringe: it adds nothing to the likelihood.
_UNINFORMATIVE = 1e30
#: Threads the decoder uses: the fit's pixel blocks, the two axes side by side on small
#: fields, the pointwise passes of one axis on large ones (1: none). Batch workers that
#: already fill the cores set it to 1. The result does not depend on it.
AXIS_THREADS = 2
#: Fields of at least this many pixels unwrap one axis after the other, each axis's
#: pointwise passes shared by the threads: two axes side by side hold two axes' working
#: sets at once (at 5 MP some 0.7 GB more at the peak).
SERIAL_AXES_PX = 1 << 21


@dataclasses.dataclass(frozen=True)
class DecodeOptions:
    """Every choice the decoder takes from its caller, recorded in ``Decoded.info["options"]``.

    Attributes
    ----------
    noise_dn : float, optional
        Intensity noise sigma_I, DN. Default: from ``camera.radiometry`` (read, shot and
        quantisation noise, checked against the residuals), else estimated from the fit
        residuals on a sample of pixels (spatially when no period has more than three
        shifts). ``decode`` also accepts an (H, W) array (recorded as ``"array"``).
    min_snr : float
        Least phase signal-to-noise ``1 / sigma_phi`` of the decoded coordinate, expressed at
        the finest period (all periods fused): below it, reason 2 (low modulation).
    min_signal_snr : float
        Least black-corrected offset over noise, A / sigma_I (reason 1).
    z_order : float
        A choice of fringe orders is trusted when the next-best choice is at least
        ``z_order**2`` worse in chi-square (reason 4 otherwise); a Gray bit needs a margin of
        ``z_order`` noise sigma; a period disagreeing with the finest by more than
        ``z_order`` sigma is left out of the fusion.
    fuse : bool
        Fuse all unwrapped periods with their empirical weights (else the finest alone).
    linearize : bool
        Model the screen response; False fits a plain sinusoid.
    response : {'auto', 'stated'}
        ``auto`` checks the stated response against the second harmonic the frames show and
        decodes with a fitted gamma (or a plain sinusoid) where it does not fit, with a
        one-line warning; ``stated`` always uses the stated one.
    max_periods : int, optional
        Use only this many periods per axis: the coarsest and the finest ones after it.
    precision : {'float32', 'float64'}
        Accumulation type of the phase projection.
    unwrap : {'auto', 'temporal', 'spatial'}
        ``auto``: temporal (or Gray code) where the sequence makes coordinates absolute,
        spatial (relative) otherwise; ``temporal`` never unwraps spatially (reason 6 where
        not absolute); ``spatial`` unwraps the coarsest period spatially in any case.
    reference : (u, v, x, y), optional
        A camera pixel known to see screen point (x, y), for relative decodes; default the
        capture's ``reference``.
    tile : int
        Side of the tiles, camera px, over which the period pairs' residuals are measured
        locally.
    diagnose : bool
        Check the sequence against the frames (input mistakes raise a one-line error).
    """

    noise_dn: float | None = None
    min_snr: float = 3.0
    min_signal_snr: float = 5.0
    z_order: float = 4.0
    fuse: bool = True
    linearize: bool = True
    response: str = "auto"
    max_periods: int | None = None
    precision: str = "float32"
    unwrap: str = "auto"
    reference: tuple | None = None
    tile: int = 16
    diagnose: bool = True

    def __post_init__(self):
        if self.unwrap not in ("auto", "temporal", "spatial"):
            raise ValueError(f"unwrap must be 'auto', 'temporal' or 'spatial', got {self.unwrap!r}")
        if self.response not in ("auto", "stated"):
            raise ValueError(f"response must be 'auto' or 'stated', got {self.response!r}")
        p = np.dtype(self.precision).name
        if p not in ("float32", "float64"):
            raise ValueError(f"precision must be float32 or float64, got {self.precision!r}")
        object.__setattr__(self, "precision", p)
        if self.reference is not None:
            ref = tuple(float(v) for v in self.reference)
            if len(ref) != 4:
                raise ValueError("reference must be (u, v, x, y): a camera pixel and the screen point it sees")
            object.__setattr__(self, "reference", ref)

    def as_dict(self) -> dict:
        out = dataclasses.asdict(self)
        if out["noise_dn"] is not None and np.ndim(out["noise_dn"]):
            out["noise_dn"] = "array"
        return out


@dataclasses.dataclass(frozen=True)
class Decoded:
    """Decoded screen coordinates of one capture, per camera pixel.

    Attributes
    ----------
    screen_xy : (H, W, 2) float64 array
        Screen coordinate (x, y) seen by each pixel, screen px; NaN where invalid.
    valid : (H, W) bool array
        True where every decoded axis passed all checks.
    reason : (H, W) uint8 array
        0 ok, 1 no signal, 2 low modulation, 3 saturated, 4 fringe order inconsistent,
        5 off the screen, 6 ambiguous, 7 spatial unwrapping unreliable (:data:`REASONS`).
    modulation : (H, W, 2) float64 array
        Fringe amplitude over offset (B/A) of the finest period, per axis (NaN for an axis
        without phase frames).
    reflectance : (H, W) float64 array
        Black-corrected mean grey value over the sequence as a fraction of full scale (the
        seed's summed grey values, independent of the frame count).
    sigma_xy : (H, W, 2) float64 array
        Standard deviation of ``screen_xy``, screen px (NaN where invalid): the predicted
        noise with what the periods' disagreement shows beyond it.
    offset : (H, W) float64 array
        Black-corrected fringe offset A of the finest period, DN (mean over axes).
    noise_dn : (H, W) float64 array
        Intensity noise sigma_I used for the checks, DN.
    info : dict
        How it was decoded: the options, per axis the periods, route, whether absolute and
        the offset's source, the measured offsets between periods and the fusion; the noise
        source, the response model and a one-line ``response_warning`` (or None).
    absolute : (2,) bool array
        Per axis (x, y): False where the coordinates are relative (spatially unwrapped).
    """

    screen_xy: np.ndarray
    valid: np.ndarray
    reason: np.ndarray
    modulation: np.ndarray
    reflectance: np.ndarray
    sigma_xy: np.ndarray
    offset: np.ndarray
    noise_dn: np.ndarray
    info: dict
    absolute: np.ndarray = dataclasses.field(default_factory=lambda: np.ones(2, dtype=bool))

    def arrays(self) -> dict:
        """The arrays ``defectkit decode --out`` writes."""
        return {k: getattr(self, k) for k in
                ("screen_xy", "valid", "reason", "modulation", "reflectance", "sigma_xy", "offset", "absolute")}


# ----------------------------------------------------------------------------- plan

@dataclasses.dataclass
class _AxisPlan:
    phases: list            # [(period, [frame idx], [shift])], coarsest first
    gray: dict | None       # {"stripe": s, "bits": {bit: (idx, idx_inv or None)}}


def _plan(capture: Capture, max_periods: int | None = None) -> tuple[dict, list]:
    src = capture.path or "capture"
    phase = defaultdict(list)
    gray = defaultdict(dict)
    uniform = []
    for i, e in enumerate(capture.sequence):
        if isinstance(e, PhasePattern):
            phase[(e.axis, e.period_px)].append((i, e.shift_rad))
        elif isinstance(e, GrayPattern):
            slot = gray[(e.axis, e.stripe_px)].setdefault(e.bit, [None, None])
            k = 1 if e.inverted else 0
            if slot[k] is not None:
                raise CaptureError(src, f"sequence[{i}]", f"repeats gray bit {e.bit} of axis {e.axis}")
            slot[k] = i
        elif isinstance(e, UniformPattern):
            uniform.append((i, e.level))
    plans = {}
    for axis in ("x", "y"):
        periods = sorted({p for (a, p) in phase if a == axis}, reverse=True)
        plist = []
        for p in periods:
            items = phase[(axis, p)]
            shifts = np.array([s for _, s in items])
            if len(items) < 3:
                raise CaptureError(src, "sequence", f"axis {axis} period {p:g} has {len(items)} phase frames; at least 3 are needed")
            try:
                _projector(shifts)
            except ValueError as exc:
                raise CaptureError(src, "sequence", f"axis {axis} period {p:g}: {exc}") from None
            plist.append((float(p), [i for i, _ in items], shifts))
        stripes = [s for (a, s) in gray if a == axis]
        if len(stripes) > 1:
            raise CaptureError(src, "sequence", f"axis {axis} has Gray codes of several stripe widths {sorted(stripes)}")
        g = None
        if stripes:
            bits = gray[(axis, stripes[0])]
            for b, (i0, i1) in bits.items():
                if i0 is None:
                    raise CaptureError(src, "sequence", f"axis {axis} gray bit {b} has only its inverted frame")
            levels = {lv for _, lv in uniform}
            if any(i1 is None for i0, i1 in bits.values()) and not ({0.0, 1.0} <= levels):
                raise CaptureError(src, "sequence",
                                   f"axis {axis}: gray bits need their inverted frames or white and black uniform frames")
            present = sorted(bits)
            if present != list(range(present[0], present[0] + len(present))):
                raise CaptureError(src, "sequence", f"axis {axis} gray bits {present} are not contiguous")
            g = {"stripe": float(stripes[0]), "bits": {b: tuple(v) for b, v in bits.items()}}
        if plist or g:
            plans[axis] = _AxisPlan(plist, g)
    if not plans:
        raise CaptureError(src, "sequence", "holds no phase or gray frames: nothing to decode")
    for plan in plans.values():
        if max_periods is not None and len(plan.phases) > max_periods:
            # Keep the coarsest (it makes the coordinate absolute) and the finest others.
            ph = plan.phases
            plan.phases = [ph[0]] + ph[len(ph) - (max_periods - 1):] if max_periods > 1 else [ph[-1]]
    return plans, uniform


def _route(plan: _AxisPlan, S: int, unwrap: str) -> tuple[str, str]:
    """How an axis is made absolute, decided once: (kind, description for ``info``).

    kind is ``temporal``, ``gray``, ``spatial`` or ``ambiguous``.
    """
    phases = plan.phases
    gray_spans = plan.gray is not None and _gray_span(plan.gray) >= S
    phase_spans = bool(phases) and phases[0][0] >= S
    if unwrap == "spatial" and phases:
        return "spatial", f"spatial unwrapping of period {phases[0][0]:g} px (relative)"
    if plan.gray is not None and (gray_spans or not phase_spans):
        r = f"gray (stripe {plan.gray['stripe']:g} px, bits {sorted(plan.gray['bits'])})"
        if gray_spans:
            return "gray", r
        return "ambiguous", f"ambiguous: {r} spans {_gray_span(plan.gray):g} px < screen {S} px"
    if phase_spans:
        return "temporal", f"temporal unwrapping from period {phases[0][0]:g} px"
    if unwrap == "auto":
        return "spatial", (f"spatial unwrapping of period {phases[0][0]:g} px (relative: coarsest period "
                           f"{phases[0][0]:g} px < screen {S} px and no Gray code)")
    return "ambiguous", f"ambiguous: coarsest period {phases[0][0]:g} px < screen {S} px and no Gray code"


def decode(capture: Capture, options: DecodeOptions | None = None, **overrides) -> Decoded:
    """Decode a capture into screen coordinates per camera pixel.

    Parameters
    ----------
    capture : Capture
        Frames and sequence (``read_capture`` or built in memory).
    options : DecodeOptions, optional
        All choices (:class:`DecodeOptions`); keyword arguments override single fields,
        e.g. ``decode(cap, fuse=False)``.

    Returns
    -------
    Decoded
    """
    noise = overrides.pop("noise_dn", None if options is None else options.noise_dn)
    if "precision" in overrides:
        overrides["precision"] = np.dtype(overrides["precision"]).name
    opts = options or DecodeOptions()
    try:
        opts = dataclasses.replace(opts, noise_dn=None if noise is None or np.ndim(noise) else float(noise),
                                   **overrides)
    except TypeError as exc:
        raise TypeError(f"decode: {exc}") from None
    # Degenerate pixels (dark, clipped) give NaN on purpose; every check below treats NaN
    # as a failure (``~(x >= threshold)``), so the floating-point warnings carry no news.
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return _decode(capture, opts, noise)


def _sample_columns(P: int, runs: int = 16, run: int = 1024) -> np.ndarray:
    """Contiguous runs of pixels spread over the field (all pixels of a small field)."""
    if P <= runs * run:
        return np.arange(P)
    starts = np.linspace(0, P - run, runs).astype(np.int64)
    return np.unique(np.concatenate([np.arange(s0, s0 + run) for s0 in starts]))


def _choose_response(flat_s, plans, stated: ScreenResponse, opts, clip_kwargs, screen):
    """The response to decode with, its name for ``info``, a one-line warning or None."""
    desc = _describe_response(screen) if opts.linearize else "linear (linearize=False)"
    if not opts.linearize:
        return ScreenResponse(), "linear", None, {"stated": desc}
    num = den = 0.0
    periods = [(p, idx, sh) for plan in plans.values() for p, idx, sh in plan.phases if len(sh) >= 4]
    # The finest period's harmonics blur first: judge on the others when there are some.
    if len(periods) > 2:
        finest = min(p for p, _, _ in periods)
        periods = [t for t in periods if t[0] > finest] or periods
    for p, idx, sh in periods:
        X = flat_s[idx]
        f = fit_phase(X, sh, need_rss=False, **clip_kwargs)
        B = f.amplitude
        fin = np.isfinite(B) & ~f.saturated
        if np.count_nonzero(fin) < 16:
            continue
        lit = fin & (B >= 0.3 * np.percentile(B[fin], 95))
        if clip_kwargs.get("clip_hi") is not None:
            lit &= X.max(axis=0) < clip_kwargs["clip_hi"]
        if np.count_nonzero(lit) < 16:
            continue
        sub = _PhaseFit(**{k: getattr(f, k)[lit] for k in _PhaseFit._ARRAYS}, dof=f.dof)
        h, d = harmonic_evidence(X[:, lit], sh, sub)
        if d > 0 and np.isfinite(h):
            num += h * d
            den += d
    rinfo = {"stated": desc}
    if den <= 0:
        rinfo["check"] = "not checked (no period with four or more shifts)"
        return stated, "linear" if stated.is_linear else "response", None, rinfo
    h = num / den
    h_stated = profile_harmonic_ratio(stated)
    rinfo.update(harmonic_ratio=round(h, 4), stated_harmonic_ratio=round(h_stated, 4))
    tol = 0.03
    if abs(h - h_stated) <= tol or opts.response == "stated":
        return stated, "linear" if stated.is_linear else "response", None, rinfo
    g = gamma_from_ratio(h)
    rinfo["fitted_gamma"] = round(g, 3)
    if abs(h) <= tol:
        return (ScreenResponse(), "linear (frames are sinusoidal: the stated response does not fit them)",
                f"stated {desc} does not fit the frames; they are sinusoidal (fitted gamma {g:.2f}): decoded as such",
                rinfo)
    warning = f"stated {desc} does not fit the frames; fitted {g:.2f}"
    # With N shifts the first harmonic that aliases onto the fundamental is the (N-1)-th:
    # where the fitted profile has next to none of it, plain sinusoids are unbiased and
    # robust to any response shape (a harmonic-insensitive estimate); else the fitted gamma.
    fitted = ScreenResponse(gamma=g)
    n_min = min(len(sh) for _, _, sh in periods)
    alias = max(abs(profile_harmonic_ratio(fitted, k=n - 1)) for n in {len(sh) for _, _, sh in periods})
    rinfo["aliased_harmonic_ratio"] = round(alias, 5)
    if alias < 0.003:
        return (ScreenResponse(), f"linear (harmonic-insensitive with {n_min} or more shifts; the stated response "
                                  f"does not fit the frames, fitted gamma {g:.2f})", warning, rinfo)
    return fitted, f"fitted gamma {g:.2f} (the stated response does not fit the frames)", warning, rinfo


def _describe_response(screen) -> str:
    if screen.response is not None:
        return f"response table ({len(screen.response)} rows)"
    return f"gamma {screen.gamma:g}"


def _decode(capture, opts: DecodeOptions, noise_dn):
    plans, uniform = _plan(capture, opts.max_periods)
    frames = capture.frames
    F, H, W = frames.shape
    P = H * W
    flat = frames.reshape(F, P)
    meta = capture.meta
    rad = meta.camera.radiometry
    black = float(rad.black_dn) if rad is not None else 0.0
    full = capture.full_scale
    screen_size = {"x": meta.screen.size_px[0], "y": meta.screen.size_px[1]}
    routes = {axis: _route(plan, screen_size[axis], opts.unwrap) for axis, plan in plans.items()}
    precision = np.dtype(opts.precision).type
    cols = _sample_columns(P)
    flat_s = flat[:, cols]
    clip_kwargs = dict(clip_lo=0 if black > 0.5 else None,  # 0 below black: clipped
                       clip_hi=capture.saturation_dn)
    if opts.diagnose:
        _diagnosis.check_sequence(capture, plans, uniform, flat_s, cols, black)

    stated = ScreenResponse.from_screen(meta.screen) if opts.linearize else ScreenResponse()
    response, response_model, warning, rinfo = _choose_response(flat_s, plans, stated, opts, clip_kwargs,
                                                                 meta.screen)
    fit_kwargs = dict(response=response, precision=precision, **clip_kwargs)

    # Noise: given, radiometric (checked against residuals on the sample), or from residuals.
    q2 = 1.0 / 12.0
    have_radiometry = rad is not None and (rad.read_noise_dn > 0 or bool(rad.e_per_dn))
    given = None
    if noise_dn is not None:
        given = np.broadcast_to(np.asarray(noise_dn, dtype=np.float64), (H, W)).reshape(P)
        noise_source = "given"
    elif have_radiometry:
        noise_source = "radiometry"
    else:
        noise_source = None
    level_model = None
    noise_factor = 1.0
    if given is None:
        fs = {(axis, p): fit_phase(flat_s[idx], sh, need_rss=True, **fit_kwargs)
              for axis, plan in plans.items() for p, idx, sh in plan.phases}
        level_s = _level(fs, black, cols.size)
        rss = np.zeros(cols.size)
        dof = np.zeros(cols.size)
        for (axis, p), f in fs.items():
            # Noise from the plain sinusoid's residual with the field's harmonics taken out:
            # a response model's own residual (Gauss-Newton on few shifts) reads the
            # brightness-dependent noise of the samples it leans on, not sigma_I.
            idx, sh = next((i, s_) for p_, i, s_ in plans[axis].phases if p_ == p)
            r = rss_without_harmonic(flat_s[idx], sh, f.linear if f.linear is not None else f)
            ok = np.isfinite(r)
            rss += np.where(ok, r, 0.0)
            dof += np.where(ok, f.dof_px, 0)
        if noise_source == "radiometry":
            shot = np.maximum(level_s, 0.0) / rad.e_per_dn if rad.e_per_dn else 0.0
            pred = np.broadcast_to(rad.read_noise_dn ** 2 + shot + q2, level_s.shape)
            lit = (dof > 0) & np.isfinite(rss) & (level_s > 0)
            if fs:
                amp = np.min([np.nan_to_num(f.amplitude) for f in fs.values()], axis=0)
                lit &= amp > 3.0 * np.sqrt(pred)
            if np.count_nonzero(lit) >= 32:
                r = rss[lit] / dof[lit] / pred[lit] / _chi2_median_ratio(dof[lit])
                k = float(np.sqrt(np.median(r)))
                if k > 1.3:
                    noise_factor = k
                    noise_source = f"radiometry x {k:.2f} (residuals exceed it)"
        else:
            level_model = _noise_from_residuals(level_s, rss, dof, level_s > 0)
            noise_source = "residuals (sample)" if level_model is not None else "spatial"
            if level_model is None:
                spatial = math.hypot(_noise_spatial(frames), math.sqrt(q2))
                level_model = LevelModel.constant_of(spatial ** 2)

    # Each sample's noise variance by its grey value (DN -> DN^2): a response-model fit
    # weighs the samples that carry the phase by their own noise (shot noise grows with
    # brightness, and under a gamma the bright samples carry the phase).
    if given is not None:
        noise_var = None
    elif noise_source.startswith("radiometry"):
        e_dn = rad.e_per_dn
        noise_var = lambda dn: ((rad.read_noise_dn ** 2 + (np.maximum(dn - black, 0.0) / e_dn if e_dn else 0.0)  # noqa: E731
                                 + q2) * noise_factor ** 2)
    else:
        noise_var = lambda dn: np.maximum(level_model(np.maximum(dn - black, 0.0)), 0.0) + q2  # noqa: E731
    fits, frame_sum = _fit_field(flat, plans, dict(fit_kwargs, noise_var=noise_var), precision)

    if given is not None:
        sigma = np.broadcast_to(np.maximum(given.astype(np.float64), math.sqrt(q2)), (P,)).astype(np.float64)
    elif fits and len({f.offset.dtype for f in fits.values()}) == 1:
        # The level and the noise in two compiled passes (the same values as the numpy
        # formulation ``tests/test_decode_noise.py`` keeps: _level's sum, the interpolation
        # of the residual model or the radiometry, the floor at the quantisation noise).
        # Pointwise: the threads share the pixels (contiguous ranges, the same values).
        from . import _decode_kernels as kern

        sigma = np.empty(P)
        offs = tuple(f.offset for f in fits.values())
        by_radiometry = noise_source.startswith("radiometry")

        def noise_range(lo, hi):
            level = np.empty(hi - lo)
            kern.mean_offset_level_into(tuple(o[lo:hi] for o in offs), black, level)
            if by_radiometry:
                kern.sigma_radiometry_into(level, float(rad.read_noise_dn ** 2), float(rad.e_per_dn or 0.0), q2,
                                           float(noise_factor), math.sqrt(q2), sigma[lo:hi])
            else:
                kern.sigma_from_level_into(level, level_model.centres, level_model.meds, level_model.constant, q2,
                                           math.sqrt(q2), sigma[lo:hi])

        split_pixels(noise_range, P, AXIS_THREADS)
        offs = None
    else:
        level = _level(fits, black, P)
        if noise_source.startswith("radiometry"):
            shot = np.maximum(level, 0.0) / rad.e_per_dn if rad.e_per_dn else 0.0
            sigma = np.sqrt(rad.read_noise_dn ** 2 + shot + q2) * noise_factor
        else:
            sigma = np.sqrt(np.maximum(level_model(level), 0.0) + q2)
        level = shot = None
        sigma = np.broadcast_to(np.maximum(sigma, math.sqrt(q2)), (P,)).astype(np.float64)

    if frame_sum is None:
        frame_sum = np.sum(flat, axis=0, dtype=np.float32 if F <= 256 else np.float64)
    mean = frame_sum.astype(np.float64) / F
    del frame_sum
    reflectance = (mean - black) / max(full - black, 1.0)

    reason = np.zeros(P, dtype=np.uint8)

    def flag(mask, code):
        reason[mask & (reason == 0)] = code

    if fits:
        # Saturated in any period (3), else the least offset below min_signal_snr sigma (1).
        from . import _decode_kernels as kern

        offs, sats = tuple(f.offset for f in fits.values()), tuple(f.saturated for f in fits.values())
        split_pixels(lambda lo, hi: kern.signal_flags(tuple(o[lo:hi] for o in offs), tuple(m[lo:hi] for m in sats),
                                                      black, sigma[lo:hi], float(opts.min_signal_snr), reason[lo:hi],
                                                      SATURATED, NO_SIGNAL), P, AXIS_THREADS)
        offs = sats = None
    else:
        flag(~(mean - black >= opts.min_signal_snr * sigma), NO_SIGNAL)
    if any(plan.phases for plan in plans.values()):
        mean = None         # the offset comes from the fits: 8 B per pixel less from here on

    s2_32 = (sigma * sigma).astype(np.float32)
    # The (P, 2) float64 outputs are formed at the end from each axis's own arrays (its
    # modulation in the fits' precision, its coordinate and sigma as they come): formed
    # here, 48 B per pixel sat in memory through the unwrapping, at its peak (at 5 MP some
    # 160-240 MB more, faulted in early; the values are the same, the casts exact).
    axis_mod = {}
    axis_xs = {}
    offsets = []
    absolute = np.ones(2, dtype=bool)
    axes_info = {}
    # Per axis: its periods' coordinates and variances, and its own low-modulation flags,
    # first; the two axes are then unwrapped side by side (the kernels and numpy release
    # the GIL), each judging its statistics on the pixels flagged so far or by its own
    # checks, and their flags are applied in axis order as before.
    prepared = {}
    threads = len(plans) == 2 and P >= (1 << 16)
    levels = dict(zip(plans, _map(lambda a: _period_levels(a, plans[a], fits, s2_32, (H, W)), plans, threads)))
    for axis, plan in plans.items():
        j = {"x": 0, "y": 1}[axis]
        kind, desc = routes[axis]
        axes_info[axis] = {"periods": [p for p, _, _ in plan.phases], "route": desc, "absolute": kind != "spatial"}
        flags = []
        if kind == "ambiguous":
            flags.append((np.ones(P, dtype=bool), AMBIGUOUS))
        per = levels[axis]
        if plan.phases:
            finest = fits[(axis, plan.phases[-1][0])]
            axis_mod[j] = finest.amplitude / (finest.offset - black)
            offsets.append(finest.offset - black)
            inv = sum(1.0 / v for _, _, v in per)
            q_eff = plan.phases[-1][0] / (_TWO_PI * np.sqrt(1.0 / inv))
            flags.append((~(q_eff >= opts.min_snr), LOW_MODULATION))
            inv = q_eff = None
        prepared[axis] = (kind, per, flags)
    # The fits' other arrays are not read again: at 5 MP they are some 140 B per pixel.
    fits = finest = f = None
    base = reason == 0
    work = {}
    for axis, (kind, per, flags) in prepared.items():
        use = base.copy()
        for mask, _ in flags:
            use &= ~mask
        work[axis] = dict(axis=axis, plan=plans[axis], kind=kind, per=per, use=use, flat=flat, uniform=uniform,
                          sigma=sigma, capture=capture, opts=opts, shape=(H, W), size=screen_size[axis],
                          threads=AXIS_THREADS if P >= SERIAL_AXES_PX else 1)
    per = None
    serial = not (threads and P < SERIAL_AXES_PX)
    if serial and work:
        # One after the other, the axes' unwrapping temporaries come from one pool: the
        # second axis reuses the rows the first touched instead of faulting in fresh pages
        # (at 5 MP, memory freed a second or two before is reclaimed by the system, and
        # its first touch again cost more than the arithmetic); see _unwrap.Scratch.
        shared = Scratch(P, max(Scratch.rows_for(len(plans[a].phases)) for a in work))
        for w in work.values():
            w["scratch"] = shared
        shared = w = None       # the pool goes with work (480 MB touched at 5 MP)
    done = {}

    def run_axis(w):
        # each axis's coordinate and sigma are kept as they come (one pair of (P,) fields
        # per axis, not the (P, 2) outputs for both all along)
        axis = w["axis"]
        # its periods' coordinates are not read again: only w["per"] refers to them from
        # here, which the temporal route empties (each freed as the unwrapping is done
        # with it), or freed with w before the next axis
        levels[axis] = None
        prepared[axis] = prepared[axis][:1] + (None,) + prepared[axis][2:]
        x, s, axis_flags, extra_info = _decode_axis(**w)
        w["per"] = None
        axis_xs[{"x": 0, "y": 1}[axis]] = (x, s)
        done[w["axis"]] = (axis_flags, extra_info)

    _map(run_axis, work.values(), not serial)
    del work
    for axis, (kind, per, flags) in prepared.items():
        j = {"x": 0, "y": 1}[axis]
        axis_flags, extra_info = done[axis]
        for mask, code in flags + axis_flags:
            flag(mask, code)
        axes_info[axis].update(extra_info)
        absolute[j] = kind != "spatial"

    offset = (sum(offsets) / len(offsets)) if offsets else mean - black
    screen_xy = np.full((P, 2), np.nan)
    sigma_xy = np.full((P, 2), np.nan)
    modulation = np.full((P, 2), np.nan)
    for j in sorted(axis_xs):
        screen_xy[:, j], sigma_xy[:, j] = axis_xs.pop(j)
    for j in sorted(axis_mod):
        modulation[:, j] = axis_mod.pop(j)
    bad = reason != 0
    screen_xy[bad] = np.nan
    sigma_xy[bad] = np.nan
    # What reason 4 means here, for health checks: uncertain orders are not evidence of
    # motion (that is a shift between the periods' mean images); the periods' measured
    # smooth offset says whether a diffuse lobe or defocus is at work.
    lit = reason != NO_SIGNAL
    share4 = float(np.mean(reason[lit] == ORDER)) if lit.any() else 0.0
    offs = [max(abs(v) for v in c["offset_p5_p95_px"]) for a in axes_info.values()
            for c in a.get("periods_compared", {}).values() if isinstance(c, dict) and "offset_p5_p95_px" in c]
    order_flags = {"share_of_lit": round(share4, 4), "largest_period_offset_px": round(max(offs), 3) if offs else None,
                   "cause": ("fringe orders uncertain where the periods disagree beyond their measured errors "
                             "(low modulation, a diffuse lobe, defocus or a sequence mistake); not evidence of motion, "
                             "which shows as a shift between the periods' mean images") if share4 > 0 else None}
    info = {"options": opts.as_dict(), "axes": axes_info, "noise": noise_source, "black_dn": black,
            "order_flags": order_flags,
            "response_model": response_model, "response_warning": warning, "response": rinfo,
            "absolute": {a: bool(absolute[{"x": 0, "y": 1}[a]]) for a in plans}}
    valid = reason == 0
    return Decoded(
        screen_xy=screen_xy.reshape(H, W, 2),
        valid=valid.reshape(H, W),
        reason=reason.reshape(H, W),
        modulation=modulation.reshape(H, W, 2),
        reflectance=reflectance.reshape(H, W),
        sigma_xy=sigma_xy.reshape(H, W, 2),
        offset=offset.reshape(H, W),
        noise_dn=sigma.reshape(H, W),
        info=info,
        absolute=absolute,
    )


def _map(fn, items, parallel):
    """``[fn(i) for i in items]``, in :data:`AXIS_THREADS` threads where ``parallel`` and
    more than one is allowed (the kernels are nogil and numpy releases the GIL)."""
    if parallel and AXIS_THREADS > 1:
        with ThreadPoolExecutor(max_workers=AXIS_THREADS) as pool:
            return list(pool.map(fn, items))
    return [fn(i) for i in items]


def _period_levels(axis, plan, fits, s2_32, shape):
    """Per period of an axis: (period, wrapped coordinate (P,) px, predicted variance (P,) px^2).

    The amplitude's noise bias is taken out of B^2 so that low modulation is not
    over-trusted; variances in float32 (weights and tests only; coordinates stay float64).
    The coordinate and variance are written over the fit's ``phase`` and ``var_unit``,
    which are not valid afterwards.
    """
    H, W = shape
    P = H * W
    from . import _decode_kernels as kern

    per = []
    for p, idx, sh in plan.phases:
        f = fits[(axis, p)]
        minv = _projector(sh)[1]
        c_noise = np.float32(minv[1, 1] + minv[2, 2])
        B2u = np.empty(P, np.float32)       # numpy's: see _unwrap.unwrap_temporal
        n_low = kern.period_power_into(f.amplitude, s2_32, c_noise, B2u)
        # The 3 x 3 mean matters only at low modulation, where one pixel's B^2 is noisy.
        B2e = _local_power(B2u, (H, W)) if n_low > 0.001 * P else B2u
        # A period whose amplitude is not detected at 3 sigma (B^2 against its chi-square
        # with two degrees of freedom under no fringe) has a uniform phase: it carries no
        # information (an all but infinite variance); it does not gate the pixel.
        # The coordinate and variance overwrite the fit's phase and unit variance (the
        # kernel reads each pixel's before it writes it; neither is read again): no new
        # whole-field arrays, and an axis's periods stay rows of the fit's stacked arrays,
        # which unwrap_temporal then reads without stacking a copy.
        c, v = f.phase, f.var_unit
        kern.period_variance_into(f.amplitude, f.var_unit, f.phase, s2_32, B2e, c_noise,
                                  np.float32((p / _TWO_PI) ** 2), p / _TWO_PI, np.float32(_UNINFORMATIVE), c, v)
        per.append((p, c, v))
    return per


def _decode_axis(*, axis, plan, kind, per, use, flat, uniform, sigma, capture, opts, shape, size, threads=1,
                 scratch=None):
    """Unwrap and fuse one axis. Returns (coordinate (P,), sigma (P,), [(mask, reason code)]
    in the order they apply, info). ``use``: the pixels not flagged before this axis;
    ``threads`` share its pointwise passes; ``scratch``: the pool of unwrap_temporal's
    temporaries (shared by axes that run one after the other)."""
    H, W = shape
    P = H * W
    S = size
    flags = []
    info = {}

    def flag(mask, code):
        flags.append((mask, code))

    x = s = None        # every route below sets both; an axis with neither stays NaN
    uinfo = {}
    if kind in ("gray", "ambiguous") and plan.gray is not None:
        code = _gray_decode(plan.gray, flat, uniform, sigma, threads=threads)
        if per:
            p0, cw, v0 = per[0]
            c0, bad = gray_to_phase(code, cw, v0, p0, opts.z_order, threads=threads)
            flag(bad, ORDER)
            x, s, unc, uinfo = unwrap_temporal(c0, v0, per[1:], (H, W), use=use, z_order=opts.z_order,
                                               tile=opts.tile, fuse=opts.fuse, threads=threads, scratch=scratch)
            flag(weak_bits(code, x, opts.z_order, phase_resolves=True, shape=(H, W), threads=threads), ORDER)
        else:
            x, s = _gray_reference(code)
            unc = weak_bits(code, x, opts.z_order, phase_resolves=False)
        flag(unc, ORDER)
    elif kind == "spatial":
        p0, cw, v0 = per[0]
        ph, label, unreliable = unwrap_spatial(cw * (_TWO_PI / p0), use, (H, W))
        c_rel = ph * (p0 / _TWO_PI)
        ref = _reference_index(capture, opts, axis, W, H)
        predicted = _prior_screen(capture, axis)
        off, sources = region_offsets(c_rel, label, p0, ref=ref, predicted=predicted)
        flag(unreliable | (use & (label == 0)), SPATIAL)
        c0 = c_rel + off
        use = use.copy()
        for mask, _ in flags:
            use &= ~mask
        x, s, unc, uinfo = unwrap_temporal(c0, v0, per[1:], (H, W), use=use, z_order=opts.z_order,
                                           tile=opts.tile, fuse=opts.fuse, threads=threads, scratch=scratch)
        flag(unc, ORDER)
        srcs = sorted(set(sources.values()))
        info.update(offset_source="+".join(srcs) if srcs else "none", regions=len(sources))
    elif per:
        p0, c0w = per[0][:2]
        lo = (S - 1) / 2.0 - p0 / 2.0
        # in place: the coarsest period's wrapped coordinate is not read again
        np.subtract(c0w, p0, out=c0w, where=c0w >= lo + p0)
        del c0w
        # handed over (per is emptied): the periods' arrays are freed as unwrap_temporal is
        # done with them, where the caller keeps no other reference (see run_axis)
        x, s, unc, uinfo = unwrap_temporal(None, None, None, (H, W), use=use, z_order=opts.z_order,
                                           tile=opts.tile, fuse=opts.fuse, threads=threads, scratch=scratch,
                                           handed=per)
        flag(unc, ORDER)
    if x is None:
        x, s = np.full(P, np.nan), np.full(P, np.nan)
    if uinfo:
        info["periods_compared"] = uinfo
    flag(~np.isfinite(x) | ~np.isfinite(s), LOW_MODULATION)
    if kind != "spatial":
        flag(~((x >= -0.5) & (x <= S - 0.5)), OFF_SCREEN)
    return x, s, flags, info


def _fit_field(flat, plans, fit_kwargs, precision):
    """Every period's fit over the whole field, in blocks of pixels (temporaries stay in
    cache); and the sum of all frames (P,) float32, or None where it was not formed.

    In float32 the projections of all periods come from one compiled pass over the frames
    (:func:`defectkit._decode_kernels.project_block`); float64 keeps numpy's products.
    """
    F, P = flat.shape
    phases = [(axis, p, np.asarray(idx), sh) for axis, plan in plans.items() for p, idx, sh in plan.phases]
    fits = {}
    group = np.full(F, -1, dtype=np.int64)
    weights = np.zeros((F, 3), dtype=np.float32)
    shared = False
    for g, (_, _, idx, sh) in enumerate(phases):
        shared |= bool(np.any(group[idx] >= 0))
        group[idx] = g
        weights[idx] = _projector(sh)[0].T
    if precision is not np.float32 or shared or F > 256 or not phases:
        for start in range(0, P, _BLOCK):
            sl = slice(start, min(P, start + _BLOCK))
            for axis, p, idx, sh in phases:
                f = fit_phase(flat[idx, sl], sh, need_rss=False, **fit_kwargs)
                if (axis, p) not in fits:
                    fits[(axis, p)] = _PhaseFit.empty_like(f, P)
                fits[(axis, p)].store(sl, f)
        return fits, None
    from . import _decode_kernels as kern   # numba: compiled (or loaded from its cache) on first use

    finish = {k: v for k, v in fit_kwargs.items() if k != "precision"}
    response = finish.get("response")
    linear = response is None or response.is_linear
    clip_lo, clip_hi = finish.get("clip_lo"), finish.get("clip_hi")
    lo_limit, hi_limit = clip_lo is not None, clip_hi is not None
    frame_sum = np.empty(P, dtype=np.float32)
    nan_rss = np.full(_BLOCK, np.nan)
    consts = []
    for axis, p, idx, sh in phases:
        minv = _projector(sh)[1]
        consts.append((minv, bool(minv[1, 2] == 0.0 and minv[1, 1] == minv[2, 2]), _design(sh)))
    lo_arg = np.nan if clip_lo is None else float(clip_lo)
    hi_arg = np.nan if clip_hi is None else float(clip_hi)
    if linear:
        G = len(phases)
        # One stacked array per axis (its periods' rows), handed to the kernel as tuples of
        # rows: an axis's arrays are freed with it, and unwrap_temporal reads its periods'
        # coordinates as rows of one array.
        rows = []
        for axis in plans:
            dofs_axis = [len(sh) - 3 for a, _, _, sh in phases if a == axis]
            if dofs_axis:
                rows += _PhaseFit.allocate_stacked(P, dofs_axis, stats=False)[1]
        stacked = {k: tuple(getattr(f, k) for f in rows) for k in _PhaseFit._ARRAYS if k not in ("rss", "dof_px")}
        for (axis, p, _, _), f in zip(phases, rows):
            fits[(axis, p)] = f
        minvs = np.stack([c[0] for c in consts])
        equal = np.array([c[1] for c in consts])

    def block(start):
        stop = min(P, start + _BLOCK)
        sl = slice(start, stop)
        if linear:
            # One compiled call: projection, phase and statistics of every period.
            refit = np.empty((G, stop - start), dtype=bool)
            nref = kern.fit_block(flat, start, stop, group, weights, G, lo_arg, hi_arg, minvs, equal,
                                  stacked["phase"], stacked["offset"], stacked["amplitude"], stacked["var_unit"],
                                  stacked["saturated"], frame_sum, refit)
            for g, (axis, p, idx, sh) in enumerate(phases):
                if nref[g]:
                    v = fits[(axis, p)].view(sl)
                    # the refit's residual and degrees of freedom are not kept (see fit_block)
                    n = stop - start
                    refit_clipped(flat[idx, sl], np.flatnonzero(refit[g]), consts[g][2], clip_lo, clip_hi, v.offset,
                                  v.amplitude, v.phase, v.var_unit, np.empty(n), np.empty(n, np.int64), v.saturated)
            return
        # Gauss-Newton on the response model needs the samples anyway
        coef, hi, lo, total = kern.project_block(flat, start, stop, group, weights, len(phases))
        frame_sum[sl] = total
        for g, (axis, p, idx, sh) in enumerate(phases):
            f = fit_from_projection(coef[g], nan_rss[:stop - start], hi[g] if (lo_limit or hi_limit) else None,
                                    lo[g] if lo_limit else None, lambda idx=idx, sl=sl: flat[idx, sl], sh,
                                    **finish)
            if (axis, p) not in fits:
                fits[(axis, p)] = _PhaseFit.empty_like(f, P)
            fits[(axis, p)].store(sl, f)

    starts = range(0, P, _BLOCK)
    # Linear fits write disjoint slices of the preallocated arrays: the threads share them
    # (a response-model fit allocates its arrays from the first block, so it runs alone).
    _map(block, starts, linear and len(starts) > 1)
    return fits, frame_sum


def _local_power(B2u, shape):
    """Fringe power B^2 for the phase variance: the 3 x 3 mean of the noise-corrected B^2.

    One pixel's B^2 is noisy at low modulation and its phase variance with it; the mean over
    its neighbours is the better estimate of the true amplitude, except where the pixel's
    own power is far below it (a scratch, an edge): there its own value is kept.

    One compiled pass with line buffers (:func:`defectkit._decode_kernels.local_power_into`),
    bit for bit scipy's ``uniform_filter`` formulation it replaced (kept in
    ``tests/test_decode_kernel_math.py``): that one made some twenty whole-field passes, at
    1 MP 50-60 ms a period, every period of a capture with dark holes.
    """
    from . import _decode_kernels as kern

    H, W = shape
    out = np.empty(H * W, np.float32)
    kern.local_power_into(np.ascontiguousarray(B2u, dtype=np.float32), H, W, out)
    return out


def _level(fits, black, size, compiled=False):
    """Mean black-corrected fringe offset over all periods, DN: the level noise depends on.

    ``compiled``: accumulate in one compiled pass per period (the whole field), else numpy.
    """
    level = np.zeros(size)
    if compiled:
        from . import _decode_kernels as kern

    for f in fits.values():
        if compiled:
            kern.add_offset_level(level, f.offset, black)
        else:
            level += np.nan_to_num(f.offset - black)
    return level / max(len(fits), 1)


# ----------------------------------------------------------------------------- relative decodes

def _reference_index(capture, opts, axis, W, H):
    """(flat pixel index, screen coordinate on ``axis``) of the reference, or None."""
    ref = opts.reference
    if ref is None:
        r = getattr(capture.meta, "reference", None)
        if r is None:
            return None
        r = r if isinstance(r, dict) else r.model_dump() if hasattr(r, "model_dump") else dict(r)
        ref = (*r["pixel"], *r["screen_xy"])
    u, v, x, y = (float(a) for a in ref)
    iu, iv = int(round(u)), int(round(v))
    if not (0 <= iu < W and 0 <= iv < H):
        return None
    return iv * W + iu, (x if axis == "x" else y)


def _prior_screen(capture, axis):
    """Screen coordinate (P,) that each pixel would see by reflection in the prior plane, or None."""
    pr = capture.meta.prior
    if pr is None:
        return None
    try:
        xy = prior_screen_xy(capture.meta.camera, capture.meta.screen, pr)
    except Exception:       # a degenerate prior predicts nothing; the offset is then 'none'
        return None
    return xy[..., 0 if axis == "x" else 1].reshape(-1)


