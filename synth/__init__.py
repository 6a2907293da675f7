"""Synthesis of labelled deflectometry captures (``defectkit.synth``).

Scenes (:class:`Scene`, JSON/YAML) describe station, part, defects, textures, material and
sensor; :func:`render` picks the cheapest faithful renderer (exact mirror tracing, or
Mitsuba 3 for roughness, paint and defocus) and returns a capture with ground truth;
:func:`generate` writes datasets. Mitsuba is imported only by the Mitsuba renderer; names
load on first use (``__init__.pyi``).
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach_stub(__name__, __file__)
