"""Shipped models (``defectkit.models``): ONNX files with their JSON model cards."""

from pathlib import Path

MODELS_DIR = Path(__file__).resolve().parent

__all__ = ["MODELS_DIR"]
