"""docs/tutorial.md runs: its ```bash blocks, in order, from a fresh folder, exit 0 each."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "tutorial.md"


def bash_blocks(text: str) -> list[str]:
    return re.findall(r"^```bash\n(.*?)^```$", text, flags=re.S | re.M)


def test_tutorial_has_the_steps():
    blocks = bash_blocks(DOC.read_text(encoding="utf-8"))
    joined = "\n".join(blocks)
    for step in ("defectkit calibrate prior", "defectkit station apply", "defectkit synth --scene",
                 "defectkit teach", "defectkit inspect"):
        assert step in joined, step


@pytest.mark.slow
def test_tutorial_runs_from_a_fresh_folder(tmp_path):
    # The console script of the environment running the tests, first on PATH.
    env = dict(os.environ, PATH=str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", ""))
    env.pop("DEFECTKIT_DEBUG", None)
    outputs = []
    for k, block in enumerate(bash_blocks(DOC.read_text(encoding="utf-8"))):
        res = subprocess.run(["bash", "-euo", "pipefail", "-c", block], cwd=tmp_path, env=env, capture_output=True,
                             text=True, timeout=600)
        assert res.returncode == 0, f"block {k}:\n{block}\nstdout:\n{res.stdout}\nstderr:\n{res.stderr}"
        outputs.append(res.stdout + res.stderr)
    assert "prior plane through" in outputs[1]
    assert json.loads((tmp_path / "station.json").read_text())["prior"]["type"] == "plane"
    assert "teach 6/6" in outputs[4]            # plain progress lines: not a terminal
    assert (tmp_path / "model" / "model.json").is_file()
    good = json.loads((tmp_path / "new.verdict.json").read_text())
    assert good["verdict"] == "pass", good["reason"]
    bad = json.loads((tmp_path / "dented.verdict.json").read_text())
    assert bad["verdict"] == "fail", bad["reason"]
    assert any(d["zone"] == "visible centre" and d["severity"] == "reject" for d in bad["defects"])
    assert "new: pass" in outputs[5] and "dented: fail" in outputs[6]
    assert (tmp_path / "dented.html").stat().st_size > 1000
