"""benchmarks/paper/keypoints_seeds.py: the seeds' table (mean, std, the paired difference to GT-3D)."""


import pytest

from bench_loader import load_benchmark


@pytest.fixture(scope="module")
def seeds_bench():
    return load_benchmark("paper/keypoints_seeds")


def report(gt, sds):
    row = lambda p, a: {"pos_cm": p, "angle_deg": a, "success_rate": 0.5}  # noqa: E731
    return {"methods": {"GT-3D": row(*gt), "SDS": row(*sds)}, "mpc_steps": 30}


def test_seeds_are_summarised_with_the_paired_difference_to_gt3d(seeds_bench):
    per_seed = {0: report((1.0, 4.0), (1.5, 6.0)), 1: report((1.2, 3.0), (1.3, 5.0)), 2: report((1.1, 5.0), (1.4, 4.0))}
    out = seeds_bench.summarise(per_seed, ["GT-3D", "SDS"])
    assert out["SDS"]["pos_cm"]["mean"] == pytest.approx(1.4)
    assert out["SDS"]["angle_deg"]["std"] == pytest.approx(1.0)
    assert out["SDS"]["minus_gt3d_angle_deg"]["per_seed"] == [2.0, 2.0, -1.0]
    assert out["SDS"]["minus_gt3d_angle_deg"]["mean"] == pytest.approx(1.0)
    assert "minus_gt3d_pos_cm" not in out["GT-3D"]
    text = seeds_bench.markdown({"task": "top-down", "n_pairs": 200, "mpc_steps": 30, "seeds": [0, 1, 2],
                                 "methods": out, "train_s": {}})
    assert "| SDS | 3 | 1.40 ± 0.10 | 5.00 ± 1.00 |" in text and "1.19 / 3.88" in text


def test_one_seed_has_no_std(seeds_bench):
    out = seeds_bench.summarise({3: report((1.0, 4.0), (1.5, 6.0))}, ["GT-3D", "SDS"])
    assert out["SDS"]["pos_cm"]["std"] is None and out["SDS"]["minus_gt3d_pos_cm"]["mean"] == pytest.approx(0.5)
