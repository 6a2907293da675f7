"""The package version, in one place (read by ``defectkit.__version__``, verdicts and cards)."""

__version__ = "0.1.0"
