"""Inspecting many captures: a folder of capture folders, in parallel, with one model load.

A station that inspects part after part keeps its model loaded (parsing and verifying the
ONNX file costs more than scoring a small field) and uses every core: each worker process
loads the model and the zones once and then judges capture after capture. Stations that
outgrow one machine run the same work on a Dask cluster (``scheduler="dask://HOST:PORT"``,
or a ``dask.distributed.Client``); each Dask worker keeps its own loaded model.

Every capture gets a verdict, in the order given: a capture that cannot be read or judged
is an ``error`` verdict like any other, never a missing line.
"""

from __future__ import annotations

import os
from concurrent import futures
from pathlib import Path

from . import decoding
from ._errors import InputError
from .inspection import Verdict, inspect, verdict_json

__all__ = ["capture_folders", "inspect_many", "worst_exit_status", "write_verdicts"]

_STATE: dict = {}


def capture_folders(folder) -> list[Path]:
    """The capture folders (holding a ``capture.json``) directly inside ``folder``, sorted."""
    root = Path(folder)
    if not root.is_dir():
        raise InputError(str(root), "", "is not a folder")
    found = sorted(p for p in root.iterdir() if (p / "capture.json").is_file())
    if not found:
        raise InputError(str(root), "", "holds no capture folder (a folder with a capture.json)")
    return found


def _load(model, zones):
    from .classifiers import default_model_dir, load
    from .zones import load_zones

    mdl = model if hasattr(model, "score") else load(model if model is not None else default_model_dir())
    zf = zones if zones is None or hasattr(zones, "zones") else load_zones(zones)
    return mdl, zf


def _worker_init(model, zones, threads=None):
    if threads is not None:
        # Worker processes share the cores: one OpenCV thread and one decoder thread each,
        # or they oversubscribe.
        import cv2

        cv2.setNumThreads(threads)
        decoding.AXIS_THREADS = threads
    _STATE["model"], _STATE["zones"] = _load(model, zones)


def _judge(path) -> Verdict:
    v = inspect(path, model=_STATE["model"], zones=_STATE["zones"])
    # A verdict crosses a process boundary: the arrays stay behind (score maps are written
    # by the single-capture command), the JSON document travels.
    return Verdict(v.verdict, v.reason, v.score, v.threshold, v.defects, v.zones, v.timing_ms, v.model,
                   v.provenance, v.capture, None, {}, v.category, v.judged_fraction)


def _dask_judge(path, model, zones) -> Verdict:
    key = (str(model), str(zones))
    if _STATE.get("key") != key:
        _worker_init(model, zones)
        _STATE["key"] = key
    return _judge(path)


def inspect_many(captures, *, model=None, zones=None, workers: int | None = None, scheduler=None,
                 progress=None):
    """Judge every capture; yields ``(path, Verdict)`` in the order given.

    Parameters
    ----------
    captures : iterable of paths
        Capture folders.
    model, zones : path or None
        As :func:`defectkit.inspect` (paths, so worker processes can load them).
    workers : int, optional
        Local worker processes; default the CPU count (1 runs in this process).
    scheduler : str or dask.distributed.Client, optional
        ``dask://HOST:PORT`` (or a Client) runs the captures on that Dask cluster instead.
    progress : callable, optional
        Called with ``(done, total)`` after each verdict.
    """
    paths = [Path(p) for p in captures]
    total = len(paths)
    if scheduler is not None:
        yield from _on_dask(paths, model, zones, scheduler, progress)
        return
    w = min(workers or os.cpu_count() or 1, max(total, 1))
    if w <= 1:
        _worker_init(model, zones)
        for i, p in enumerate(paths, start=1):
            yield p, _judge(p)
            if progress:
                progress(i, total)
        return
    with futures.ProcessPoolExecutor(max_workers=w, initializer=_worker_init, initargs=(model, zones, 1)) as pool:
        for i, (p, v) in enumerate(zip(paths, pool.map(_judge, paths)), start=1):
            yield p, v
            if progress:
                progress(i, total)


def _on_dask(paths, model, zones, scheduler, progress):
    try:
        from dask.distributed import Client    # optional: the 'dask' extra
    except ImportError:
        raise InputError("--scheduler", "", "needs dask[distributed]: pip install 'defectkit[dask]'") from None
    own = False
    if isinstance(scheduler, str):
        if not scheduler.startswith("dask://"):
            raise InputError("--scheduler", "", "must look like dask://HOST:PORT")
        client, own = Client("tcp://" + scheduler[len("dask://"):]), True
    else:
        client = scheduler
    try:
        m = None if model is None else str(model)
        z = None if zones is None else str(zones)
        futs = [client.submit(_dask_judge, str(p), m, z, pure=False) for p in paths]
        for i, (p, f) in enumerate(zip(paths, futs), start=1):
            yield p, f.result()
            if progress:
                progress(i, len(paths))
    finally:
        if own:
            client.close()


def worst_exit_status(verdicts) -> int:
    """0 when every part passed, 1 when any failed, 2 when any could not be judged."""
    code = {"pass": 0, "fail": 1}
    return max((code.get(v.verdict, 2) for v in verdicts), default=0)


def write_verdicts(results, folder) -> list[Path]:
    """One ``<capture name>.verdict.json`` per capture into ``folder`` (created)."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for path, v in results:
        dest = out / f"{Path(path).name}.verdict.json"
        dest.write_text(verdict_json(v) + "\n", encoding="utf-8")
        written.append(dest)
    return written
