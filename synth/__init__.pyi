from .dataset import Distribution, default_distribution, generate, load_distribution, sample_scene
from .rendering import RENDERERS, Rendered, choose_renderer, render
from .scene import Scene, load_scene
