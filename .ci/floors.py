"""Print pyproject's declared floors as exact pins (``name==floor``), one a line.

.ci/run's minimum-versions stage installs exactly this list, so the floors it tests are
the ones pyproject.toml declares and cannot drift from them. Every dependency must have a
``>=`` floor: one without fails here.

    python3 .ci/floors.py [--extra test] [--skip mitsuba] > floors.txt
"""

from __future__ import annotations

import argparse
import re
import sys
import tomllib
from pathlib import Path

_REQ = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(\[[^\]]*\])?\s*(.*?)\s*(;.*)?$")


def floor_pin(req: str) -> tuple[str, str]:
    """``'dask[distributed]>=2024.1'`` -> ``('dask', 'dask[distributed]==2024.1')``."""
    m = _REQ.match(req)
    if not m:
        raise SystemExit(f"floors: cannot parse requirement {req!r}")
    name, extras, spec, marker = m.group(1), m.group(2) or "", m.group(3), m.group(4) or ""
    lows = [s.strip()[2:].strip() for s in spec.split(",") if s.strip().startswith(">=")]
    if len(lows) != 1:
        raise SystemExit(f"floors: {req!r} has no single '>=' floor")
    return name.lower().replace("_", "-"), f"{name}{extras}=={lows[0]}{(' ' + marker) if marker else ''}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pyproject", default=str(Path(__file__).resolve().parents[1] / "pyproject.toml"))
    ap.add_argument("--extra", action="append", default=[], help="add this extra's floors too")
    ap.add_argument("--skip", action="append", default=[], help="leave this package out")
    a = ap.parse_args(argv)
    proj = tomllib.loads(Path(a.pyproject).read_text(encoding="utf-8"))["project"]
    reqs = list(proj["dependencies"])
    for e in a.extra:
        reqs += proj["optional-dependencies"][e]
    skip = {s.lower().replace("_", "-") for s in a.skip}
    seen: dict[str, str] = {}
    for r in reqs:
        name, pin = floor_pin(r)
        if name in skip:
            continue
        if name in seen and seen[name].split("==")[1] != pin.split("==")[1]:
            raise SystemExit(f"floors: {name} has two different floors: {seen[name]} and {pin}")
        seen.setdefault(name, pin)
    sys.stdout.write("".join(p + "\n" for p in seen.values()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
