"""defectkit: deflectometric inspection of specular and partially specular surfaces.

The chain: :func:`read_capture` -> :func:`decode` (screen coordinates per camera pixel) ->
``defectkit.geometry`` (normals) -> ``defectkit.features`` -> ``defectkit.classifiers`` ->
``defectkit.measure`` -> ``defectkit.zones`` -> verdict (:func:`inspect`).
``defectkit.reconstruct`` integrates normals into heights.

Subpackages and names load on first use (``__init__.pyi`` declares them, read by
scikit-image's ``lazy_loader``): importing defectkit loads neither Mitsuba nor matplotlib
nor training code, and a station pays only for the stages it runs.
"""

import lazy_loader as _lazy

from ._version import __version__

__getattr__, __dir__, __all__ = _lazy.attach_stub(__name__, __file__)
