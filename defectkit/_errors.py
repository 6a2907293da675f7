"""Errors that reach a user as one line naming the file and the field."""

from __future__ import annotations

__all__ = ["DefectkitError", "CaptureError", "InputError", "CannotJudge", "CATEGORIES"]

#: Why a part could not be judged, as the verdict's ``category`` names it.
CATEGORIES = ("input", "health", "decode", "geometry", "model", "coverage", "timeout", "memory", "internal")


class DefectkitError(Exception):
    """Base class of the errors defectkit raises for bad input.

    The command line prints ``str(error)`` on one line and exits with status 2.
    """


class InputError(DefectkitError, ValueError):
    """Bad input to a library function or file, naming where it came from.

    Parameters
    ----------
    source : str
        The file (or argument) the bad value came from.
    field : str
        The field inside it, dotted (``camera.K``), or ``""`` for the whole file.
    message : str
        What is wrong, in a few words.
    """

    def __init__(self, source: str, field: str, message: str):
        self.source = str(source)
        self.field = field
        self.message = " ".join(str(message).split())  # one line, whatever the cause said
        super().__init__(self._line())

    def _line(self) -> str:
        where = f"{self.source}: {self.field}" if self.field else self.source
        return f"{where}: {self.message}"


class CaptureError(InputError):
    """A capture folder (``capture-format.md``) that cannot be read as given."""


class CannotJudge(DefectkitError):
    """A capture that reached inspection but cannot be judged: the verdict is ``error``.

    Parameters
    ----------
    category : str
        One of :data:`CATEGORIES`: ``health`` (exposure, focus, motion), ``decode``
        (too little decoded), ``geometry`` (normals inconsistent with the stated setup),
        ``model`` (outside the model's range), ``coverage`` (too little of a zone judged).
    message : str
        The one-line cause, naming the likely field where there is one.
    """

    def __init__(self, category: str, message: str):
        if category not in CATEGORIES:
            raise ValueError(f"unknown category {category!r}")
        self.category = category
        super().__init__(" ".join(str(message).split()))
