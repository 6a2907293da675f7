"""The ``defectkit`` command line: thin commands over library functions.

Exit status: 0 success, 1 the part failed inspection (``inspect`` only), 2 bad input or a
part that cannot be judged; the message is one line on standard error naming the file and
the field (``shared/interfaces.md``). Set ``DEFECTKIT_DEBUG=1`` for tracebacks.
"""

from __future__ import annotations

import math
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
           fuse: bool = typer.Option(True, help="fuse all periods with their empirical weights"),
           unwrap: str = typer.Option("auto", "--unwrap",
                                      help="auto | temporal | spatial: how fringe orders are found")):
    """Decode screen coordinates per camera pixel and write them as .npz."""
    from . import decoding, io

    _check_out(out, suffix=".npz")
    if unwrap not in ("auto", "temporal", "spatial"):
        _fail(f"--unwrap: must be auto, temporal or spatial, got {unwrap!r}")
    cap = _guard(io.read_capture, capture)
    dec = _guard(decoding.decode, cap, fuse=fuse, unwrap=unwrap)
    _save_npz(out, dec.arrays())
    n = dec.valid.size
    if dec.info.get("response_warning"):
        typer.echo(f"defectkit: {capture}: warning: {dec.info['response_warning']}", err=True)
    rel = [a for a, ok in dec.info.get("absolute", {}).items() if not ok]
    if rel:
        src = ", ".join(f"{a}: offset from {dec.info['axes'][a].get('offset_source', 'none')}" for a in rel)
        typer.echo(f"defectkit: {capture}: note: relative decode (spatially unwrapped; {src})", err=True)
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


@app.command()
def train(dataset: Path = typer.Argument(..., help="dataset folder written by 'defectkit synth'"),
          out: Path = typer.Option(..., "--out", help="model directory to create"),
          false_call_rate: float = typer.Option(0.02, "--false-call-rate", help="part-level false-call rate of the threshold"),
          name: str = typer.Option("model", "--name", help="model name in its card")):
    """Train the RBF-SVM classifier on a synthesised dataset; write model.onnx + model.json."""
    import sys

    from .classifiers import training

    folder = _guard(training.train, dataset, out, false_call_rate=false_call_rate, name=name,
                    command=" ".join(["defectkit"] + sys.argv[1:]))
    typer.echo(f"model -> {folder}")


@app.command()
def teach(captures: list[Path] = typer.Argument(..., help="capture folders of good parts"),
          out: Path = typer.Option(..., "--out", help="model directory to create"),
          false_call_rate: float = typer.Option(..., "--false-call-rate", help="target false-call rate per part")):
    """Teach in a reference (one-class) model on a station's own good captures."""
    from .classifiers import training

    folder = _guard(training.teach, captures, out, false_call_rate=false_call_rate)
    typer.echo(f"teach-in model -> {folder}")
    resolvable = 1.0 / (len(captures) + 1)
    if resolvable > false_call_rate:
        # A new good part's worst tile beats all N taught parts' with probability 1/(N+1).
        typer.echo(f"note: {len(captures)} captures resolve a part-level false-call rate of {resolvable:.2g} at "
                   f"best; for {false_call_rate:g} teach at least {math.ceil(1 / false_call_rate) - 1} good "
                   "parts", err=True)


@app.command()
def evaluate(dataset: Path = typer.Argument(..., help="labelled dataset folder"),
             model: Path = typer.Option(..., "--model", help="model directory"),
             out: Path = typer.Option(None, "--out", help="folder for evaluation.json and plots")):
    """Image- and pixel-level metrics of a model on a labelled dataset (JSON + PNG)."""
    import json

    from .classifiers import training

    out = out or (Path(dataset) / "evaluation")
    res = _guard(training.evaluate, dataset, model, out)
    typer.echo(json.dumps({k: res[k] for k in ("image_roc_auc", "pixel_roc_auc", "false_alarm_rate",
                                               "image_recall") if k in res}))
    typer.echo(f"evaluation -> {out}")


def _run_inspect(capture, model, zones, json_out, score_map, report, deadline_ms):
    from . import inspection

    v = inspection.inspect(capture, model=model, zones=zones, deadline_ms=deadline_ms)
    doc = inspection.verdict_json(v)
    if json_out is not None:
        Path(json_out).write_text(doc + "\n", encoding="utf-8")
    if score_map is not None and v.score_map is not None:
        _save_npz(Path(score_map), {"score": v.score_map})
    if report is not None:
        from .report import write_report

        write_report(v, report)
    return v, doc


@app.command()
def inspect(capture: Path = typer.Argument(..., help="capture folder"),
            model: Path = typer.Option(None, "--model", help="model directory (default: the shipped one)"),
            zones: Path = typer.Option(None, "--zones", help="zones file (JSON)"),
            json_out: Path = typer.Option(None, "--json", help="write the verdict JSON here"),
            score_map: Path = typer.Option(None, "--score-map", help="write the score map (.npz)"),
            report: Path = typer.Option(None, "--report", help="write an HTML report"),
            deadline_ms: float = typer.Option(None, "--deadline-ms", help="answer error: timeout after this")):
    """Inspect one capture: exit 0 pass, 1 fail, 2 error (the part could not be judged)."""
    for p, suffix in ((score_map, ".npz"), (report, ".html"), (json_out, ".json")):
        if p is not None:
            _check_out(p, suffix=suffix)
    v, doc = _run_inspect(capture, model, zones, json_out, score_map, report, deadline_ms)
    if json_out is None:
        typer.echo(doc)
    if v.verdict == "error":
        typer.echo(f"defectkit: {capture}: error: {v.reason}", err=True)
        raise typer.Exit(2)
    typer.echo(f"{capture}: {v.verdict}: {v.reason}", err=json_out is None)
    raise typer.Exit(0 if v.verdict == "pass" else 1)


@app.command()
def demo(out: Path = typer.Option(Path("defectkit-demo"), "--out", help="folder for captures, verdicts, reports")):
    """Synthesise a good and a dented part, inspect both with the shipped model, report."""
    from .demo import run_demo

    results = _guard(run_demo, out)
    for name, v in results.items():
        typer.echo(f"{name}: {v.verdict}: {v.reason}")
    typer.echo(f"reports -> {out}")
    if any(v.verdict == "error" for v in results.values()):
        raise typer.Exit(2)


@app.command()
def plan(station: Path = typer.Argument(..., help="station plan file (JSON)"),
         plot: Path = typer.Option(None, "--plot", help="PNG of resolution against range over d")):
    """Predict slope noise, inclination range, field, modulation and the smallest dent."""
    from . import plan as planning

    st = _guard(planning.load_station, station)
    result = _guard(planning.plan, st)
    typer.echo(result.table())
    rows = planning.sweep_distance(st)
    typer.echo("\nscreen distance d (mm) | slope noise (µrad) | inclination range (± mrad) | field (mm)")
    for r in rows:
        typer.echo(f"{r['distance_mm']:>22.0f} | {r['sigma_slope_urad']:>18.2f} | {r['range_mrad']:>26.1f} | "
                   f"{r['field_mm']:.1f}")
    if plot is not None:
        _check_out(plot, suffix=".png")
        planning.plot_sweep(rows, plot)
        typer.echo(f"plot -> {plot}")


@app.command()
def bench(quick: bool = typer.Option(False, "--quick", help="small sizes: a few minutes on 2 cores"),
          out: Path = typer.Option(Path("benchmarks-report/benchmarks.md"), "--out", help="report (.md)"),
          scripts: Path = typer.Option(None, "--scripts", help="benchmarks/ folder (default: ./benchmarks)"),
          only: list[str] = typer.Option(None, "--only", help="run only these scripts (e.g. bench_decode.py)")):
    """Run the benchmarks and write one report with its figures (every number from this run).

    The committed docs/benchmarks.md is a full run: defectkit bench --out docs/benchmarks.md
    """
    from . import bench as benching

    if out.suffix != ".md":
        _fail(f"{out}: --out: must end in .md")
    unknown = sorted(set(only or ()) - set(benching.BENCHMARKS))
    if unknown:
        _fail(f"--only: unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(benching.BENCHMARKS)}")
    report = _guard(benching.run_benchmarks, out, quick=quick, scripts=scripts, only=only or None)
    failed = len(report.failed)
    typer.echo(f"report -> {report.path}" + (f" ({failed} benchmark(s) failed: {', '.join(report.failed)})"
                                            if failed else ""))
    if failed:
        raise typer.Exit(1)


calibrate_app = typer.Typer(no_args_is_help=True, help="Calibrate a station (writes station files).")
station_app = typer.Typer(no_args_is_help=True, help="Apply station files to captures.")
app.add_typer(calibrate_app, name="calibrate")
app.add_typer(station_app, name="station")


def _write_station(out: Path, **blocks) -> None:
    import json

    if out.suffix != ".json":
        _fail(f"{out}: --out: must end in .json")
    doc = {"format": "defectkit.station/1"}
    if out.exists():
        from ._validation import load_document
        from .calibrate import StationFile

        doc = _guard(load_document, out, StationFile).model_dump(exclude_none=True)
    doc.update({k: v for k, v in blocks.items() if v is not None})
    tmp = out.with_name(out.name + ".part")
    tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, out)


@calibrate_app.command("camera")
def calibrate_camera_cmd(images: list[Path] = typer.Argument(..., help="images of the calibration board"),
                         board: Path = typer.Option(..., "--board", help="board spec (JSON)"),
                         out: Path = typer.Option(Path("station.json"), "--out", help="station file to write or update")):
    """Camera intrinsics and distortion from board images (OpenCV), into a station file."""
    from . import calibrate as cal

    spec = _guard(cal.load_board, board)
    res = _guard(cal.calibrate_camera, images, spec)
    _write_station(out, camera=res.camera_block())
    typer.echo(f"camera from {len(res.used)} images (board not found in {len(res.rejected)}): "
               f"RMS reprojection {res.rms_px:.3f} px, fx {res.K[0, 0]:.2f} ± {res.std['fx']:.2f} px -> {out}")


@calibrate_app.command("screen")
def calibrate_screen_cmd(captures: list[Path] = typer.Argument(..., help="captures of the screen via a flat mirror in 3+ poses"),
                         out: Path = typer.Option(Path("station.json"), "--out", help="station file to write or update")):
    """The screen's pose by the flat-mirror method (each capture's screen and prior are the guesses)."""
    from . import calibrate as cal
    from . import io

    caps = [_guard(io.read_capture, c) for c in captures]
    res = _guard(cal.calibrate_screen, caps)
    _write_station(out, screen=res.screen_block(caps[0].screen))
    typer.echo(f"screen pose from {len(caps)} mirror poses: residual RMS {res.rms_mm * 1e3:.1f} µm "
               f"(max {res.max_mm * 1e3:.1f} µm) over {res.n_points} points -> {out}")


@calibrate_app.command("prior")
def calibrate_prior_cmd(capture: Path = typer.Argument(..., help="capture of a flat reference part (calibrated screen)"),
                        out: Path = typer.Option(Path("station.json"), "--out", help="station file to write or update")):
    """The plane of a flat reference part, as the station's prior."""
    from . import calibrate as cal
    from . import io

    cap = _guard(io.read_capture, capture)
    prior = _guard(cal.reference_prior, cap)
    _write_station(out, prior=prior)
    typer.echo(f"prior plane through {[round(x, 3) for x in prior['point']]} mm -> {out}")


@calibrate_app.command("response")
def calibrate_response_cmd(capture: Path = typer.Argument(..., help="capture with uniform frames at several levels"),
                           out: Path = typer.Option(Path("station.json"), "--out", help="station file to write or update")):
    """The screen's response (displayed level -> radiance) from uniform frames."""
    from . import calibrate as cal
    from . import io

    cap = _guard(io.read_capture, capture)
    res = _guard(cal.calibrate_response, cap)
    screen = cap.meta.screen.model_dump(mode="json", exclude_none=True)
    screen["response"] = res.table
    screen["gamma"] = round(res.gamma, 4)
    _write_station(out, screen=screen)
    typer.echo(f"response at {len(res.table)} levels (gamma fit {res.gamma:.3f}, RMS {res.gamma_rms:.4f}) -> {out}")


@station_app.command("apply")
def station_apply_cmd(station: Path = typer.Argument(..., help="station file"),
                      capture: Path = typer.Argument(..., help="capture folder"),
                      out: Path = typer.Option(..., "--out", help="new capture folder (the input is not changed)")):
    """Write a copy of a capture whose camera, screen and prior come from a station file."""
    from . import calibrate as cal

    dest = _guard(cal.apply_station, station, capture, out)
    typer.echo(f"capture with the station's calibration -> {dest}")


def main(argv=None) -> None:
    """Entry point of the ``defectkit`` console script (exit status as documented above)."""
    app(args=argv, prog_name="defectkit")


if __name__ == "__main__":  # pragma: no cover
    main()
