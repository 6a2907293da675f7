"""The ``defectkit`` command line: thin commands over library functions.

Exit status: 0 success, 1 the part failed inspection (``inspect`` only), 2 bad input or a
part that cannot be judged; the message is one line on standard error naming the file and
the field (``shared/interfaces.md``). Set ``DEFECTKIT_DEBUG=1`` for tracebacks.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer

from ._errors import DefectkitError

# Each command imports what it runs inside its own function, on purpose: a station running
# `defectkit inspect` loads no training, synthesis, calibration or plotting code.

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Deflectometric inspection of specular surfaces.")


def _print_version(value: bool) -> None:
    if value:
        from ._version import __version__

        typer.echo(f"defectkit {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                       help="print the version and exit")) -> None:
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


# The slim inline install (requirements/inline.txt, README) leaves out what only offline
# commands use. A command that needs a missing one says so in one line, with the pip
# command that adds it, and exits 2 before doing any work.
_DIST = {"matplotlib": "matplotlib", "sklearn": "scikit-learn", "skl2onnx": "skl2onnx", "onnx": "onnx"}


def _pip_command(dists) -> str:
    """``pip install "name>=floor" ...`` with the floors this install's metadata declares."""
    from importlib import metadata

    try:
        declared = [r.split(";")[0].strip() for r in metadata.requires("defectkit") or ()]
    except metadata.PackageNotFoundError:  # pragma: no cover - running from a bare source tree
        declared = []
    reqs = []
    for d in dists:
        hit = next((r for r in declared if r.lower().startswith(d) and r[len(d):len(d) + 1] in "<>=!~ [("), d)
        reqs.append(f'"{hit}"' if any(c in hit for c in "<>=!~[") else hit)
    return "pip install " + " ".join(reqs)


def _need(what: str, *modules: str) -> None:
    """Exit 2 with one line if any of ``modules`` is not installed (the slim inline install)."""
    from importlib.util import find_spec

    missing = [m for m in modules if find_spec(m) is None]
    if missing:
        dists = [_DIST.get(m, m) for m in missing]
        _fail(f"{what} needs {', '.join(dists)}, which this install lacks (the slim inline install "
              f"leaves it out): {_pip_command(dists)}")


# `--out` means one kind of thing per command, and its help says which: a FILE with its
# suffix checked before any work (decode, normals, reconstruct: .npz; calibrate: .json;
# bench: .md), or a FOLDER where a command writes several files (synth, train, teach,
# evaluate, demo, station apply).
def _check_out(out: Path, *, suffix: str) -> None:
    """``--out`` names a file: it ends in ``suffix``, is not a folder, and its folder exists."""
    if out.suffix != suffix:
        _fail(f"{out}: --out: must end in {suffix}")
    if out.exists() and out.is_dir():
        _fail(f"{out}: --out: is a folder")
    if not out.parent.exists():
        _fail(f"{out.parent}: --out: folder does not exist")


def _check_out_dir(out: Path) -> None:
    """``--out`` names a folder: it must not be an existing file."""
    if out.exists() and not out.is_dir():
        _fail(f"{out}: --out: is a file; this command writes a folder")


def _save_npz(out: Path, arrays: dict) -> None:
    import numpy as np

    tmp = out.with_name(out.name + ".part.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, out)


@app.command()
def decode(capture: Path = typer.Argument(..., help="capture folder (capture-format.md)"),
           out: Path = typer.Option(..., "--out", help="FILE.npz to write"),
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
            out: Path = typer.Option(..., "--out", help="FILE.npz to write"),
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
                out: Path = typer.Option(..., "--out", help="FILE.npz to write"),
                method: str = typer.Option("dct", help="integrator: dct, fc, lsq or fem"),
                remove: str = typer.Option(None, "--remove", help="remove a best-fit plane, sphere or poly2 "
                                           "(least squares over the valid pixels, part-frame mm) from the heights")):
    """Part-frame heights (mm) and surface points from a capture, as .npz.

    The file also holds ``frame`` (4 x 3: the part frame's origin, then its x, y, z axes, camera
    frame, mm); with --remove, ``height`` is the heights less the form, ``form`` the form
    removed (mm) and ``remove`` its name.
    """
    import numpy as np

    from . import io
    from . import reconstruct as rec

    _check_out(out, suffix=".npz")
    if method not in rec.METHODS:
        _fail(f"--method: unknown method {method!r}; choose one of {', '.join(rec.METHODS)}")
    if remove is not None and remove not in rec.FORMS:
        _fail(f"--remove: unknown form {remove!r}; choose one of {', '.join(rec.FORMS)}")
    cap = _guard(io.read_capture, capture)
    result = _guard(rec.from_capture, cap, method=method)
    arrays = result.arrays()
    fr = result.normals.frame
    arrays["frame"] = np.vstack([fr.origin, fr.R.T])
    h = result.height[result.valid]
    span = f"range {(h.max() - h.min()) * 1e3:.3g} µm" if h.size else "no valid pixel"
    if remove is not None:
        xy = fr.to_part(result.position)[..., :2]
        fit = _guard(rec.remove_form, result.height, result.valid, xy, remove)
        arrays.update(height=np.where(result.valid, fit.residual, np.nan), form=fit.form, remove=np.array(remove))
        r = fit.residual[result.valid]
        span += f"; {remove} removed: range {(r.max() - r.min()) * 1e3:.3g} µm, RMS {fit.rms_mm * 1e3:.3g} µm"
    _save_npz(out, arrays)
    typer.echo(f"heights for {h.size} pixels, {span} -> {out}")


@app.command()
def show(file: Path = typer.Argument(..., help="an .npz written by decode, normals, reconstruct or inspect --score-map"),
         out: Path = typer.Option(None, "--out", help="output .png file (default: FILE.png beside the input)"),
         capture: Path = typer.Option(None, "--capture", help="capture folder: its prior's part frame gives mm axes"),
         remove: str = typer.Option("plane", "--remove", help="form removed from heights: plane, sphere or poly2"),
         threshold: float = typer.Option(None, "--threshold", help="a score map's threshold (colours 0..2x it)"),
         force: bool = typer.Option(False, "--force", help="replace an existing --out that show did not write")):
    """Render an npz this tool writes as a PNG of labelled pictures.

    The input is never overwritten; an existing PNG is replaced only when an earlier show
    wrote it, or with --force. A file that is not one of ours: exit 2.
    """
    _need("show", "matplotlib")
    from . import reconstruct as rec
    from . import show as showing

    if remove not in rec.FORMS:
        _fail(f"--remove: unknown form {remove!r}; choose one of {', '.join(rec.FORMS)}")
    png = _guard(showing.show, file, out, capture=capture, remove=remove, threshold=threshold, force=force)
    typer.echo(f"{file} -> {png}")


@app.command()
def synth(out: Path = typer.Option(..., "--out", help="FOLDER to create: a dataset, or with --scene one capture"),
          n: int = typer.Option(None, "--n", help="number of captures (a dataset; not with --scene)"),
          seed: int = typer.Option(0, "--seed", help="master seed: same seed, same bytes"),
          config: Path = typer.Option(None, "--config", help="distribution file (JSON/YAML, docs/distribution.md)"),
          scene: Path = typer.Option(None, "--scene", help="render this one scene file (JSON/YAML, docs/scene.md) "
                                                           "as one capture folder"),
          scheduler: str = typer.Option(None, "--scheduler", help="dask://HOST:PORT"),
          workers: int = typer.Option(None, "--workers", help="local processes (default: CPU count)"),
          print_config: bool = typer.Option(False, "--print-config", help="print the distribution and exit")):
    """Synthesise a labelled dataset of captures, or (--scene) one capture of one scene."""
    _check_out_dir(out)
    if scene is not None:
        given = [f for f, v in (("--n", n), ("--config", config), ("--scheduler", scheduler), ("--workers", workers))
                 if v is not None] + (["--seed (the scene file has its own seed)"] if seed != 0 else [])
        if given or print_config:
            _fail(f"--scene: renders one scene; it takes no {', '.join(given) or '--print-config'}")
        from .io import write_capture
        from .synth import load_scene, render

        if (out / "capture.json").exists():
            _fail(f"{out / 'capture.json'}: exists already; choose another --out folder")
        sc = _guard(load_scene, scene)
        r = _guard(render, sc)
        _guard(write_capture, out, r.capture)
        (out / "scene.json").write_text(sc.model_dump_json(indent=1) + "\n", encoding="utf-8")
        typer.echo(f"capture of {scene} ({r.renderer} renderer, {len(sc.defects)} defect(s), "
                   f"{r.seconds:.1f} s) -> {out}")
        return
    from .synth import dataset

    dist = _guard(dataset.load_distribution, config) if config is not None else dataset.default_distribution()
    if print_config:
        typer.echo(dist.model_dump_json(indent=2))
        return
    if n is None:
        _fail("--n: how many captures to synthesise (or --scene FILE for one scene)")
    folder = _guard(dataset.generate, out, n, seed=seed, dist=dist, workers=workers, scheduler=scheduler)
    typer.echo(f"{n} captures and manifest.jsonl -> {folder}")


@app.command()
def train(dataset: Path = typer.Argument(..., help="dataset folder written by 'defectkit synth'"),
          out: Path = typer.Option(..., "--out", help="model FOLDER to create (model.onnx, model.json)"),
          false_call_rate: float = typer.Option(0.02, "--false-call-rate", help="part-level false-call rate of the threshold"),
          name: str = typer.Option("model", "--name", help="model name in its card")):
    """Train the RBF-SVM classifier on a synthesised dataset; write model.onnx + model.json."""
    import sys

    _need("train", "sklearn", "skl2onnx", "onnx")
    _check_out_dir(out)
    from .classifiers import training

    folder = _guard(training.train, dataset, out, false_call_rate=false_call_rate, name=name,
                    command=" ".join(["defectkit"] + sys.argv[1:]))
    typer.echo(f"model -> {folder}")
    import json

    for w in json.loads((Path(folder) / "model.json").read_text(encoding="utf-8"))["metrics"].get("warnings", []):
        typer.echo(f"note: {w}", err=True)


@app.command()
def teach(captures: list[Path] = typer.Argument(..., help="capture folders of good parts"),
          out: Path = typer.Option(..., "--out", help="model FOLDER to create (model.onnx, model.json)"),
          false_call_rate: float = typer.Option(..., "--false-call-rate", help="target false-call rate per part")):
    """Teach in a reference (one-class) model on a station's own good captures."""
    import sys

    _need("teach", "sklearn", "skl2onnx", "onnx")
    _check_out_dir(out)
    from .classifiers import training

    folder = _guard(training.teach, captures, out, false_call_rate=false_call_rate,
                    command=" ".join(["defectkit"] + sys.argv[1:]))
    typer.echo(f"teach-in model -> {folder}")
    for w in training.teach_warnings(len(captures), false_call_rate):
        typer.echo(f"note: {w}", err=True)


@app.command()
def evaluate(dataset: Path = typer.Argument(..., help="labelled dataset folder"),
             model: Path = typer.Option(..., "--model", help="model directory"),
             out: Path = typer.Option(None, "--out", help="FOLDER for evaluation.json and roc_pr.png "
                                                          "(default: DATASET/evaluation)")):
    """Image- and pixel-level metrics of a model on a labelled dataset (JSON + PNG)."""
    import json

    _need("evaluate", "sklearn", "matplotlib")
    from .classifiers import training

    out = out or (Path(dataset) / "evaluation")
    _check_out_dir(out)
    res = _guard(training.evaluate, dataset, model, out)
    typer.echo(json.dumps({k: res[k] for k in ("image_roc_auc", "pixel_roc_auc", "false_alarm_rate",
                                               "image_recall") if k in res}))
    typer.echo(f"evaluation -> {out}")


def _run_inspect(capture, model, zones, json_out, score_map, report, deadline_ms, part_mask=None):
    from . import inspection

    v = inspection.inspect(capture, model=model, zones=zones, part_mask=part_mask, deadline_ms=deadline_ms)
    doc = inspection.verdict_json(v)
    if json_out is not None:
        Path(json_out).write_text(doc + "\n", encoding="utf-8")
    if score_map is not None and v.score_map is not None:
        _save_npz(Path(score_map), {"score": v.score_map})
    if report is not None:
        from .report import write_report

        write_report(v, report, capture=capture)
    return v, doc


@app.command()
def inspect(capture: Path = typer.Argument(..., help="capture folder, or a folder of capture folders"),
            model: Path = typer.Option(None, "--model", help="model directory (default: the shipped one)"),
            zones: Path = typer.Option(None, "--zones", help="zones file (JSON)"),
            json_out: Path = typer.Option(None, "--json", help="verdict JSON file (a folder for a folder of "
                                                             "captures: one <capture>.verdict.json each)"),
            score_map: Path = typer.Option(None, "--score-map", help="write the score map (.npz)"),
            report: Path = typer.Option(None, "--report", help="write an HTML report"),
            deadline_ms: float = typer.Option(None, "--deadline-ms", help="answer error: timeout after this"),
            part_mask: Path = typer.Option(None, "--part-mask", exists=True, dir_okay=False,
                                           help="PNG of the camera's size, nonzero on the part"),
            workers: int = typer.Option(None, "--workers", min=1,
                                        help="processes for a folder of captures (default: the CPU count)"),
            scheduler: str = typer.Option(None, "--scheduler", help="dask://HOST:PORT: judge a folder of "
                                                                     "captures on that Dask cluster")):
    """Inspect one capture: exit 0 pass, 1 fail, 2 error (the part could not be judged).

    Given a folder of capture folders, inspects each with one model load per worker and
    exits with the worst status.
    """
    if capture.is_dir() and not (capture / "capture.json").exists():
        _inspect_folder(capture, model, zones, json_out, workers, scheduler,
                        given={"--score-map": score_map, "--report": report, "--part-mask": part_mask,
                               "--deadline-ms": deadline_ms})
    for p, suffix in ((score_map, ".npz"), (report, ".html"), (json_out, ".json")):
        if p is not None:
            _check_out(p, suffix=suffix)
    if report is not None:
        _need("--report", "matplotlib")
    v, doc = _run_inspect(capture, model, zones, json_out, score_map, report, deadline_ms, part_mask)
    if json_out is None:
        typer.echo(doc)
    if v.verdict == "error":
        typer.echo(f"defectkit: {capture}: error: {v.reason}", err=True)
        raise typer.Exit(2)
    typer.echo(f"{capture}: {v.verdict}: {v.reason}", err=json_out is None)
    raise typer.Exit(0 if v.verdict == "pass" else 1)


def _inspect_folder(folder, model, zones, json_out, workers, scheduler, given):
    from . import batch

    for opt, val in given.items():
        if val is not None:
            _fail(f"{folder}: {opt}: applies to one capture, not to a folder of captures")
    if json_out is not None and json_out.suffix == ".json":
        _fail(f"{json_out}: --json: for a folder of captures, give a folder for the verdicts")
    paths = _guard(batch.capture_folders, folder)

    def progress(done, total):
        typer.echo(f"inspected {done}/{total}", err=True)

    results = []
    for path, v in _guard(lambda: list(batch.inspect_many(paths, model=model, zones=zones, workers=workers,
                                                           scheduler=scheduler, progress=progress))):
        results.append((path, v))
        typer.echo(f"{path}: {v.verdict}: {v.reason}")
    if json_out is not None:
        written = batch.write_verdicts(results, json_out)
        typer.echo(f"{len(written)} verdicts -> {json_out}", err=True)
    raise typer.Exit(batch.worst_exit_status(v for _, v in results))


@app.command()
def demo(out: Path = typer.Option(Path("defectkit-demo"), "--out", help="FOLDER for captures, verdicts, reports")):
    """Synthesise a good and a dented part, inspect both with the shipped model, report."""
    _need("demo", "matplotlib")
    _check_out_dir(out)
    from .demo import run_demo

    results = _guard(run_demo, out)
    for name, v in results.items():
        typer.echo(f"{name}: {v.verdict}: {v.reason}")
    typer.echo(f"reports -> {out}")
    if any(v.verdict == "error" for v in results.values()):
        raise typer.Exit(2)


@app.command()
def plan(station: Path = typer.Argument(..., help="station plan file (JSON)"),
         plot: Path = typer.Option(None, "--plot", help="FILE.png: resolution against range over d")):
    """Predict slope noise, inclination range, field, modulation and the smallest dent."""
    from . import plan as planning

    if plot is not None:
        _need("--plot", "matplotlib")
        _check_out(plot, suffix=".png")
    st = _guard(planning.load_station, station)
    result = _guard(planning.plan, st)
    typer.echo(result.table())
    rows = planning.sweep_distance(st)
    typer.echo("\nscreen distance d (mm) | slope noise (µrad) | inclination range (± mrad) | field (mm)")
    for r in rows:
        typer.echo(f"{r['distance_mm']:>22.0f} | {r['sigma_slope_urad']:>18.2f} | {r['range_mrad']:>26.1f} | "
                   f"{r['field_mm']:.1f}")
    if plot is not None:
        planning.plot_sweep(rows, plot)
        typer.echo(f"plot -> {plot}")


@app.command()
def bench(quick: bool = typer.Option(False, "--quick", help="small sizes: a few minutes on 2 cores"),
          out: Path = typer.Option(Path("benchmarks-report/benchmarks.md"), "--out",
                                   help="report FILE.md; its figures go to figures/ beside it"),
          scripts: Path = typer.Option(None, "--scripts", help="benchmarks/ folder (default: ./benchmarks)"),
          only: list[str] = typer.Option(None, "--only", help="run only these scripts (e.g. bench_decode.py)")):
    """Run the benchmarks and write one report with its figures (every number from this run).

    The committed docs/benchmarks.md is a full run: defectkit bench --out docs/benchmarks.md
    """
    from importlib.util import find_spec

    from . import bench as benching

    if out.suffix != ".md" or out.is_dir():
        _fail(f"{out}: --out: must be a file ending in .md")      # its folder is created
    unknown = sorted(set(only or ()) - set(benching.BENCHMARKS))
    if unknown:
        _fail(f"--only: unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(benching.BENCHMARKS)}")
    missing = [d for m, d in (("mitsuba", "mitsuba"), ("skfem", "scikit-fem")) if find_spec(m) is None]
    if missing and scripts is None:
        # The project's own benchmarks render with Mitsuba and integrate with scikit-fem; a
        # --scripts folder of one's own runs as it is.
        _fail(f"bench needs {', '.join(missing)} (its synthesis and FEM benchmarks), which this install lacks: "
              "from the repository root, pip install \".[bench]\"")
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


def _write_station(out: Path, *, keep_screen: tuple = (), **blocks) -> None:
    """Write or update a station file. ``keep_screen``: keys of an existing ``screen`` block
    that this calibration does not measure and keeps (the pose and the response are measured
    by separate commands, in either order)."""
    import json

    if out.suffix != ".json":
        _fail(f"{out}: --out: must end in .json")
    doc = {"format": "defectkit.station/1"}
    if out.exists():
        from ._validation import load_document
        from .calibrate import StationFile

        doc = _guard(load_document, out, StationFile).model_dump(exclude_none=True)
    old_screen = doc.get("screen") or {}
    doc.update({k: v for k, v in blocks.items() if v is not None})
    if blocks.get("screen") is not None:
        doc["screen"] = {**blocks["screen"], **{k: old_screen[k] for k in keep_screen if k in old_screen}}
    tmp = out.with_name(out.name + ".part")
    tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, out)


@calibrate_app.command("camera")
def calibrate_camera_cmd(images: list[Path] = typer.Argument(..., help="images of the calibration board"),
                         board: Path = typer.Option(..., "--board", help="board spec (JSON)"),
                         out: Path = typer.Option(Path("station.json"), "--out", help="station FILE.json to write or update")):
    """Camera intrinsics and distortion from board images (OpenCV), into a station file."""
    from . import calibrate as cal

    _check_out(out, suffix=".json")
    spec = _guard(cal.load_board, board)
    res = _guard(cal.calibrate_camera, images, spec)
    _write_station(out, camera=res.camera_block())
    typer.echo(f"camera from {len(res.used)} images (board not found in {len(res.rejected)}): "
               f"RMS reprojection {res.rms_px:.3f} px, fx {res.K[0, 0]:.2f} ± {res.std['fx']:.2f} px -> {out}")


@calibrate_app.command("screen")
def calibrate_screen_cmd(captures: list[Path] = typer.Argument(..., help="captures of the screen via a flat mirror in 3+ poses"),
                         out: Path = typer.Option(Path("station.json"), "--out", help="station FILE.json to write or update")):
    """The screen's pose by the flat-mirror method (each capture's screen and prior are the guesses)."""
    from . import calibrate as cal
    from . import io

    _check_out(out, suffix=".json")
    caps = [_guard(io.read_capture, c) for c in captures]
    res = _guard(cal.calibrate_screen, caps)
    _write_station(out, screen=res.screen_block(caps[0].screen), keep_screen=("gamma", "response"))
    typer.echo(f"screen pose from {len(caps)} mirror poses: residual RMS {res.rms_mm * 1e3:.1f} µm "
               f"(max {res.max_mm * 1e3:.1f} µm) over {res.n_points} points -> {out}")


@calibrate_app.command("screen-markers")
def calibrate_screen_markers_cmd(
        images: list[Path] = typer.Argument(..., help="images of the screen's marker target via a flat mirror, one "
                                                      "per mirror pose (3+)"),
        target: Path = typer.Option(..., "--target", help="screen target file (JSON): the screen's size and pitch "
                                                          "and the board it shows"),
        camera: Optional[Path] = typer.Option(None, "--camera", help="station file (or capture.json) whose camera "
                                                                     "block gives the intrinsics; default: --out's"),
        out: Path = typer.Option(Path("station.json"), "--out", help="station file to write or update")):
    """The screen's pose from a ChArUco or ArUco target on the screen, seen via a flat mirror."""
    import json as _json

    from . import calibrate as cal
    from ._validation import read_document

    spec = _guard(cal.load_screen_target, target)
    src = camera if camera is not None else out
    if not src.exists():
        _fail(f"{src}: --camera: no such file (give the station file with the calibrated camera)")
    doc = _guard(read_document, src)
    if not isinstance(doc, dict) or not isinstance(doc.get("camera"), dict):
        _fail(f"{src}: camera: missing; calibrate the camera first (defectkit calibrate camera)")
    cam = _guard(_camera_from, src, doc["camera"])
    for im in images:
        if not im.is_file():
            _fail(f"{im}: no such file")
    res = _guard(cal.calibrate_screen_markers, [str(i) for i in images], spec, cam)
    base = None
    if out.exists():
        base = (_json.loads(out.read_text(encoding="utf-8")) or {}).get("screen")
    _write_station(out, camera=doc["camera"] if camera is not None else None,
                   screen=res.screen_block(spec.screen, base))
    sr = res.std_rot_rad * 1e3
    typer.echo(f"screen pose from {len(res.used)} mirror poses ({res.n_points} corners"
               f"{', skipped ' + ', '.join(res.rejected) if res.rejected else ''}): reprojection RMS "
               f"{res.rms_px:.3f} px; 1-sigma t ± {', '.join(f'{v:.3f}' for v in res.std_t_mm)} mm, "
               f"rotation ± {', '.join(f'{v:.3f}' for v in sr)} mrad -> {out}")


def _camera_from(src, block):
    import pydantic

    from ._errors import InputError
    from ._validation import field_path
    from .capture import Camera

    try:
        return Camera.model_validate(block)
    except pydantic.ValidationError as exc:
        e = exc.errors()[0]
        raise InputError(str(src), "camera." + field_path(e["loc"]), e["msg"].removeprefix("Value error, ")) from None


@calibrate_app.command("screen-target")
def calibrate_screen_target_cmd(target: Path = typer.Argument(..., help="screen target file (JSON)"),
                                out: Path = typer.Option(..., "--out", help="PNG file to write: the image to show "
                                                                            "full-screen")):
    """The screen image of a marker target, to show full-screen for 'calibrate screen-markers'."""
    import cv2

    from . import calibrate as cal

    _check_out(out, suffix=".png")
    spec = _guard(cal.load_screen_target, target)
    img = _guard(cal.screen_target_image, spec)
    if not cv2.imwrite(str(out), img):
        _fail(f"{out}: --out: cannot be written")
    typer.echo(f"{img.shape[1]} x {img.shape[0]} px target image -> {out}")


@calibrate_app.command("prior")
def calibrate_prior_cmd(capture: Path = typer.Argument(..., help="capture of a flat reference part (calibrated screen)"),
                        out: Path = typer.Option(Path("station.json"), "--out", help="station FILE.json to write or update")):
    """The plane of a flat reference part, as the station's prior."""
    from . import calibrate as cal
    from . import io

    _check_out(out, suffix=".json")
    cap = _guard(io.read_capture, capture)
    prior = _guard(cal.reference_prior, cap)
    _write_station(out, prior=prior)
    typer.echo(f"prior plane through {[round(x, 3) for x in prior['point']]} mm -> {out}")


@calibrate_app.command("response")
def calibrate_response_cmd(capture: Path = typer.Argument(..., help="capture with uniform frames at several levels"),
                           out: Path = typer.Option(Path("station.json"), "--out", help="station FILE.json to write or update")):
    """The screen's response (displayed level -> radiance) from uniform frames."""
    from . import calibrate as cal
    from . import io

    _check_out(out, suffix=".json")
    cap = _guard(io.read_capture, capture)
    res = _guard(cal.calibrate_response, cap)
    screen = cap.meta.screen.model_dump(mode="json", exclude_none=True)
    screen["response"] = res.table
    screen["gamma"] = round(res.gamma, 4)
    _write_station(out, screen=screen, keep_screen=("R", "t"))
    typer.echo(f"response at {len(res.table)} levels (gamma fit {res.gamma:.3f}, RMS {res.gamma_rms:.4f}) -> {out}")


@station_app.command("apply")
def station_apply_cmd(station: Path = typer.Argument(..., help="station file"),
                      capture: Path = typer.Argument(..., help="capture folder"),
                      out: Path = typer.Option(..., "--out", help="new capture FOLDER (the input is not changed)")):
    """Write a copy of a capture whose camera, screen and prior come from a station file."""
    from . import calibrate as cal

    dest = _guard(cal.apply_station, station, capture, out)
    typer.echo(f"capture with the station's calibration -> {dest}")


def main(argv=None) -> None:
    """Entry point of the ``defectkit`` console script (exit status as documented above)."""
    app(args=argv, prog_name="defectkit")


if __name__ == "__main__":  # pragma: no cover
    main()
