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


def main(argv=None) -> None:
    """Entry point of the ``defectkit`` console script (exit status as documented above)."""
    app(args=argv, prog_name="defectkit")


if __name__ == "__main__":  # pragma: no cover
    main()
