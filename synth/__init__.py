"""Synthesis of labelled deflectometry captures (``defectkit.synth``).

Scenes (:class:`Scene`, JSON/YAML) describe station, part, defects, textures, material and
sensor; :func:`render` picks the cheapest faithful renderer (exact mirror tracing, or
Mitsuba 3 for roughness, paint and defocus) and returns a capture with ground truth;
:func:`generate` writes datasets. Mitsuba is imported only by the Mitsuba renderer.
"""

from .dataset import Distribution, default_distribution, generate, load_distribution, sample_scene
from .render import RENDERERS, Rendered, choose_renderer, render
from .scene import Scene, load_scene

__all__ = ["Distribution", "RENDERERS", "Rendered", "Scene", "choose_renderer", "default_distribution", "generate",
           "load_distribution", "load_scene", "render", "sample_scene"]
