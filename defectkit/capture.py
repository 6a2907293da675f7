"""The capture format ``defectkit.capture/1`` (``shared/capture-format.md``) as Python objects.

A :class:`Capture` is one measuring field seen by one camera: the image series ``(F, H, W)``,
the pattern sequence the screen showed, the calibrated camera and screen, the prior and,
for synthetic captures, the ground truth. The JSON side is validated by pydantic models with
``extra="forbid"``; every error names the file and the dotted field.
"""

from __future__ import annotations

import dataclasses
import datetime
from pathlib import PurePosixPath, PureWindowsPath
from typing import Annotated, Any, Literal, Optional, Union

import numpy as np
from pydantic import Field, field_validator, model_validator

from ._errors import CaptureError
from ._validation import StrictModel

__all__ = [
    "FORMAT",
    "Radiometry",
    "Camera",
    "Screen",
    "PlanePrior",
    "PointPrior",
    "Pose",
    "PhasePattern",
    "GrayPattern",
    "UniformPattern",
    "Pattern",
    "Part",
    "Reference",
    "CaptureMeta",
    "Truth",
    "Capture",
]

FORMAT = "defectkit.capture/1"

Finite = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = tuple[Finite, Finite, Finite]
Mat3 = tuple[Vec3, Vec3, Vec3]


class Radiometry(StrictModel):
    """EMVA 1288 terms of the camera, in DN (digital numbers) and electrons."""

    black_dn: Finite = 0.0
    e_per_dn: Optional[Annotated[float, Field(gt=0, allow_inf_nan=False)]] = None
    read_noise_dn: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0
    saturation_dn: Optional[Annotated[float, Field(gt=0, allow_inf_nan=False)]] = None


class Camera(StrictModel):
    """OpenCV pinhole camera: ``size`` is ``[W, H]`` px, ``K`` the intrinsic matrix."""

    size: tuple[Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)]]
    K: Mat3
    dist: Optional[list[Finite]] = None
    radiometry: Optional[Radiometry] = None

    @field_validator("K")
    @classmethod
    def _k_is_intrinsic(cls, K):
        if K[0][0] <= 0 or K[1][1] <= 0:
            raise ValueError("focal lengths K[0][0] and K[1][1] must be positive")
        if abs(K[2][0]) > 0 or abs(K[2][1]) > 0 or abs(K[2][2] - 1.0) > 1e-9:
            raise ValueError("last row must be [0, 0, 1]")
        return K

    @field_validator("dist")
    @classmethod
    def _dist_length(cls, d):
        if d is not None and len(d) not in (4, 5, 8, 12, 14):
            raise ValueError(f"OpenCV distortion has 4, 5, 8, 12 or 14 terms, got {len(d)}")
        return d

    @property
    def width(self) -> int:
        return self.size[0]

    @property
    def height(self) -> int:
        return self.size[1]

    @property
    def K_array(self) -> np.ndarray:
        return np.array(self.K, dtype=np.float64)

    @property
    def dist_array(self) -> np.ndarray:
        return np.zeros(5) if self.dist is None else np.array(self.dist, dtype=np.float64)


class Screen(StrictModel):
    """Planar screen: pixel ``(x, y)`` lies at ``R @ [x*px, y*py, 0] + t`` mm (camera frame)."""

    size_px: tuple[Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)]]
    pitch_mm: tuple[Annotated[float, Field(gt=0, allow_inf_nan=False)],
                    Annotated[float, Field(gt=0, allow_inf_nan=False)]]
    R: Mat3
    t: Vec3
    gamma: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1.0
    response: Optional[list[tuple[Finite, Finite]]] = None
    fill_factor: Optional[Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)]] = None

    @field_validator("R")
    @classmethod
    def _r_is_rotation(cls, R):
        r = np.array(R, dtype=np.float64)
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) <= 0:
            raise ValueError("must be a rotation matrix (orthonormal, det +1)")
        return R

    @field_validator("response")
    @classmethod
    def _response_monotone(cls, table):
        if table is None:
            return None
        if len(table) < 2:
            raise ValueError("needs at least two [value, radiance] rows")
        v = np.array([row[0] for row in table])
        r = np.array([row[1] for row in table])
        if np.any(np.diff(v) <= 0):
            raise ValueError("displayed values must increase strictly")
        if np.any(np.diff(r) < 0) or r[-1] <= r[0]:
            raise ValueError("radiance must be monotone non-decreasing and not constant")
        if v[0] > 0 or v[-1] < 1:
            raise ValueError("must cover displayed values 0 to 1")
        return table

    @property
    def R_array(self) -> np.ndarray:
        return np.array(self.R, dtype=np.float64)

    @property
    def t_array(self) -> np.ndarray:
        return np.array(self.t, dtype=np.float64)


class PlanePrior(StrictModel):
    """``point`` lies on the surface; the plane through it normal to ``normal`` is nominal."""

    type: Literal["plane"]
    point: Vec3
    normal: Vec3
    x_axis: Optional[Vec3] = None

    @model_validator(mode="after")
    def _faces_camera(self):
        n = np.array(self.normal)
        if np.linalg.norm(n) == 0:
            raise ValueError("normal: must not be the zero vector")
        if self.point[2] <= 0:
            raise ValueError("point: lies behind the camera (z <= 0)")
        if np.dot(n, self.point) >= 0:
            raise ValueError("normal: must point toward the camera (normal . point < 0)")
        return self


class PointPrior(StrictModel):
    """One known surface point on the sight ray of ``pixel`` at camera depth ``z_mm``."""

    type: Literal["point"]
    pixel: tuple[Finite, Finite]
    z_mm: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    normal: Vec3
    x_axis: Optional[Vec3] = None

    @field_validator("normal")
    @classmethod
    def _nonzero(cls, n):
        if np.linalg.norm(n) == 0:
            raise ValueError("must not be the zero vector")
        if n[2] >= 0:
            raise ValueError("must point toward the camera (negative z component)")
        return n


class Pose(StrictModel):
    """The camera frame's pose in a common part frame: ``x_world = R @ x_cam + t`` (mm)."""

    R: Mat3
    t: Vec3


class PhasePattern(StrictModel):
    """``v = 0.5 + 0.5 cos(2 pi c / period_px + shift_rad)``, ``c`` the screen column or row."""

    type: Literal["phase"]
    axis: Literal["x", "y"]
    period_px: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    shift_rad: Finite


class GrayPattern(StrictModel):
    """Bit ``bit`` of the Gray code of ``floor(c / stripe_px)``; ``inverted`` shows ``1 - v``."""

    type: Literal["gray"]
    axis: Literal["x", "y"]
    stripe_px: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    bit: Annotated[int, Field(ge=0, le=30)]
    inverted: bool = False


class UniformPattern(StrictModel):
    """``v = level`` everywhere (white and black reference frames)."""

    type: Literal["uniform"]
    level: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]


Pattern = Annotated[Union[PhasePattern, GrayPattern, UniformPattern], Field(discriminator="type")]


class Part(StrictModel):
    """The part seen: its ``id`` (a serial) and ``mask``, an 8-bit grey PNG of the camera's
    size in the capture folder, nonzero where the part is (capture-format.md)."""

    id: Optional[str] = None
    mask: Optional[str] = None

    @field_validator("mask")
    @classmethod
    def _mask_in_folder(cls, name):
        if name is None:
            return None
        posix, win = PurePosixPath(name), PureWindowsPath(name)
        if not name or posix.is_absolute() or win.is_absolute() or ".." in posix.parts or ".." in win.parts:
            raise ValueError(f"{name!r}: must name a file in the capture folder (a relative path, no '..')")
        if posix.suffix.lower() != ".png":
            raise ValueError(f"{name!r}: must be a PNG file (8-bit grey)")
        return name


class Reference(StrictModel):
    """A camera ``pixel`` [u, v] known to see the screen point ``screen_xy`` [x, y] (screen px)."""

    pixel: tuple[Finite, Finite]
    screen_xy: tuple[Finite, Finite]


def _iso8601(text: str) -> str:
    try:
        datetime.datetime.fromisoformat(text)
    except ValueError:
        raise ValueError(f"{text!r} is not an ISO 8601 date and time (e.g. 2026-12-15T10:00:00+01:00)") from None
    return text


class CaptureMeta(StrictModel):
    """The content of ``capture.json``.

    ``part``, ``captured_at`` (ISO 8601, kept as written), ``station``, ``user`` (any JSON
    object) and ``description`` are traceability: carried unchanged into every verdict's
    provenance. ``reference`` makes a relative decode absolute.
    """

    format: Literal["defectkit.capture/1"]
    frames: Union[str, list[str]] = "frames.tif"
    bit_depth: Literal[8, 10, 12, 14, 16] = 8
    camera: Camera
    screen: Screen
    prior: Optional[Annotated[Union[PlanePrior, PointPrior], Field(discriminator="type")]] = None
    sequence: list[Pattern]
    pose: Optional[Pose] = None
    part: Optional[Part] = None
    captured_at: Optional[str] = None
    station: Optional[str] = None
    user: Optional[dict[str, Any]] = None
    reference: Optional[Reference] = None
    description: Optional[str] = None

    @field_validator("captured_at")
    @classmethod
    def _captured_at_iso(cls, text):
        return None if text is None else _iso8601(text)

    @field_validator("sequence")
    @classmethod
    def _not_empty(cls, seq):
        if not seq:
            raise ValueError("must list at least one frame")
        return seq

    @model_validator(mode="after")
    def _frames_match_sequence(self):
        if isinstance(self.frames, list) and len(self.frames) != len(self.sequence):
            raise ValueError(
                f"frames: lists {len(self.frames)} files but sequence has {len(self.sequence)} entries")
        if self.camera.radiometry and self.camera.radiometry.saturation_dn:
            if self.camera.radiometry.saturation_dn > 2 ** self.bit_depth - 1:
                raise ValueError("camera.radiometry.saturation_dn: above the bit depth's full scale")
        if self.reference is not None:
            (u, v), (x, y) = self.reference.pixel, self.reference.screen_xy
            W, H = self.camera.size
            if not (-0.5 <= u <= W - 0.5 and -0.5 <= v <= H - 0.5):
                raise ValueError(f"reference.pixel: ({u:g}, {v:g}) lies outside the {W} x {H} image (camera.size)")
            SW, SH = self.screen.size_px
            if not (-0.5 <= x <= SW - 0.5 and -0.5 <= y <= SH - 0.5):
                raise ValueError(f"reference.screen_xy: ({x:g}, {y:g}) lies outside the {SW} x {SH} px screen "
                                 "(screen.size_px)")
        return self


@dataclasses.dataclass(frozen=True)
class Truth:
    """Ground truth of a synthetic capture (``truth.npz`` and ``truth.json``).

    Attributes
    ----------
    screen_xy : (H, W, 2) float64 array
        Exact screen pixel coordinate seen, NaN where the ray misses.
    normal : (H, W, 3) float64 array
        Unit surface normal in the camera frame, toward the camera.
    position : (H, W, 3) float64 array
        Surface point hit, mm (camera frame).
    defect_mask : (H, W) uint8 array
        0 on good surface, else the 1-based index of the defect in ``defects``.
    defects : list of dict
        The defect list of ``truth.json`` (part frame, mm and µm).
    """

    screen_xy: np.ndarray
    normal: np.ndarray
    position: np.ndarray
    defect_mask: np.ndarray
    defects: tuple = ()


@dataclasses.dataclass(frozen=True, eq=False)
class Capture:
    """One measuring field: frames, what the screen showed, and the calibration.

    Build one from files with :func:`defectkit.read_capture`, or directly from in-memory
    arrays at a station (``Capture(frames=stack, meta=CaptureMeta(...))``).

    Attributes
    ----------
    frames : (F, H, W) uint8 or uint16 array
        One image per entry of ``meta.sequence``, in order.
    meta : CaptureMeta
        The validated content of ``capture.json``.
    truth : Truth or None
        Ground truth, for synthetic captures.
    path : str or None
        The folder it was read from, for messages and provenance.
    part_mask : (H, W) bool array or None
        The part's pixels (``part.mask`` of capture.json, read by
        :func:`defectkit.read_capture`); ``write_capture`` writes it back as a PNG.
    """

    frames: np.ndarray
    meta: CaptureMeta
    truth: Optional[Truth] = None
    path: Optional[str] = None
    part_mask: Optional[np.ndarray] = None

    def __post_init__(self):
        src = self.path or "capture"
        f = self.frames
        if not isinstance(f, np.ndarray) or f.ndim != 3:
            raise CaptureError(src, "frames", f"expected an (F, H, W) array, got {getattr(f, 'shape', type(f))}")
        if f.dtype not in (np.uint8, np.uint16):
            raise CaptureError(src, "frames", f"dtype must be uint8 or uint16, got {f.dtype}")
        if f.shape[0] != len(self.meta.sequence):
            raise CaptureError(src, "sequence",
                               f"has {len(self.meta.sequence)} entries but there are {f.shape[0]} frames")
        w, h = self.meta.camera.size
        if f.shape[1:] != (h, w):
            raise CaptureError(src, "camera.size",
                               f"is [{w}, {h}] but the frames are {f.shape[2]} x {f.shape[1]} (W x H)")
        if self.meta.bit_depth == 8 and f.dtype != np.uint8:
            # 8-bit data stored in uint16 is allowed only if it fits.
            if int(f.max(initial=0)) > 255:
                raise CaptureError(src, "bit_depth", "is 8 but frames hold values above 255")
        if self.meta.bit_depth > 8 and f.dtype == np.uint8:
            raise CaptureError(src, "bit_depth", f"is {self.meta.bit_depth} but the frames are uint8")
        if self.meta.bit_depth not in (8, 16):
            top = 2 ** self.meta.bit_depth - 1
            if int(f.max(initial=0)) > top:
                raise CaptureError(src, "bit_depth",
                                   f"is {self.meta.bit_depth} but frames hold values above {top}")
        if self.part_mask is not None:
            m = np.asarray(self.part_mask)
            if m.shape != (h, w):
                size = f"{m.shape[1]} x {m.shape[0]}" if m.ndim == 2 else f"shape {m.shape}"
                raise CaptureError(src, "part.mask", f"a {size} mask for a {w} x {h} camera (camera.size)")
            m = np.ascontiguousarray(m != 0)
            if not m.any():
                raise CaptureError(src, "part.mask", "marks no pixel (all zero)")
            m.flags.writeable = False
            object.__setattr__(self, "part_mask", m)

    # Convenience views; the JSON blocks stay the single source of truth.
    @property
    def sequence(self):
        return self.meta.sequence

    @property
    def camera(self) -> Camera:
        return self.meta.camera

    @property
    def screen(self) -> Screen:
        return self.meta.screen

    @property
    def prior(self):
        return self.meta.prior

    @property
    def full_scale(self) -> float:
        """Largest value the sensor can deliver, DN."""
        return float(2 ** self.meta.bit_depth - 1)

    @property
    def saturation_dn(self) -> float:
        """Level at and above which a sample is clipped, DN."""
        rad = self.meta.camera.radiometry
        if rad is not None and rad.saturation_dn is not None:
            return float(rad.saturation_dn)
        return self.full_scale

    @property
    def shape(self) -> tuple[int, int]:
        return self.frames.shape[1], self.frames.shape[2]
