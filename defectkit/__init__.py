"""defectkit: deflectometric inspection of specular and partially specular surfaces.

The chain: :func:`read_capture` -> :func:`decode` (screen coordinates per camera pixel) ->
``defectkit.geometry`` (normals) -> ``defectkit.features`` -> ``defectkit.classifiers`` ->
verdict. ``defectkit.reconstruct`` integrates normals into heights.

Importing defectkit loads neither Mitsuba nor matplotlib nor training code.
"""

from ._errors import CaptureError, DefectkitError, InputError
from .capture import Capture, CaptureMeta, Truth
from .decoding import REASONS, Decoded, decode
from .inspection import Verdict, inspect
from .io import read_capture, write_capture

__version__ = "0.1.0"

__all__ = [
    "Capture",
    "CaptureError",
    "CaptureMeta",
    "Decoded",
    "DefectkitError",
    "InputError",
    "REASONS",
    "Truth",
    "Verdict",
    "__version__",
    "decode",
    "inspect",
    "read_capture",
    "write_capture",
]
