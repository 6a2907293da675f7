"""Inline latency per stage on a 1 MP, 48-frame capture, against the decode floor.

The capture (1024 x 1024, 8-step x 3 periods x 2 axes, 8-bit, a sphere with orange peel,
a 4 µm dent and a 1.5 µm deep, 0.15 mm wide, 7.2 mm long scratch 20 mm from it; the scene
is :func:`bench_scene`) is rendered with the exact mirror tracer in the run;
``defectkit.inspect`` runs with the shipped model where its card accepts the capture's
pixel footprint, and otherwise with a teach-in model fitted in the run on three good
captures of the same station (what a station at another scale does). Every size keeps the
1 MP capture's footprint, so the shipped model judges each. The floor is one pass reading
the stack into float32 and summing it, measured in the same run. Each table says how many
defect regions lie on the dent, how many on the scratch and how many off both (false calls).

The table ends with two refusals of the same capture for its scale (the model's card moved
to 4-5x the capture's pixel footprint): the whole ``inspect`` call without a part mask
(read checks, the capture's SHA-256, the scale check) and with the part given (the scale
check refuses first; the part's health, which the refusal reports, is then measured from
a lattice of at most 16384 part pixels of the finest period's frames).

A second table times the same capture with its radiometry stripped and 12 dark 24 px
blocks that do not decode (issue 17's harder case), against its own float32 floor.

``--child-size 2236`` adds issue 17's 5 MP row: the same scene at 2236 x 2236 (5.0 MP, 48
8-bit frames) inspected in a child process after a 256 px warm-up, with its time per stage
and the peak resident memory of one inspection (Linux ``VmHWM``, reset once the
capture's frames are in memory, the truth's rendered fields dropped) next to the RSS
before it; ``--child-only`` prints only that. Above 1 MP the render traces blocks of rows
(:func:`_render`): the 5 MP capture renders in some 12 min on two shared cores (390 s CPU).

Run: ``python benchmarks/bench_inspect.py [--size 1024] [--repeat 3] [--plots DIR] [--cache DIR]
[--child-size 2236] [--child-only]``.
``--cache DIR`` writes each rendered capture there (``bench_inspect_<size>_<scene hash>``,
capture format, truth included) on the first run and reads it back on later ones:
rendering the 1 MP capture takes some 40-70 s of a run whose inspections take a few.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from _common import add_plot_option, figure, save, status_mb, timed  # noqa: E402  (benchmarks/ is the script's folder)

import defectkit
from defectkit.synth import Scene, render


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cache", type=Path, default=None,
                    help="folder to keep the rendered capture in between runs (written once, then read)")
    ap.add_argument("--child-size", type=int, nargs="*", default=[],
                    help="also inspect an N x N capture of the same scene in a child process: time per stage "
                         "and the child's peak RSS (2236: 5.0 MP; needs Linux /proc)")
    ap.add_argument("--child-only", action="store_true", help="only the --child-size tables")
    ap.add_argument("--rss-child", type=int, default=None, help=argparse.SUPPRESS)
    add_plot_option(ap)
    args = ap.parse_args(argv)
    if args.rss_child is not None:
        print(json.dumps(_rss_child(args.rss_child, args.cache, args.repeat)))
        return
    if not args.child_only:
        _main_tables(args)
    for m in args.child_size:
        _child_table(m, args.cache, args.repeat)


def _main_tables(args):
    n = args.size
    base = bench_scene(n)
    t0 = time.perf_counter()
    cap, source = _capture(base, args.cache, n)
    t_render = time.perf_counter() - t0
    model, model_note = _model_for(cap, base)
    assert cap.frames.shape == (48, n, n)
    floor, _ = timed(lambda: np.sum(cap.frames, axis=0, dtype=np.float32), args.repeat)
    floor_copy, _ = timed(lambda: cap.frames.astype(np.float32).sum(axis=0), args.repeat)
    defectkit.inspect(cap, model=model)    # warm-up: first-call costs are not inline latency
    runs, cpu = _timed_runs(cap, model, args.repeat)
    best = min(runs, key=lambda v: v.timing_ms["total"])
    print(f"# bench_inspect: {n} x {n}, 48 frames, {model_note} (capture {source} in {t_render:.1f} s)\n")
    counts = _on_truth(best, cap)
    print(f"verdict: {best.verdict}; {len(best.defects)} defect region(s): {_truth_line(counts)}"
          + (f" ({best.reason})" if best.verdict == "error" else "") + "\n")
    print("| stage | time (ms) | ratio to the floor |")
    print("|---|---|---|")
    print(f"| floor: `np.sum(stack, axis=0, dtype=float32)` | {floor * 1e3:.1f} | 1.0 |")
    print(f"| floor with a float32 copy of the stack | {floor_copy * 1e3:.1f} | {floor_copy / floor:.1f} |")
    for k, v in best.timing_ms.items():
        print(f"| {k} | {v:.1f} | {v / 1e3 / floor:.1f} |")
    refusals = _refusal_rows(cap, model, best.extras.get("part"), max(args.repeat, 10))
    for label, t in refusals:
        print(f"| {label} | {t * 1e3:.1f} | {t / floor:.1f} |")
    stages = [k for k in best.timing_ms if k != "total"]
    top = sorted(stages, key=lambda k: -best.timing_ms[k])[:2]
    print(f"\nAt {n} x {n} the two costliest stages are {top[0]} ({best.timing_ms[top[0]] / 1e3:.2f} s) and "
          f"{top[1]} ({best.timing_ms[top[1]] / 1e3:.2f} s); the whole inspection is "
          f"{best.timing_ms['total'] / 1e3 / floor_copy:.0f}x reading the stack into float32 and summing it. "
          f"The capture has a 4 µm dent and a 1.5 µm scratch; {counts['off']} region(s) off both are false calls"
          + (" of a few-part teach-in (see `defectkit teach`'s resolvable false-call rate): this benchmark "
             "measures the chain's cost, `bench_model.py` the shipped model's quality." if "teach-in" in model_note
             else ".")
          + f" The process's CPU time per call (all threads), min of {args.repeat}: {cpu * 1e3:.0f} ms.")
    _hard_run(cap, model, floor_copy, args.repeat)
    fig, ax = figure(figsize=(5.5, 3.2))
    ax.barh(stages, [best.timing_ms[k] / (floor_copy * 1e3) for k in stages])
    ax.set_xlabel("time per stage / float32 convert-and-sum of the stack (same run)")
    ax.set_title(f"inline inspection, {n} x {n}, 48 frames", fontsize=9)
    save(fig, args.plots, "inline-stages.png", "inline latency per stage")


def bench_scene(n: int) -> dict:
    """The bench scene at ``n`` x ``n`` pixels: a sphere with orange peel, a 4 µm dent and a
    1.5 µm deep, 0.15 mm wide, 7.2 mm long scratch 20 mm away from it.

    Every size keeps the 1 MP capture's pixel footprint (the camera's field and the part grow
    with ``n``), so the shipped model judges each; above 1 MP the screen is a 3840 x 2160
    one at the same 0.2 mm pitch, which the larger field's reflection needs to stay covered.
    """
    k = n / 1024
    return {
        "camera": {"width": n, "height": n, "field_mm": 60.0 * k},
        "part": {"shape": "sphere", "radius_mm": 2500.0, "size_mm": [80.0 * k, 80.0 * k]},
        "screen": {"size_px": [2560, 1440] if n <= 1024 else [3840, 2160], "pitch_mm": [0.2, 0.2]},
        "textures": [{"type": "orange_peel", "amplitude_um": 0.1, "scale_mm": 1.2, "seed": 1}],
        "defects": [{"type": "dent", "center_mm": [5.0, 4.0], "radius_mm": 1.5, "depth_um": 4.0},
                    {"type": "scratch", "start_mm": [-16.0, -8.0], "end_mm": [-10.0, -12.0], "width_mm": 0.15,
                     "depth_um": 1.5}],
        "sequence": {"periods_px": [4096, 512, 64], "steps": 8, "uniform": False},
        "supersample": 1, "seed": 2}


def _scene_key(base) -> str:
    import hashlib
    import json

    return hashlib.sha256(json.dumps(base, sort_keys=True).encode()).hexdigest()[:8]


def _capture(base, cache, n):
    """The bench capture and how it was obtained: rendered, or read from ``cache`` (where
    a first run with the option wrote it)."""
    if cache is not None:
        folder = Path(cache) / f"bench_inspect_{n}_{_scene_key(base)}"     # a changed scene renders anew
        if (folder / "capture.json").exists():
            return defectkit.read_capture(folder), f"read from {folder}"
    cap = _render(base, n)
    if cache is None:
        return cap, "rendered"
    defectkit.write_capture(folder, cap, overwrite=True)
    return cap, f"rendered (and written to {folder})"


def _render(base, n):
    """``render`` of the scene; above 1 MP with the mirror trace run in blocks of 128 rows
    (:func:`_trace_in_row_blocks`).

    The trace's Newton iteration stops when its worst ray has converged (or after 60
    steps): a whole-frame render of the 5 MP scene was still tracing when stopped after
    48 min (21 of them CPU, on two shared cores), where a lattice of every 4th pixel's
    rays converged in 5 steps (some 18 s CPU a step at 5 MP). The same rays and the same iteration per ray; where a whole frame stops at
    the same step (the 256 px scene) the trace is its bit for bit, and elsewhere it differs
    by the steps the frame took past a block's convergence (relative step < 1e-15). At
    1 MP and below the whole frame, as before.
    """
    if n <= 1024:
        return render(Scene.model_validate(base)).capture
    import defectkit.synth.rendering as rendering
    from defectkit.synth.mirror import trace_mirror

    rendering.trace_mirror = _trace_in_row_blocks
    try:
        return rendering.render(Scene.model_validate(base)).capture
    finally:
        rendering.trace_mirror = trace_mirror


def _trace_in_row_blocks(camera, screen, frame, surface, *, pixels=None, extent_mm=None, iterations=60, rows=128):
    """``synth.mirror.trace_mirror`` of every pixel, ``rows`` image rows at a time (each
    block's sight rays given as ``pixels``); a call with ``pixels`` goes through as is.
    At 256 px its trace is the whole frame's bit for bit (tests/test_bench_inspect_truth.py)."""
    from defectkit.synth.mirror import Trace, trace_mirror

    if pixels is not None:
        return trace_mirror(camera, screen, frame, surface, pixels=pixels, extent_mm=extent_mm, iterations=iterations)
    H, W = camera.height, camera.width
    out = None
    for r0 in range(0, H, rows):
        v, u = np.mgrid[r0:min(H, r0 + rows), 0:W].astype(np.float64)
        t = trace_mirror(camera, screen, frame, surface, pixels=np.stack([u, v], -1), extent_mm=extent_mm,
                         iterations=iterations)
        if out is None:
            out = {k: np.empty((H, W) + getattr(t, k).shape[2:]) for k in ("screen_xy", "normal", "position")}
        for k in out:
            out[k][r0:r0 + rows] = getattr(t, k)
    return Trace(**out)


def _timed_runs(cap, model, repeat):
    """``repeat`` inspections and the least process CPU time (every thread's) of one."""
    runs, cpu = [], float("inf")
    for _ in range(repeat):
        c0 = time.process_time()
        runs.append(defectkit.inspect(cap, model=model))
        cpu = min(cpu, time.process_time() - c0)
    return runs, cpu


def _refusal_rows(cap, model, part, repeat):
    """Whole ``inspect`` calls (min of ``repeat``) of the capture refused for its scale: the
    run's model with its card's ``pixel_mm`` moved to a fifth to a quarter of this capture's footprint, so
    ``checks.check_scale`` refuses before anything is decoded; without a part mask, and
    with the decoded part given as ``part_mask`` (the part's health is then measured from
    the frames before the refusal, so the verdict reports it)."""
    import dataclasses

    from defectkit.checks import prior_footprint_mm

    fp = prior_footprint_mm(cap)
    # Fitted at a fifth to a quarter of this footprint: the capture is too coarse for it
    # (a finer one a canonical-grid model would judge, averaged onto its grid).
    far = dataclasses.replace(model, card=model.card.model_copy(update={"pixel_mm": (fp / 5, fp / 4)}))
    rows = []
    cases = [("refused capture (scale), no part mask: `inspect` whole call", {})]
    if part is not None:
        cases.append(("refused capture (scale), part mask given (its health from the frames)", {"part_mask": part}))
    for label, kw in cases:
        defectkit.inspect(cap, model=far, **kw)
        t, v = timed(lambda: defectkit.inspect(cap, model=far, **kw), repeat)
        assert v.verdict == "error" and v.category == "model", v.reason
        rows.append((label, t))
    return rows


def _without_radiometry_with_holes(cap, n_blocks: int = 12, block: int = 24, seed: int = 7):
    """The same capture as a station that states no radiometry, with dark blocks (dust,
    scatter) that do not decode: the harder inline case of issue 17."""
    rng = np.random.default_rng(seed)
    frames = cap.frames.copy()
    H, W = frames.shape[1:]
    for _ in range(n_blocks):
        v0, u0 = int(rng.integers(0, H - block)), int(rng.integers(0, W - block))
        frames[:, v0:v0 + block, u0:u0 + block] = 0
    cam = cap.meta.camera.model_copy(update={"radiometry": None})
    return type(cap)(frames=frames, meta=cap.meta.model_copy(update={"camera": cam}), truth=cap.truth, path=None)


def _hard_run(cap, model, floor_ref, repeat):
    """Per-stage table of the capture without stated radiometry and with holes; its own
    float32 floor (``frames.astype(np.float32).sum(axis=0)``, min of 5) in the same run."""
    hard = _without_radiometry_with_holes(cap)
    floor, _ = timed(lambda: hard.frames.astype(np.float32).sum(axis=0), 5)
    defectkit.inspect(hard, model=model)
    runs, cpu = _timed_runs(hard, model, repeat)
    best = min(runs, key=lambda v: v.timing_ms["total"])
    counts = _on_truth(best, hard)
    u = best.provenance.get("unjudged") or {}
    print(f"\n## Without stated radiometry, 12 undecodable 24 px blocks\n\nverdict: {best.verdict}; "
          f"{len(best.defects)} defect region(s): {_truth_line(counts)}" + (f" ({best.reason})" if best.verdict == "error" else "")
          + f"; judged {best.judged_fraction:.5f} of the part, {u.get('no_signal_areas')} area(s) without signal "
          "unjudged\n")
    print("| stage | time (ms) | ratio to the float32 floor |")
    print("|---|---|---|")
    print(f"| floor: `frames.astype(np.float32).sum(axis=0)`, min of 5 | {floor * 1e3:.1f} | 1.0 |")
    for k, v in best.timing_ms.items():
        print(f"| {k} | {v:.1f} | {v / 1e3 / floor:.1f} |")
    print(f"\nThe whole inspection is {best.timing_ms['total'] / 1e3 / floor:.0f}x the float32 floor of this run "
          f"(normals refinement: {best.provenance.get('normals', {}).get('refinement')}); the process's CPU time "
          f"per call (all threads), min of {repeat}: {cpu * 1e3:.0f} ms.")


def _on_truth(verdict, cap):
    """Regions per rendered defect: ``{"dent": k, "scratch": k, ...}`` (a region counts for
    the defect whose mask, dilated by 3 px, holds its centroid; the first in the truth's list
    where two do) and ``"off"``, the false calls (regions off every defect). The keys are the
    truth's defect types, numbered where a type repeats."""
    from scipy.ndimage import binary_dilation

    labels = cap.truth.defect_mask
    names = _defect_names(cap)
    near = [binary_dilation(labels == k + 1, iterations=3) for k in range(len(names))]
    counts = dict.fromkeys(names, 0) | {"off": 0}
    for d in verdict.defects:
        u, v = (int(round(c)) for c in d["centroid_px"])
        v, u = min(max(v, 0), labels.shape[0] - 1), min(max(u, 0), labels.shape[1] - 1)
        on = [name for name, m in zip(names, near) if m[v, u]]
        counts[on[0] if on else "off"] += 1
    return counts


def _defect_names(cap):
    types = [str(d.get("type", "defect")) for d in cap.truth.defects]
    return [t if types.count(t) == 1 else f"{t} {types[:i + 1].count(t)}" for i, t in enumerate(types)]


def _truth_line(counts):
    """``1 region on the dent, 1 on the scratch, 0 false calls (off both)``."""
    names = [k for k in counts if k != "off"]
    parts = [f"{counts[k]} on the {k}" for k in names]
    return ", ".join(parts) + f", {counts['off']} false call(s) (off {'both' if len(names) == 2 else 'all'})"


def _rss_child(n, cache, repeat):
    """In its own process: inspect the ``n`` x ``n`` bench capture (from ``cache`` when it
    is there, else rendered) after a warm-up on a 256 px one; the peak resident memory of
    one inspection (``VmHWM`` reset to the current RSS, the capture's frames in memory),
    the RSS before it, and per-stage times."""
    import dataclasses
    import gc

    from defectkit.classifiers import default_model_dir, load

    model = load(default_model_dir())
    small, _ = _capture(bench_scene(256), cache, 256)
    defectkit.inspect(small, model=model)              # kernels compiled or loaded, ONNX session built
    del small
    t0 = time.perf_counter()
    cap, source = _capture(bench_scene(n), cache, n)
    t_read = time.perf_counter() - t0
    # What a station holds when a capture comes in: its frames. The truth's rendered
    # screen points, normals and surface points (some 320 MB at 5 MP) are dropped; its
    # defect mask stays for the tally. Freed heap goes back to the system (malloc_trim)
    # so that the RSS before the inspection is what is live.
    empty = np.zeros((0,))
    cap = dataclasses.replace(cap, truth=dataclasses.replace(cap.truth, screen_xy=empty, normal=empty, position=empty))
    gc.collect()
    _trim()
    base_mb = status_mb("VmRSS")
    with open("/proc/self/clear_refs", "w", encoding="ascii") as fh:
        fh.write("5")                                  # the peak (VmHWM) from the current RSS on
    after_read_mb = base_mb
    # The peak of one inspection; then the timed ones, each verdict dropped
    # before the next (a verdict holds its decode, normals and maps: kept, three 5 MP
    # verdicts would be the peak).
    first = _summary(defectkit.inspect(cap, model=model), cap)
    peak_mb = status_mb("VmHWM")
    best, cpu = first, float("inf")
    for _ in range(repeat):
        c0 = time.process_time()
        v = _summary(defectkit.inspect(cap, model=model), cap)
        cpu = min(cpu, time.process_time() - c0)
        best = v if v["timing_ms"]["total"] < best["timing_ms"]["total"] else best
    return {"n": n, "source": source, "read_s": t_read, "stack_mb": cap.frames.nbytes / 2 ** 20,
            "dtype": str(cap.frames.dtype), "frames": int(cap.frames.shape[0]),
            "radiometry": cap.meta.camera.radiometry is not None, "base_mb": base_mb,
            "after_read_mb": after_read_mb, "peak_mb": peak_mb, "first_ms": first["timing_ms"]["total"],
            "cpu_s": cpu, **best}


def _trim():
    """glibc's ``malloc_trim(0)`` where there is one (freed heap back to the system)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _summary(verdict, cap) -> dict:
    """What the 5 MP row prints of a verdict (the verdict itself, with its arrays, dropped)."""
    return {"timing_ms": verdict.timing_ms, "verdict": verdict.verdict, "reason": verdict.reason,
            "regions": len(verdict.defects), "counts": _on_truth(verdict, cap),
            "footprint_mm": verdict.provenance.get("pixel_footprint_mm")}


def _child_table(n, cache, repeat):
    """:func:`_rss_child` in a fresh interpreter, printed as a table."""
    if not Path("/proc/self/clear_refs").exists():
        print(f"\n(no /proc: the {n} x {n} row needs Linux)")
        return
    cmd = [sys.executable, __file__, "--rss-child", str(n), "--repeat", str(repeat)]
    if cache is not None:
        cmd += ["--cache", str(cache)]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - t0
    r = json.loads(out.stdout.strip().splitlines()[-1])
    mp = n * n / 1e6
    print(f"\n## {n} x {n} ({mp:.1f} MP) in its own process\n\n{r['frames']} frames, {r['dtype']}, "
          f"radiometry {'stated' if r['radiometry'] else 'not stated'}, {r['footprint_mm']} mm per pixel, "
          f"the shipped model; capture {r['source']} ({r['read_s']:.1f} s; the child's whole run {wall:.0f} s). "
          f"verdict: {r['verdict']}; {r['regions']} defect region(s): {_truth_line(r['counts'])}\n")
    print("| stage | time (ms) |")
    print("|---|---|")
    for k, v in r["timing_ms"].items():
        print(f"| {k} | {v:.1f} |")
    print(f"\nPeak RSS of the child while inspecting the capture once: {r['peak_mb']:.0f} MB, "
          f"{r['peak_mb'] - r['base_mb']:.0f} MB above its {r['base_mb']:.0f} MB before the inspection (imports, a "
          f"256 px warm-up and the {r['stack_mb']:.0f} MB stack in memory; the truth's rendered fields dropped, freed "
          f"heap trimmed); {r['peak_mb'] - r['base_mb'] + r['stack_mb']:.0f} MB for the stack and the inspection. "
          "The inspection's total is "
          f"{r['timing_ms']['total'] / 1e3 / mp:.2f} s per megapixel (best of {repeat}; the first, the peak's, "
          f"{r['first_ms'] / 1e3:.1f} s); the process's CPU time "
          f"per call (all threads), min of {repeat}: {r['cpu_s'] * 1e3:.0f} ms.")


def _model_for(cap, base):
    """The shipped model if its scale fits this capture, else a teach-in at this scale."""
    import shutil
    import tempfile

    from defectkit.checks import accepted_pixel_mm, prior_footprint_mm
    from defectkit.classifiers import default_model_dir, load
    from defectkit.classifiers.training import teach

    shipped = load(default_model_dir())
    fp = prior_footprint_mm(cap)
    lo, hi = accepted_pixel_mm(shipped.card.pixel_mm, shipped.card.feature_spec.get("grid_mm")) \
        if shipped.card.pixel_mm else (fp, fp)
    if lo <= fp <= hi:          # the range inspection judges (checks.check_scale)
        return shipped, f"shipped model ({fp:.3f} mm per pixel)"
    tmp = Path(tempfile.mkdtemp())
    try:
        paths = []
        for i in range(3):
            good = dict(base, defects=[], seed=10 + i,
                        textures=[dict(base["textures"][0], seed=10 + i)])
            paths.append(defectkit.write_capture(tmp / f"good{i}", render(Scene.model_validate(good)).capture))
        t0 = time.perf_counter()
        model = load(teach(paths, tmp / "model"))
        took = time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return model, (f"teach-in model from 3 good captures ({fp:.3f} mm per pixel is outside the shipped model's "
                   f"{lo:.2f}-{hi:.2f}; teach-in took {took:.0f} s)")


if __name__ == "__main__":
    main()
