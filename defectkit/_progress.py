"""Progress that shows in a terminal and in a log.

``tqdm(..., disable=None)`` draws a bar on a terminal and prints nothing otherwise, so a
batch job's log (CI, a cluster, ``defectkit train ... > train.log``) never learns how far a
long run has come. :func:`progress` draws tqdm's bar on a terminal and, when standard error
is not one, prints plain lines such as ``features 12/240 (5 %, 31 s)`` every ``every`` items
or ``interval_s`` seconds, and once at the end.
"""

from __future__ import annotations

import sys
import time

__all__ = ["progress", "Progress"]


def _is_tty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class Progress:
    """A counter with ``update(n=1)`` and ``close()``; also an iterator over ``iterable``.

    Parameters
    ----------
    iterable : iterable, optional
        What to iterate; ``total`` defaults to its length.
    total : int, optional
        The number of items.
    desc : str
        The word that starts each line (``"synth"``, ``"features"``).
    enable : bool or None
        ``False``: nothing. ``True`` or ``None``: a tqdm bar on a terminal, plain lines
        otherwise (``None`` is the default everywhere).
    every : int, optional
        Print a plain line every this many items (default: a tenth of ``total``).
    interval_s : float
        ...and at least this often while items complete.
    stream : file, optional
        Where to write (default: standard error).
    """

    def __init__(self, iterable=None, *, total=None, desc: str = "", unit: str = "it", enable=None,
                 every: int | None = None, interval_s: float = 10.0, stream=None):
        self.iterable = iterable
        if total is None and iterable is not None:
            try:
                total = len(iterable)
            except TypeError:
                total = None
        self.total, self.desc, self.unit = total, desc, unit
        self.stream = stream if stream is not None else sys.stderr
        self.n, self._bar = 0, None
        self.enabled = enable is not False
        self.every = max(1, every if every is not None else (total // 10 if total else 1))
        self.interval_s = interval_s
        self._t0 = self._last = time.monotonic()
        self._printed = -1
        if self.enabled and _is_tty(self.stream):
            try:
                from tqdm import tqdm       # not in the slim inline install: then plain lines
            except ImportError:
                pass
            else:
                self._bar = tqdm(total=total, desc=desc, unit=unit, file=self.stream)

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update()
        self.close()

    def update(self, n: int = 1) -> None:
        self.n += n
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(n)
            return
        now = time.monotonic()
        if self.n == self.total or self.n % self.every == 0 or now - self._last >= self.interval_s:
            self._line(now)

    def _line(self, now) -> None:
        if self._printed == self.n:
            return
        of = f"/{self.total}" if self.total else ""
        pct = f"{100 * self.n / self.total:.0f} %, " if self.total else ""
        print(f"{self.desc} {self.n}{of} ({pct}{now - self._t0:.0f} s)", file=self.stream, flush=True)
        self._printed, self._last = self.n, now

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.enabled and self.n and self._printed != self.n:
            self._line(time.monotonic())
        self.enabled = False


def progress(iterable=None, **kwargs) -> Progress:
    """:class:`Progress` over ``iterable`` (or a bare counter): a bar on a terminal, lines in a log."""
    return Progress(iterable, **kwargs)
