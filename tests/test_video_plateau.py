"""benchmarks/paper/video_plateau.py (issue 42, part 3): the study's chosen configuration trained for
an epoch budget with a plateau stop, shipped when small, its curve reported; resumable by rerunning."""

import json
from pathlib import Path

import pytest

from bench_loader import load_benchmark
from vismpc.data.collect import collect

ROOT = Path(__file__).resolve().parents[1]
TINY = [x for kv in ("model.height=16", "model.width=16", "model.horizon=3", "model.val_fraction=0.25",
                     "model.eval_windows=4", "model.foresight_windows=2", "train.batch_size=2", "train.threads=1")
        for x in ("--set", kv)]


def load_script():
    return load_benchmark("paper/video_plateau")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("plateau")
    collect("angled", d / "d.zarr", episodes=4, length=20, seed=0, progress=False,
            env_overrides={"height": 16, "width": 16, "depth": False, "objects": "l-shape", "n_objects": 2,
                           "placement": "contact"})
    (d / "study.json").write_text(json.dumps({"budget": {"chosen": {"channels": [2, 4], "train_episodes": 2,
                                                                    "from_cell": "sna-2x4-ep2-4steps"}}}))
    return d


def args_for(d: Path, *extra: str) -> list[str]:
    return [*TINY, "--data", str(d / "d.zarr"), "--study", str(d / "study.json"), "--runs", str(d / "runs"),
            "--out", str(d / "res"), "--plot", str(d / "plot.png"), "--epochs", "3", "--eval-every", "2", *extra]


def test_the_studys_choice_trains_to_its_budget_or_plateau_ships_and_reports(data, capsys):
    bench = load_script()
    assert bench.main(args_for(data, "--dry-run")) is None
    assert "sna-2x4-ep2-4steps" in capsys.readouterr().out
    res = bench.main(args_for(data, "--ship", str(data / "assets" / "sna-plateau")))
    m = res["models"]["sna-plateau"]
    assert m["status"] == "finished" and m["channels"] == [2, 4] and m["train_episodes"] == 2
    meta = json.loads((data / "runs" / "sna-plateau" / "meta.json").read_text())["training"]
    assert meta["config"]["epochs"] == 3 and meta["config"]["patience"] == 5
    assert m["steps"] == meta["steps"] and (m["plateau"] or m["steps"] == meta["total_steps"])
    assert [c["step"] for c in m["curve"]] == [h["step"] for h in meta["history"]]
    assert all(c["psnr_mean"] is not None for c in m["curve"]) and m["machines"][0]["cpu"]
    assert (data / "assets" / "sna-plateau" / "model.safetensors").is_file() and m["shipped"]
    assert (data / "res.md").is_file() and (data / "plot.png").stat().st_size > 0
    # a second model merges beside the first; the first is not retrained (same folder, finished)
    mtime = (data / "runs" / "sna-plateau" / "model.safetensors").stat().st_mtime_ns
    res = bench.main(args_for(data, "--name", "dna-plateau", "--model", "dna", "--patience", "1"))
    assert set(res["models"]) == {"sna-plateau", "dna-plateau"}
    assert res["models"]["dna-plateau"]["status"] == "finished"
    bench.main(args_for(data, "--report-only"))
    assert (data / "runs" / "sna-plateau" / "model.safetensors").stat().st_mtime_ns == mtime


def test_bad_budgets_and_widths_are_one_line_errors(data):
    bench = load_script()
    with pytest.raises(SystemExit, match="--channels AxB"):
        bench.main(args_for(data, "--channels", "wide", "--dry-run"))
    with pytest.raises(SystemExit, match="--epochs and --eval-every"):
        bench.main(args_for(data, "--epochs", "0", "--dry-run"))
