"""Plan a deflectometric sensor before building it (seed §3).

From a station description this gives, as numbers: the slope noise (the phase-noise
floor carried to the surface), the range of measurable inclinations and the measuring
field (both shrinking as 1/d while the angular resolution grows with d), the fringe
modulation left after defocus and the pixel footprint for each period (low-frequency
sinusoids survive blur), the smallest detectable dent given the measurement noise *and*
the good surface's own texture, and the screen's coverage of the camera's field.

Geometry (flat part, camera and screen on the reflected axis, as ``defectkit.synth``
builds stations): a tilt delta turns the reflected ray by 2 delta, so a screen displacement
``dl`` at distance ``d`` is a slope change ``dl / (2 d)``; with phase noise
``sigma_phi = sqrt(2/N) sigma_I / B`` on a period of ``p`` mm the slope noise is
``sigma_slope = p sigma_phi / (4 pi d)`` (periods fused by inverse variance).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Annotated, Literal, Optional

import numpy as np
from pydantic import Field
from scipy.special import j1
from scipy.stats import norm

from ._validation import StrictModel, load_document

__all__ = ["Station", "Plan", "plan", "load_station", "sweep_distance"]

Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class PlanCamera(StrictModel):
    width_px: Annotated[int, Field(ge=1)] = 1024
    height_px: Annotated[int, Field(ge=1)] = 1024
    pixel_um: Pos = 5.0
    focal_mm: Pos = 50.0
    aperture_diameter_mm: Annotated[float, Field(ge=0)] = 0.0   # 0: a pinhole
    focus: Literal["part", "screen"] = "part"


class PlanScreen(StrictModel):
    size_px: tuple[Annotated[int, Field(ge=2)], Annotated[int, Field(ge=2)]] = (1920, 1080)
    pitch_mm: Pos = 0.25
    distance_mm: Pos = 500.0                                    # part to screen, along the reflected ray


class PlanSensor(StrictModel):
    """EMVA 1288 terms, as ``defectkit.synth`` and capture radiometry state them."""

    full_well_dn: Pos = 200.0                                   # DN that full screen brightness gives
    e_per_dn: Optional[Pos] = 40.0
    read_noise_dn: Annotated[float, Field(ge=0)] = 0.5
    albedo: Annotated[float, Field(gt=0, le=1)] = 1.0


class PlanPattern(StrictModel):
    periods_px: tuple[Pos, ...] = (2048.0, 256.0, 32.0)
    steps: Annotated[int, Field(ge=3)] = 4


class PlanTexture(StrictModel):
    """The good surface's own slope texture in the band of the defects (orange peel)."""

    slope_rms_urad: Annotated[float, Field(ge=0)] = 0.0


class PlanDefect(StrictModel):
    sigma_mm: Pos = 1.0                                         # Gaussian sigma of the dent
    false_alarm_rate: Annotated[float, Field(gt=0, lt=1)] = 0.01  # per measuring field


class Station(StrictModel):
    format: Literal["defectkit.station-plan/1"] = "defectkit.station-plan/1"
    camera: PlanCamera = PlanCamera()
    screen: PlanScreen = PlanScreen()
    part_distance_mm: Pos = 500.0                               # camera centre to part
    sensor: PlanSensor = PlanSensor()
    pattern: PlanPattern = PlanPattern()
    texture: PlanTexture = PlanTexture()
    defect: PlanDefect = PlanDefect()


@dataclasses.dataclass(frozen=True)
class Plan:
    """Predicted performance of a station; units in the field names."""

    footprint_mm: float
    camera_field_mm: tuple
    measuring_field_mm: tuple
    coverage: float
    inclination_range_mrad: float
    sigma_intensity_dn: float
    fringe_amplitude_dn: float
    per_period: list            # [{period_px, period_mm, modulation, sigma_phase_rad, sigma_slope_urad}]
    sigma_slope_urad: float     # fused over periods
    smallest_dent_um: float
    detection_sigma: float

    def table(self) -> str:
        rows = [f"pixel footprint on the part    {self.footprint_mm * 1e3:.1f} µm",
                f"camera field on the part       {self.camera_field_mm[0]:.1f} x {self.camera_field_mm[1]:.1f} mm",
                f"measuring field (screen seen)  {self.measuring_field_mm[0]:.1f} x {self.measuring_field_mm[1]:.1f} mm"
                f"  (coverage {100 * self.coverage:.0f} % of the camera field)",
                f"inclination range              ±{self.inclination_range_mrad:.1f} mrad",
                f"intensity noise / amplitude    {self.sigma_intensity_dn:.2f} DN / {self.fringe_amplitude_dn:.1f} DN"]
        for p in self.per_period:
            rows.append(f"  period {p['period_px']:>7g} px ({p['period_mm']:.2f} mm): modulation {p['modulation']:.3f}, "
                        f"phase noise {p['sigma_phase_rad'] * 1e3:.2f} mrad, slope noise {p['sigma_slope_urad']:.2f} µrad")
        rows += [f"slope noise (periods fused)    {self.sigma_slope_urad:.2f} µrad",
                 f"smallest detectable dent       {self.smallest_dent_um:.3f} µm deep (sigma given), "
                 f"{self.detection_sigma:.1f} sigma for the false-alarm rate"]
        return "\n".join(rows)


def _disk_mtf(x):
    """MTF of a uniform disk blur at normalised frequency ``x = pi b / p``: 2 J1(x) / x."""
    x = np.asarray(x, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(np.abs(x) < 1e-9, 1.0, 2.0 * j1(x) / x)


def plan(station: Station) -> Plan:
    """Predict slope noise, range, field, modulation and detectability of ``station``."""
    c, s, z = station.camera, station.screen, station.part_distance_mm
    d = s.distance_mm
    fp = c.pixel_um * 1e-3 * z / c.focal_mm                       # mm per pixel on the part
    cam_field = (c.width_px * fp, c.height_px * fp)
    # The screen's mirror image lies z + d from the camera: the part region that shows it
    # is the screen scaled by z / (z + d) (MF ~ 1/d, seed §3).
    scr_mm = (s.size_px[0] * s.pitch_mm, s.size_px[1] * s.pitch_mm)
    seen = tuple(x * z / (z + d) for x in scr_mm)
    mf = (min(cam_field[0], seen[0]), min(cam_field[1], seen[1]))
    coverage = mf[0] * mf[1] / (cam_field[0] * cam_field[1])
    incl_range = min(scr_mm) / (4.0 * d)                          # ± rad: a tilt turns the ray twice
    sn = station.sensor
    A = 0.5 * sn.full_well_dn * sn.albedo                         # mean of 0.5 + 0.5 cos
    var = sn.read_noise_dn ** 2 + 1.0 / 12.0 + (A / sn.e_per_dn if sn.e_per_dn else 0.0)
    sig_i = math.sqrt(var)
    # Defocus: the pixel's cone, focused on the part, spreads over b on the (virtual) screen;
    # focused on the screen it is sharp there. The pixel footprint projected on the screen
    # adds a box blur.
    D = c.aperture_diameter_mm
    zs = z + d
    b = D * d / z if c.focus == "part" else 0.0
    fp_screen = c.pixel_um * 1e-3 * zs / c.focal_mm
    per, inv = [], 0.0
    N = station.pattern.steps
    for p_px in station.pattern.periods_px:
        p = p_px * s.pitch_mm
        mtf = float(_disk_mtf(np.pi * b / p) * np.sinc(fp_screen / p))
        B = A * abs(mtf)
        sphi = math.sqrt(2.0 / N) * sig_i / B if B > 0 else math.inf
        sslope = p * sphi / (4 * math.pi * d)
        per.append({"period_px": p_px, "period_mm": p, "modulation": mtf, "sigma_phase_rad": sphi,
                    "sigma_slope_urad": sslope * 1e6})
        inv += 1.0 / sslope ** 2 if np.isfinite(sslope) and sslope > 0 else 0.0
    sig_slope = 1.0 / math.sqrt(inv) if inv > 0 else math.inf
    # Detection: a Gaussian dent of depth h and sigma s has peak slope h e^-1/2 / s; smoothed
    # over its own scale the slope noise falls by the number of pixels averaged, the
    # texture does not. Threshold from the false-alarm rate over the defect-sized cells.
    sig_def = station.defect.sigma_mm
    n_avg = max(1.0, math.pi * (sig_def / fp) ** 2)
    cells = max(1.0, mf[0] * mf[1] / (math.pi * sig_def ** 2))
    k = float(norm.isf(station.defect.false_alarm_rate / (2 * cells)))
    tex = station.texture.slope_rms_urad * 1e-6
    sig_tot = math.sqrt(sig_slope ** 2 / n_avg + tex ** 2)
    h_min = k * sig_tot * sig_def * math.exp(0.5)                 # mm
    return Plan(footprint_mm=fp, camera_field_mm=cam_field, measuring_field_mm=mf, coverage=coverage,
                inclination_range_mrad=incl_range * 1e3, sigma_intensity_dn=sig_i, fringe_amplitude_dn=A,
                per_period=per, sigma_slope_urad=sig_slope * 1e6, smallest_dent_um=h_min * 1e3,
                detection_sigma=k)


def sweep_distance(station: Station, factors=None) -> list[dict]:
    """Slope noise, inclination range and measuring field over screen distances d."""
    factors = np.geomspace(0.25, 4.0, 9) if factors is None else factors
    out = []
    for f in factors:
        st = station.model_copy(update={"screen": station.screen.model_copy(
            update={"distance_mm": station.screen.distance_mm * float(f)})})
        p = plan(st)
        out.append({"distance_mm": st.screen.distance_mm, "sigma_slope_urad": p.sigma_slope_urad,
                    "range_mrad": p.inclination_range_mrad, "field_mm": p.measuring_field_mm[0]})
    return out


def load_station(path) -> Station:
    """Read a station plan file; errors name the file and the field."""
    return load_document(path, Station)


def plot_sweep(rows, path) -> Path:
    # Optional here: planning numbers need no matplotlib (the slim inline install has none).
    # Its own Figure and Agg canvas, not pyplot: the caller's backend stays as it was.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    d = [r["distance_mm"] for r in rows]
    fig = Figure(figsize=(5.5, 3.8))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.loglog(d, [r["sigma_slope_urad"] for r in rows], "o-", label="slope noise (µrad)")
    ax.loglog(d, [r["range_mrad"] for r in rows], "s-", label="inclination range (± mrad)")
    ax.loglog(d, [r["field_mm"] for r in rows], "^-", label="measuring field width (mm)")
    ax.set_xlabel("screen distance d (mm)")
    ax.set_title("resolution against range over d (seed §3)")
    ax.legend(fontsize=8)
    ax.grid(True, which="both", lw=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return Path(path)
