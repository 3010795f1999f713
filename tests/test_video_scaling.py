"""The scaling study (benchmarks/paper/video_scaling.py, issue 42): every cell trained, measured and
planned with, end to end on a tiny dataset; a second invocation reruns nothing; the report from what
has finished; the dry run."""

import json
from pathlib import Path

import pytest

from bench_loader import load_benchmark
from vismpc.data.collect import collect

ROOT = Path(__file__).resolve().parents[1]
# the benchmark's scene (angled camera, two L-shapes, contacts) at 16x16, so a cell's SNA plans in it
TINY = ["--widths", "2x4,4x8", "--episodes", "2,all", "--steps", "2,4", "--tasks", "1", "--plans", "1",
        "--threads", "1", "--workers", "1",
        *[x for kv in ("model.height=16", "model.width=16", "model.horizon=3", "model.val_fraction=0.25",
                       "model.eval_windows=4", "model.foresight_windows=2", "train.batch_size=2",
                       "train.eval_every=2", "train.threads=1") for x in ("--set", kv)]]

pytestmark = pytest.mark.slow  # collects data, trains eight tiny models and plans with each


def load_script():
    return load_benchmark("paper/video_scaling")


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    d = tmp_path_factory.mktemp("scaling")
    collect("angled", d / "d.zarr", episodes=4, length=20, seed=0, progress=False,
            env_overrides={"height": 16, "width": 16, "depth": False, "objects": "l-shape", "n_objects": 2,
                           "placement": "contact"})
    args = [*TINY, "--data", str(d / "d.zarr"), "--runs", str(d / "runs"), "--out", str(d / "res"),
            "--plot", str(d / "plot.png")]
    bench = load_script()
    first = bench.main(args)
    return bench, args, d, first


def test_every_cell_is_trained_measured_and_planned_with(study):
    bench, _, d, res = study
    assert json.loads((d / "res.json").read_text())["cells"] == res["cells"]
    assert (d / "res.md").is_file() and (d / "plot.png").stat().st_size > 0
    names = {c.name for c in bench.parse_grid("2x4,4x8", "2,all", "2,4")}
    assert {r["name"] for r in res["cells"]} == names and len(names) == 8
    assert sorted(res["ran"]["trained"]) == sorted(names) and res["ran"]["episodes"] == 16
    for r in res["cells"]:
        assert r["status"] == "finished" and r["train_episodes"] in (2, 3)  # all: 3 of 4 train, 1 held out
        meta = json.loads((Path(r["checkpoint"]) / "meta.json").read_text())
        assert meta["training"]["steps"] == r["steps"] and r["train_time_s"] > 0 and r["steps_per_s"] > 0
        assert r["epochs"] > 0 and len(r["psnr_per_step"]) == 3 and r["compute"] == r["width"] ** 2 * r["steps"]
        assert r["foresight"], "the foresight metric needs held-out windows with ground truth"
        for m in r["foresight"].values():
            assert {"step5_px", "step10_px", "step15_px", "motion_ratio_step15"} <= m.keys()
        assert r["table1"]["n"] == 1 and {"success", "improvement_px", "final_dist_px"} <= r["table1"].keys()
        assert r["table2"]["n"] == 1 and {"success", "moved_improvement_px",
                                          "stationary_improvement_px"} <= r["table2"].keys()
        assert r["planning_success"] == (r["table1"]["success"] + r["table2"]["success"]) / 2
    assert res["budget"]["chosen"] is not None and set(res["budget"]["widths"]) == {"4", "8"}
    assert "planning_success" in res["trends"]["vs_compute"] and res["trends"]["vs_data"]["psnr_mean"]["pairs"] == 4
    assert res["machine"]["cpu"] and res["commit"]


def test_a_second_invocation_reruns_nothing(study):
    bench, args, d, first = study
    mtimes = {r["name"]: (Path(r["checkpoint"]) / "model.safetensors").stat().st_mtime_ns for r in first["cells"]}
    again = bench.main(args)
    assert again["ran"]["trained"] == [] and again["ran"]["episodes"] == 0
    assert {r["name"]: (Path(r["checkpoint"]) / "model.safetensors").stat().st_mtime_ns
            for r in again["cells"]} == mtimes
    assert [r["planning_success"] for r in again["cells"]] == [r["planning_success"] for r in first["cells"]]


def test_report_only_and_dry_run_train_nothing(study, capsys):
    bench, args, d, first = study
    wider = [*args, "--widths", "2x4,4x8,6x12"]  # a new width: pending, never trained by these two
    res = bench.main([*wider, "--report-only"])
    assert res["ran"]["trained"] == [] and res["ran"]["episodes"] == 0
    pending = [r for r in res["cells"] if r["status"] != "finished"]
    assert len(pending) == 4 and all(r["channels"] == [6, 12] for r in pending)
    assert bench.main([*wider, "--dry-run"]) is None
    out = capsys.readouterr().out
    assert "sna-6x12-ep2-2steps" in out and "12 cells; estimated" in out
    assert not (d / "runs" / "sna-6x12-ep2-2steps").exists()


def test_a_cell_folder_of_other_settings_is_one_clear_line(study):
    bench, args, d, _ = study
    with pytest.raises(SystemExit, match="holds a run of other settings .model.horizon differs"):
        bench.main([*args, "--set", "model.horizon=2", "--report-only"])
    with pytest.raises(SystemExit, match="--set model.channels is the grid's"):
        bench.main([*args, "--set", "model.channels=[2,2]"])
