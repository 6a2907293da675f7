from . import (calibrate, capture, classifiers, decoding, features, geometry, inspection, io, measure, models,
               patterns, plan, reconstruct, sensor, synth, zones)
from ._errors import CaptureError, DefectkitError, InputError
from ._version import __version__
from .capture import Capture, CaptureMeta, Truth
from .decoding import REASONS, Decoded, decode
from .inspection import Verdict, inspect
from .io import read_capture, write_capture
