"""The ``defectkit`` command line: thin commands over library functions.

Exit status: 0 success, 1 the part failed inspection (``inspect`` only), 2 bad input or a
part that cannot be judged; the message is one line on standard error naming the file and
the field (``shared/interfaces.md``). Set ``DEFECTKIT_DEBUG=1`` for tracebacks.
"""

from __future__ import annotations

import os
from pathlib import Path

import typer

from ._errors import DefectkitError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Deflectometric inspection of specular surfaces.")


@app.callback()
def _root() -> None:
    """Deflectometric inspection of specular and partially specular surfaces."""


def _fail(message: str, code: int = 2) -> None:
    typer.echo(f"defectkit: {message}", err=True)
    raise typer.Exit(code)


def _guard(func, *args, **kwargs):
    """Run a library call; user errors become one line and exit 2, never a traceback."""
    try:
        return func(*args, **kwargs)
    except DefectkitError as exc:
        _fail(str(exc))
    except MemoryError:
        _fail("out of memory")
    except Exception as exc:  # an unexpected failure still must not look like success
        if os.environ.get("DEFECTKIT_DEBUG"):
            raise
        _fail(f"internal error: {type(exc).__name__}: {' '.join(str(exc).split())}")


def _check_out(out: Path, *, suffix: str) -> None:
    if out.suffix != suffix:
        _fail(f"{out}: --out: must end in {suffix}")
    if out.exists() and out.is_dir():
        _fail(f"{out}: --out: is a folder")
    if not out.parent.exists():
        _fail(f"{out.parent}: --out: folder does not exist")


def _save_npz(out: Path, arrays: dict) -> None:
    import numpy as np

    tmp = out.with_name(out.name + ".part.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, out)


@app.command()
def decode(capture: Path = typer.Argument(..., help="capture folder (capture-format.md)"),
           out: Path = typer.Option(..., "--out", help="output .npz"),
           fuse: bool = typer.Option(True, help="inverse-variance fusion of all periods")):
    """Decode screen coordinates per camera pixel and write them as .npz."""
    from . import decoding, io

    _check_out(out, suffix=".npz")
    cap = _guard(io.read_capture, capture)
    dec = _guard(decoding.decode, cap, fuse=fuse)
    _save_npz(out, dec.arrays())
    n = dec.valid.size
    typer.echo(f"decoded {int(dec.valid.sum())} of {n} pixels valid ({100.0 * dec.valid.mean():.1f} %) -> {out}")


@app.command()
def normals(capture: Path = typer.Argument(..., help="capture folder (capture-format.md)"),
            out: Path = typer.Option(..., "--out", help="output .npz"),
            refine: bool = typer.Option(True, help="re-intersect sight rays with the integrated surface")):
    """Surface normals (camera frame, toward the camera) and surface points, as .npz."""
    from . import decoding, geometry, io

    _check_out(out, suffix=".npz")
    cap = _guard(io.read_capture, capture)
    dec = _guard(decoding.decode, cap)
    nf = _guard(geometry.normals_from_decoded, cap, dec, refine=refine)
    _save_npz(out, nf.arrays())
    typer.echo(f"normals for {int(nf.valid.sum())} pixels, {nf.iterations} refinement iterations "
               f"(last change {nf.final_change_mm * 1e3:.3g} µm) -> {out}")


@app.command()
def reconstruct(capture: Path = typer.Argument(..., help="capture folder (capture-format.md)"),
                out: Path = typer.Option(..., "--out", help="output .npz"),
                method: str = typer.Option("dct", help="integrator: dct, fc, lsq or fem")):
    """Part-frame heights (mm) and surface points from a capture, as .npz."""
    from . import io
    from . import reconstruct as rec

    _check_out(out, suffix=".npz")
    if method not in rec.METHODS:
        _fail(f"--method: unknown method {method!r}; choose one of {', '.join(rec.METHODS)}")
    cap = _guard(io.read_capture, capture)
    result = _guard(rec.from_capture, cap, method=method)
    _save_npz(out, result.arrays())
    h = result.height[result.valid]
    typer.echo(f"heights for {h.size} pixels, range {(h.max() - h.min()) * 1e3:.3g} µm -> {out}")


@app.command()
def synth(out: Path = typer.Option(..., "--out", help="dataset folder to create"),
          n: int = typer.Option(..., "--n", help="number of captures"),
          seed: int = typer.Option(0, "--seed", help="master seed: same seed, same bytes"),
          config: Path = typer.Option(None, "--config", help="distribution file (JSON/YAML)"),
          scheduler: str = typer.Option(None, "--scheduler", help="dask://HOST:PORT"),
          workers: int = typer.Option(None, "--workers", help="local processes (default: CPU count)"),
          print_config: bool = typer.Option(False, "--print-config", help="print the distribution and exit")):
    """Synthesise a labelled dataset of captures (Mitsuba where the scene needs it)."""
    from .synth import dataset

    dist = _guard(dataset.load_distribution, config) if config is not None else dataset.default_distribution()
    if print_config:
        typer.echo(dist.model_dump_json(indent=2))
        return
    folder = _guard(dataset.generate, out, n, seed=seed, dist=dist, workers=workers, scheduler=scheduler)
    typer.echo(f"{n} captures and manifest.jsonl -> {folder}")


def main(argv=None) -> None:
    """Entry point of the ``defectkit`` console script (exit status as documented above)."""
    app(args=argv, prog_name="defectkit")


if __name__ == "__main__":  # pragma: no cover
    main()
