from . import training
from .homogeneity import EuclideanDistance, OneClassHomogeneity, RBFDistance, TrimmedDistance
from .model import ModelCard, OnnxModel, default_model_dir, load
