"""Helpers shared by the benchmark scripts (not part of the package)."""

import argparse
import time
from pathlib import Path

import numpy as np


def rate_cell(k: int, n: int) -> str:
    """A rate as the tables print it: ``k/n (n) [lo, hi]``, the exact (Clopper-Pearson) 95 %
    interval; ``-`` where nothing was counted."""
    from defectkit.classifiers.metrics import clopper_pearson

    if not n:
        return "-"
    lo, hi = clopper_pearson(int(k), int(n))
    return f"{k / n:.3f} ({n}) [{lo:.3f}, {hi:.3f}]"


def timed(fn, repeat=1):
    """Best wall time of ``repeat`` calls and the last result."""
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def add_plot_option(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--plots", type=Path, default=None,
                    help="folder for the PNG figures (printed as Markdown image links relative to the "
                         "working directory); none by default")


def figure(**kw):
    """A matplotlib figure on the Agg backend (benchmarks never need a display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(**kw)


def save(fig, plots, name, caption):
    """Write ``plots/name`` and print the Markdown link to it; nothing without ``--plots``."""
    import matplotlib.pyplot as plt

    if plots is None:
        plt.close(fig)
        return
    plots = Path(plots)
    plots.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(plots / name, dpi=100)
    plt.close(fig)
    print(f"\n![{caption}]({(plots / name).as_posix()})\n")


def pareto(points):
    """Indices of the (cost, error) points no other point beats on both, sorted by cost."""
    pts = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], np.inf
    for i in pts:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def loglog(ax):
    """Log axes labelled in plain numbers at 1, 2 and 5 of each decade (call after plotting)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    ax.set_xscale("log")
    ax.set_yscale("log")
    plain = FuncFormatter(lambda v, _: f"{v:g}")
    for axis, (lo, hi) in ((ax.xaxis, ax.get_xlim()), (ax.yaxis, ax.get_ylim())):
        axis.set_major_formatter(plain)
        if lo > 0 and hi / lo > 300:
            axis.set_minor_formatter(NullFormatter())     # many decades: the majors suffice
        else:
            axis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))
            axis.set_minor_formatter(plain)


def status_mb(key: str) -> float:
    """A ``/proc/self/status`` memory field (``VmRSS``, ``VmHWM``) in MB; NaN where absent."""
    with open("/proc/self/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith(key):
                return int(line.split()[1]) / 1024.0
    return float("nan")
