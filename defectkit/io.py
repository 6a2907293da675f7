"""Reading and writing capture folders (``shared/capture-format.md``) exactly.

``read_capture(path)`` accepts the folder (or its ``capture.json``); frames come from a
multi-page TIFF or a list of PNG/TIFF files, 8 to 16 bit. ``write_capture`` writes the
same layout and refuses to overwrite an existing capture unless told to.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pydantic
import tifffile

from ._errors import CaptureError, InputError
from ._validation import field_path, read_document
from .capture import FORMAT, Capture, CaptureMeta, Part, Truth

__all__ = ["read_capture", "write_capture", "read_capture_meta"]

_TRUTH_KEYS = ("screen_xy", "normal", "position", "defect_mask")


def _capture_paths(path) -> tuple[Path, Path]:
    p = Path(path)
    if p.is_dir():
        return p, p / "capture.json"
    if p.name.endswith(".json"):
        return p.parent, p
    return p, p / "capture.json"


_UNION_TAGS = ("phase", "gray", "uniform", "plane", "point")   # say nothing a user can act on


def read_capture_meta(json_path, *, text: str | None = None) -> CaptureMeta:
    """Parse and validate ``capture.json``, raising :class:`CaptureError` naming the field."""
    src = str(json_path)
    try:
        raw = read_document(json_path, source=src, text=text)
    except InputError as exc:
        raise CaptureError(exc.source, exc.field, exc.message) from None
    if not isinstance(raw, dict):
        raise CaptureError(src, "", "must hold a JSON object")
    if "format" not in raw:
        raise CaptureError(src, "format", f"missing; expected {FORMAT!r}")
    try:
        return CaptureMeta.model_validate(raw)
    except pydantic.ValidationError as exc:
        err = exc.errors()[0]
        field = field_path(err["loc"], skip=_UNION_TAGS)
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "union_tag_invalid" and isinstance(err.get("input"), dict):
            msg = f"unknown type {err['input'].get('type')!r}"
        if ":" in msg.split(" ")[0] and not field:
            field, msg = msg.split(":", 1)
            msg = msg.strip()
        more = len(exc.errors()) - 1
        if more:
            msg += f" (and {more} more error{'s' if more > 1 else ''})"
        raise CaptureError(src, field or "", msg) from None


def _read_image_file(path: Path, field: str) -> np.ndarray:
    if not path.is_file():
        raise CaptureError(str(path), "", f"missing (named by capture.json {field})")
    suffix = path.suffix.lower()
    try:
        if suffix in (".tif", ".tiff"):
            arr = tifffile.imread(path)
        elif suffix == ".png":
            arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if arr is None:
                raise ValueError("not a readable PNG")
        else:
            raise CaptureError(str(path), "", f"unsupported image type {suffix!r} (PNG or TIFF)")
    except CaptureError:
        raise
    except Exception as exc:  # tifffile and OpenCV raise many types for a truncated file
        raise CaptureError(str(path), "", f"cannot be read as an image ({type(exc).__name__}: {exc})") from None
    return np.asarray(arr)


def _read_frames(folder: Path, meta: CaptureMeta) -> np.ndarray:
    if isinstance(meta.frames, str):
        path = folder / meta.frames
        arr = _read_image_file(path, "frames")
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3:
            raise CaptureError(str(path), "", f"expected grey pages H x W, got array of shape {arr.shape}")
        src = str(path)
    else:
        pages = []
        for i, name in enumerate(meta.frames):
            page = _read_image_file(folder / name, f"frames[{i}]")
            if page.ndim != 2:
                raise CaptureError(str(folder / name), "", f"expected one grey page, got shape {page.shape}")
            if pages and page.shape != pages[0].shape:
                raise CaptureError(str(folder / name), "", f"size {page.shape} differs from the first frame's {pages[0].shape}")
            pages.append(page)
        arr = np.stack(pages)
        src = str(folder / "capture.json")
    if arr.dtype not in (np.uint8, np.uint16):
        raise CaptureError(src, "frames", f"pixel type must be uint8 or uint16, got {arr.dtype}")
    return arr


def _read_truth(folder: Path, shape: tuple[int, int]) -> Truth | None:
    npz = folder / "truth.npz"
    if not npz.exists():
        return None
    try:
        with np.load(npz, allow_pickle=False) as data:
            arrays = {k: np.array(data[k]) for k in _TRUTH_KEYS if k in data.files}
    except Exception as exc:
        raise CaptureError(str(npz), "", f"cannot be read ({type(exc).__name__}: {exc})") from None
    h, w = shape
    want = {"screen_xy": (h, w, 2), "normal": (h, w, 3), "position": (h, w, 3), "defect_mask": (h, w)}
    for key, shp in want.items():
        if key not in arrays:
            raise CaptureError(str(npz), key, "missing")
        if arrays[key].shape != shp:
            raise CaptureError(str(npz), key, f"shape {arrays[key].shape}, expected {shp}")
    defects = ()
    tj = folder / "truth.json"
    if tj.exists():
        try:
            doc = json.loads(tj.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise CaptureError(str(tj), "", f"invalid JSON at line {exc.lineno}: {exc.msg}") from None
        if not isinstance(doc, dict) or not isinstance(doc.get("defects", []), list):
            raise CaptureError(str(tj), "defects", "must be a list")
        defects = tuple(doc.get("defects", []))
    return Truth(
        screen_xy=arrays["screen_xy"].astype(np.float64, copy=False),
        normal=arrays["normal"].astype(np.float64, copy=False),
        position=arrays["position"].astype(np.float64, copy=False),
        defect_mask=arrays["defect_mask"].astype(np.uint8, copy=False),
        defects=defects,
    )


def _read_part_mask(folder: Path, json_path: Path, meta: CaptureMeta) -> np.ndarray | None:
    """``part.mask`` of capture.json: an 8-bit grey PNG of the camera's size, nonzero on the part."""
    if meta.part is None or meta.part.mask is None:
        return None
    src, name = str(json_path), meta.part.mask
    path = folder / name
    if not path.is_file():
        raise CaptureError(src, "part.mask", f"{name}: no such file in the capture folder")
    arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise CaptureError(src, "part.mask", f"{name}: cannot be read as a PNG")
    if arr.ndim != 2:
        raise CaptureError(src, "part.mask", f"{name}: must be an 8-bit grey PNG, got {arr.shape[2]} channels")
    if arr.dtype != np.uint8:
        raise CaptureError(src, "part.mask", f"{name}: must be an 8-bit grey PNG, got {arr.dtype.itemsize * 8}-bit")
    W, H = meta.camera.size
    if arr.shape != (H, W):
        raise CaptureError(src, "part.mask", f"{name}: is {arr.shape[1]} x {arr.shape[0]} px but the camera is "
                                             f"{W} x {H} (camera.size)")
    if not arr.any():
        raise CaptureError(src, "part.mask", f"{name}: marks no pixel (all zero)")
    return arr != 0


def read_capture(path) -> Capture:
    """Read a capture folder.

    Parameters
    ----------
    path : str or path-like
        The capture folder, or its ``capture.json``.

    Returns
    -------
    Capture
        Frames ``(F, H, W)`` as stored (uint8 or uint16), the validated metadata, and the
        ground truth when ``truth.npz`` is present, and the part mask ``(H, W)`` bool
        when capture.json names one (``part.mask``).

    Raises
    ------
    CaptureError
        With the file and field: a missing or truncated file, invalid JSON, a frame count
        that differs from the sequence, a frame size that differs from ``camera.size``, a
        part mask that is missing, of another size or not 8-bit grey.
    """
    folder, json_path = _capture_paths(path)
    if not folder.exists():
        raise CaptureError(str(folder), "", "no such capture folder")
    meta = read_capture_meta(json_path)
    frames = _read_frames(folder, meta)
    mask = _read_part_mask(folder, json_path, meta)
    # Capture.__post_init__ checks count, size and bit depth; name capture.json there.
    capture = Capture(frames=frames, meta=meta, truth=None, path=str(json_path), part_mask=mask)
    truth = _read_truth(folder, capture.shape)
    if truth is not None:
        capture = dataclasses.replace(capture, truth=truth)
    return capture


def write_capture(path, capture: Capture, *, overwrite: bool = False) -> Path:
    """Write ``capture`` as a capture folder (``capture.json``, ``frames.tif``, the part
    mask PNG, truth files).

    Parameters
    ----------
    path : str or path-like
        The folder to create.
    capture : Capture
        What to write; ``capture.meta.frames`` is written as one multi-page ``frames.tif``;
        ``capture.part_mask``, when set, as the 8-bit PNG ``part.mask`` names (by default
        ``part_mask.png``: 255 on the part, 0 elsewhere).
    overwrite : bool
        Without it an existing ``capture.json`` in ``path`` is never replaced.

    Returns
    -------
    Path
        The folder written.
    """
    folder = Path(path)
    if (folder / "capture.json").exists() and not overwrite:
        raise CaptureError(str(folder / "capture.json"), "", "exists already; refusing to overwrite it")
    meta = capture.meta.model_copy(update={"frames": "frames.tif"})
    part = meta.part
    if capture.part_mask is not None:
        name = part.mask if part is not None and part.mask is not None else "part_mask.png"
        part = Part(id=None if part is None else part.id, mask=name)
        meta = meta.model_copy(update={"part": part})
    elif part is not None and part.mask is not None:
        # Never write a capture.json naming a mask the folder does not hold.
        raise CaptureError(capture.path or "capture", "part.mask",
                           f"names {part.mask} but the capture holds no part mask array (Capture(part_mask=...))")
    folder.mkdir(parents=True, exist_ok=True)
    if capture.part_mask is not None:
        png = folder / part.mask
        png.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(png), np.where(capture.part_mask, 255, 0).astype(np.uint8)):
            raise CaptureError(str(png), "", "cannot be written")
    tmp = folder / ".frames.tif.part"
    tifffile.imwrite(tmp, np.ascontiguousarray(capture.frames), photometric="minisblack")
    os.replace(tmp, folder / "frames.tif")
    (folder / "capture.json").write_text(
        json.dumps(meta.model_dump(mode="json", exclude_none=True), indent=1) + "\n", encoding="utf-8")
    if capture.truth is not None:
        t = capture.truth
        np.savez_compressed(folder / "truth.npz", screen_xy=t.screen_xy, normal=t.normal,
                            position=t.position, defect_mask=t.defect_mask)
        (folder / "truth.json").write_text(json.dumps({"defects": list(t.defects)}, indent=1) + "\n",
                                           encoding="utf-8")
    return folder
