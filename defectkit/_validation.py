"""Shared input validation: one place that fixes dtype, layout and masks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pydantic
from pydantic import BaseModel, ConfigDict

from ._errors import InputError

__all__ = ["as_float_image", "combine_mask", "field_and_mask", "check_same_shape", "default_rng",
           "StrictModel", "field_path", "read_document", "load_document"]


def as_float_image(image, *, name: str = "image", ndim: int = 2, dtype=np.float64) -> np.ndarray:
    """Return ``image`` as a C-contiguous float array of ``ndim`` dimensions.

    Copies only when the dtype or layout must change.
    """
    arr = np.asarray(image)
    if arr.ndim != ndim:
        raise InputError(name, "shape", f"expected a {ndim}-D array, got shape {arr.shape}")
    if arr.size == 0:
        raise InputError(name, "shape", "empty array")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
            or arr.dtype == bool):
        raise InputError(name, "dtype", f"expected numbers, got {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=dtype)


def combine_mask(data: np.ndarray, mask=None, *, name: str = "mask", data_name: str = "image") -> np.ndarray:
    """Combine a user mask (True = use) with the finite values of ``data``.

    ``data`` may carry trailing component axes (``(H, W, C)``); a pixel is usable only when
    every component is finite. A new array: the user's mask is never modified.
    """
    finite = np.isfinite(data)
    while finite.ndim > 2:
        finite = finite.all(axis=-1)
    if mask is None:
        return finite
    m = np.asarray(mask)
    if m.shape != finite.shape:
        raise InputError(name, "shape", f"shape {m.shape} differs from {data_name}'s {finite.shape}")
    return finite & m.astype(bool)


def field_and_mask(image, mask=None, *, name: str = "image"):
    """A 2-D float64 field (``as_float_image``) and its usable mask (``combine_mask``)."""
    arr = as_float_image(image, name=name)
    return arr, combine_mask(arr, mask, data_name=name)


def check_same_shape(*arrays_and_names) -> None:
    """Raise unless all arrays share one shape; pass ``(array, name)`` pairs."""
    shapes = [(np.shape(a), n) for a, n in arrays_and_names]
    first, first_name = shapes[0]
    for s, n in shapes[1:]:
        if s != first:
            raise InputError(n, "shape", f"shape {s} differs from {first_name}'s {first}")


def default_rng(rng=None) -> np.random.Generator:
    """``None | int | Generator`` to a Generator, as scikit-image does."""
    return np.random.default_rng(rng)


class StrictModel(BaseModel):
    """The base of every file, spec and card model: an unknown field is an error, and an
    instance is frozen (hashable, never edited after validation). Subclasses that add
    options (``populate_by_name`` for aliases) set only those; pydantic merges configs."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def field_path(loc, *, skip=()) -> str:
    """A pydantic error location as the dotted field a user reads: ``zones[0].polygon_mm``."""
    parts = []
    for item in loc:
        if item in skip:
            continue
        if isinstance(item, int):
            parts.append(f"[{item}]")
        else:
            parts.append(("." if parts else "") + str(item))
    return "".join(parts)


def read_document(path, *, source: str | None = None, text: str | None = None):
    """Parse a JSON (or, by suffix, YAML) file into Python objects; errors name the file."""
    src = source or str(path)
    if text is None:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise InputError(src, "", "no such file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(src, "", f"cannot be read ({exc})") from None
    try:
        if src.endswith((".yaml", ".yml")):
            import yaml     # optional: YAML documents only


            return yaml.safe_load(text)
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(src, "", f"invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except Exception as exc:
        raise InputError(src, "", f"cannot be parsed ({type(exc).__name__}: {exc})") from None


def load_document(path, model, *, source: str | None = None, text: str | None = None, skip=()):
    """Read a JSON (or, by suffix, YAML) file and validate it with a pydantic ``model``.

    Every failure becomes one :class:`InputError` naming the file and the field.
    """
    src = source or str(path)
    doc = read_document(path, source=src, text=text)
    try:
        return model.model_validate(doc)
    except pydantic.ValidationError as exc:
        e = exc.errors()[0]
        raise InputError(src, field_path(e["loc"], skip=skip), e["msg"].removeprefix("Value error, ")) from None
