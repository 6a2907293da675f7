"""Many captures: a folder of capture folders, in parallel and on Dask, one model load per
worker, every capture a verdict in the order given, the worst status as exit code."""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

import defectkit
from defectkit import batch
from defectkit.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    from defectkit.synth import Scene, render

    root = tmp_path_factory.mktemp("station")
    base = {"camera": {"width": 128, "height": 96, "field_mm": 36.0},
            "part": {"shape": "sphere", "radius_mm": 2000.0, "size_mm": [50.0, 38.0]},
            "textures": [{"type": "orange_peel", "amplitude_um": 0.1, "scale_mm": 1.2, "seed": 4}],
            "sensor": {"bit_depth": 8, "full_well_dn": 200.0, "read_noise_dn": 0.8}}
    dent = [{"type": "dent", "center_mm": [3.0, -2.0], "radius_mm": 1.5, "depth_um": 6.0}]
    for name, defects, seed in (("p1-good", [], 21), ("p2-dented", dent, 5), ("p3-good", [], 22)):
        defectkit.write_capture(root / name, render(Scene.model_validate(dict(base, defects=defects, seed=seed))).capture)
    broken = root / "p4-broken"
    shutil.copytree(root / "p1-good", broken)
    (broken / "capture.json").write_text("{ not json", encoding="utf-8")
    return root


def test_folder_gives_one_verdict_per_capture_in_order(station):
    paths = batch.capture_folders(station)
    assert [p.name for p in paths] == ["p1-good", "p2-dented", "p3-good", "p4-broken"]
    one = [v for _, v in batch.inspect_many(paths, workers=1)]
    two = [v for _, v in batch.inspect_many(paths, workers=2)]
    assert [v.verdict for v in one] == ["pass", "fail", "pass", "error"]
    assert [v.verdict for v in two] == [v.verdict for v in one]
    # Parallel workers judge exactly what one process judges.
    assert [v.score for v in two[:3]] == pytest.approx([v.score for v in one[:3]], rel=0, abs=1e-12)
    assert one[3].category == "input" and "capture.json" in one[3].reason
    assert batch.worst_exit_status(one) == 2 and batch.worst_exit_status(one[:3]) == 1
    assert batch.worst_exit_status(one[:1]) == 0


def test_cli_folder_writes_one_verdict_each_and_exits_with_the_worst(station, tmp_path):
    res = runner.invoke(app, ["inspect", str(station), "--json", str(tmp_path / "verdicts"), "--workers", "2"])
    assert res.exit_code == 2, res.output
    docs = {p.name: json.loads(p.read_text()) for p in (tmp_path / "verdicts").iterdir()}
    assert sorted(docs) == [f"{n}.verdict.json" for n in ("p1-good", "p2-dented", "p3-good", "p4-broken")]
    assert docs["p2-dented.verdict.json"]["verdict"] == "fail"
    assert docs["p4-broken.verdict.json"]["verdict"] == "error"


def test_cli_folder_refuses_single_capture_options(station, tmp_path):
    res = runner.invoke(app, ["inspect", str(station), "--report", str(tmp_path / "r.html")])
    assert res.exit_code == 2 and "--report" in res.output
    res = runner.invoke(app, ["inspect", str(tmp_path)])
    assert res.exit_code == 2 and "no capture folder" in res.output


@pytest.mark.slow
def test_folder_on_a_dask_local_cluster(station):
    distributed = pytest.importorskip("dask.distributed")
    paths = batch.capture_folders(station)[:3]
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        on_dask = [v for _, v in batch.inspect_many(paths, scheduler=client)]
    local = [v for _, v in batch.inspect_many(paths, workers=1)]
    assert [v.verdict for v in on_dask] == ["pass", "fail", "pass"]
    assert [v.score for v in on_dask] == pytest.approx([v.score for v in local], rel=0, abs=1e-12)
