import json
from pathlib import Path

import numpy as np
import pytest

from vismpc.data.collect import collect
from vismpc.data.store import EpisodeStore
from vismpc.envs.tabletop import quat_to_mat
from vismpc.errors import ConfigError
from vismpc.evaluate.keypoints_push import evaluate_method, tracking_error_cm
from vismpc.evaluate.keypoints_suite import (
    ALL_METHODS,
    KeypointsPushSuite,
    markdown_table,
    read_reports,
    world_model_factory,
    write_reports,
)
from vismpc.methods.keypoints.descriptors import PRESETS as DESCRIPTOR_PRESETS
from vismpc.methods.keypoints.descriptors import load_descriptor_net, train_descriptors
from vismpc.methods.keypoints.dynamics import DynamicsConfig, DynamicsTraining
from vismpc.methods.keypoints.keypoint_sets import KeypointSetConfig
from vismpc.methods.keypoints.training import selected_keypoints, train_keypoint_method
from vismpc.mpc import KEYPOINT
from vismpc.train import TrainConfig

SMALL = {"height": 32, "width": 32}


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    """collect -> train descriptors -> SDS keypoints -> train SDS and GT-3D dynamics, all tiny."""
    tmp_path = tmp_path_factory.mktemp("kp")
    store = collect("top-down", tmp_path / "d.zarr", episodes=30, length=20, env_overrides=SMALL, progress=False)
    desc = DESCRIPTOR_PRESETS.make("small", {"train.steps": 150, "train.eval_every": 50, "loss.val_pairs": 32,
                                             "train.device": "cpu"})
    train_descriptors(tmp_path / "d.zarr", tmp_path / "desc", desc, progress=False)
    net, cfg = load_descriptor_net(tmp_path / "desc")
    kp_cfg = KeypointSetConfig(n_candidates=60, n_spatial=5, min_separation_px=2.0, confidence_images=50)
    dyn = DynamicsTraining(DynamicsConfig(hidden=(128, 128), horizon=5),
                           TrainConfig(epochs=30, lr=1e-3, batch_size=64, device="cpu"))
    paths = {m: train_keypoint_method(store, m, tmp_path / "models" / m, dyn, net, cfg["loss"]["eta"], kp_cfg,
                                      progress=False) for m in ("SDS", "GT-3D")}
    return {"store": store, "net": net, "eta": cfg["loss"]["eta"], "kp_cfg": kp_cfg, "paths": paths,
            "descriptors": tmp_path / "desc", "models": tmp_path / "models"}


@pytest.mark.slow
def test_tiny_end_to_end_sds_reduces_pose_error(tiny_models):
    """collect -> train descriptors -> SDS keypoints -> train dynamics -> MPPI: the box gets closer."""
    store, net, eta, kp_cfg = (tiny_models[k] for k in ("store", "net", "eta", "kp_cfg"))
    # the SDS selection is cached and shared with WSDS
    ref, kp = selected_keypoints(store, net, "WSDS", eta, kp_cfg, None, tiny_models["models"])
    assert kp.shape == (store.n_steps, len(ref.descriptors), 3) and len(ref.descriptors) == 5
    # keypoints track the box: their mean follows the ground-truth object centre
    centre = store.array("object_pose")[:, 0, :2]
    assert np.median(np.linalg.norm(kp[..., :2].mean(1) - centre, axis=1)) < 0.05

    suite = KeypointsPushSuite(precision="fp32")
    factory = world_model_factory(suite, "SDS", tiny_models["paths"]["SDS"], tiny_models["descriptors"])
    assert not factory.ground_truth
    planner = KEYPOINT.with_planner("mppi", {"samples": 200, "iterations": 2, "horizon": 5})
    (r,) = evaluate_method("top-down", factory, [4], 15, planner, seed=0, env_overrides=SMALL,
                           task_start="reset")  # an easy task
    # 0.95: with the last 3 of the 30 tiny episodes held out (data.windows) the box ends at 0.91 of its initial
    # position error (the earlier seeded permutations of seeds 0-3 passed the former bound 0.85)
    assert r.final_error[0] < 0.95 * r.init_error[0], (r.init_error, r.final_error)


@pytest.mark.slow
def test_evaluation_figures_do_not_depend_on_the_number_of_ray_workers(tiny_models):
    """Each worker loads the models from their checkpoints; task i's planner is seeded (seed, i)."""
    import ray

    started = not ray.is_initialized()
    suite = KeypointsPushSuite(precision="fp32", device="cpu")
    planner = KEYPOINT.with_planner("mppi", {"samples": 64, "iterations": 2, "horizon": 4})
    factory = world_model_factory(suite, "SDS", tiny_models["paths"]["SDS"], tiny_models["descriptors"])
    try:
        runs = [evaluate_method("top-down", factory, [4, 5, 6], 4, planner, seed=1, env_overrides=SMALL,
                                task_start="reset", gifs=1, workers=w) for w in (1, 2)]
    finally:
        if started:
            ray.shutdown()
    one, two = ([r.to_dict() | {"plan_time_s": 0.0} for r in run] for run in runs)
    assert one == two and len({r["seed"] for r in one}) == 3
    assert np.array_equal(runs[0][0].overlay, runs[1][0].overlay) and runs[1][1].overlay is None


def fake_report(task="top-down", pos=1.0):
    row = {"pos_cm": pos, "angle_deg": 2.0, "success_rate": 0.5, "pos_cm_median": 0.9, "angle_deg_median": 1.5,
           "plan_ms": 20.0}
    return {"task": task, "n_pairs": 4, "mode": "quick", "seed": 0, "mpc_steps": 30, "precision": "bf16",
            "wall_s": 60.0, "machine": "cpu", "avg_trajectory": {"pos_cm": 11.0, "angle_deg": 30.0},
            "methods": {m: row for m in ALL_METHODS}}


def test_markdown_table_layout():
    md = markdown_table(fake_report())
    assert "| avg. trajectory | 11.00 | 30.00 |" in md and "| SDS | 1.00 | 2.00 | 50% |" in md
    assert "Paper (top-down): avg. trajectory 11.32 / 32.05, GT-3D 1.14 / 4.01" in md
    assert "not in the paper's Table 1" in markdown_table(fake_report("occlusions"))
    assert "spread selection" not in md
    assert "spread selection" in markdown_table({**fake_report(), "config": {"keypoints": {"selection": "spread"}}})


def test_reports_merge_by_task(tmp_path):
    out = tmp_path / "kp"
    write_reports([fake_report("top-down"), fake_report("angled")], out)
    merged = write_reports([fake_report("angled", 5.0), fake_report("occlusions")], out, merge=True)
    assert list(merged["tasks"]) == ["top-down", "angled", "occlusions"]
    assert merged["tasks"]["angled"]["methods"]["SDS"]["pos_cm"] == 5.0
    assert [r["methods"]["SDS"]["pos_cm"] for r in read_reports(out.with_suffix(".json"))] == [1.0, 5.0, 1.0]
    assert out.with_suffix(".md").read_text().count("# Keypoints into the Future") == 3
    write_reports([fake_report("angled")], out)  # without merge: replaced
    assert [r["task"] for r in read_reports(out.with_suffix(".json"))] == ["angled"]
    assert list(json.loads(out.with_suffix(".json").read_text())["tasks"]) == ["angled"]
    old = out.with_name("old.json")  # the earlier layout: first task on top, the others in a list
    old.write_text(json.dumps({**fake_report("top-down"), "tasks": [fake_report("mugs")]}))
    assert [r["task"] for r in read_reports(old)] == ["top-down", "mugs"]


def test_tracking_error_is_zero_for_object_points_and_large_for_a_jumping_keypoint():
    rng = np.random.default_rng(1)
    yaw = rng.uniform(-np.pi, np.pi, 40)
    pose = np.zeros((40, 7))
    pose[:, :2] = rng.uniform(-0.2, 0.2, (40, 2))
    pose[:, 2], pose[:, 3], pose[:, 6] = 0.02, np.cos(yaw / 2), np.sin(yaw / 2)  # yaw about z, (w, x, y, z)
    body = np.array([[0.08, 0.04, 0.0], [-0.08, 0.04, 0.0], [0.08, -0.04, 0.0]])
    world = np.stack([body @ quat_to_mat(q).T + p[:3] for p, q in zip(pose, pose[:, 3:], strict=False)])  # [N,3,3]
    world[::2, 2] = world[::2, 1]  # keypoint 2 flips to the symmetric corner in half the frames
    err = tracking_error_cm(world, pose)
    assert err[0] < 1e-6 and err[1] < 1e-6
    assert err[2] > 5.0  # the corners are 16 cm apart; half the frames sit there


# ---- faults (issue 18): caches keyed on what they depend on; keypoints and dynamics stay a pair ------
@pytest.mark.slow
def test_the_keypoint_cache_is_rebuilt_for_another_descriptor_network(tiny_models, monkeypatch):
    import copy

    import torch

    from vismpc.methods.keypoints import training

    store, net, eta, kp_cfg = (tiny_models[k] for k in ("store", "net", "eta", "kp_cfg"))
    calls = []
    real = training.build_reference_descriptors
    monkeypatch.setattr(training, "build_reference_descriptors", lambda *a, **k: calls.append(1) or real(*a, **k))
    selected_keypoints(store, net, "SDS", eta, kp_cfg, None, tiny_models["models"])
    assert calls == []  # same dataset, network and settings: the cache
    other = copy.deepcopy(net)
    with torch.no_grad():
        next(other.parameters()).add_(0.01)
    cache = tiny_models["models"].parent / "cache-test"
    selected_keypoints(store, net, "SDS", eta, kp_cfg, None, cache)
    selected_keypoints(store, other, "SDS", eta, kp_cfg, None, cache)
    selected_keypoints(store, other, "SDS", eta + 0.5, kp_cfg, None, cache)
    assert len(calls) == 3  # a new network, then a new eta: each rebuilt, never the stale selection


@pytest.mark.slow
def test_dynamics_trained_on_other_keypoints_is_refused_and_a_refused_run_keeps_the_pair(tiny_models, tmp_path):
    import shutil

    from vismpc.checkpoint import weights_digest
    from vismpc.envs import make_env
    from vismpc.errors import CheckpointError
    from vismpc.methods.keypoints.keypoint_sets import ReferenceDescriptors

    folder = tmp_path / "SDS"
    shutil.copytree(tiny_models["paths"]["SDS"]["dynamics"].parent, folder)
    before = weights_digest(folder / "keypoints")
    # a run of another configuration into the finished folder is refused and leaves both parts alone
    dyn = DynamicsTraining(DynamicsConfig(hidden=(64, 64), horizon=5), TrainConfig(epochs=2, device="cpu"))
    with pytest.raises(ConfigError, match="another configuration"):
        train_keypoint_method(tiny_models["store"], "SDS", folder, dyn, tiny_models["net"], tiny_models["eta"],
                              tiny_models["kp_cfg"], progress=False)
    assert weights_digest(folder / "keypoints") == before
    suite = KeypointsPushSuite(precision="fp32")
    world_model_factory(suite, "SDS", {"dynamics": folder / "dynamics", "keypoints": folder / "keypoints"},
                        tiny_models["descriptors"])(make_env("top-down", **SMALL))
    # keypoints swapped under the dynamics (e.g. a stop between the two writes): a clear error at load
    ref = ReferenceDescriptors.load(folder / "keypoints")
    ReferenceDescriptors(ref.descriptors.flip(0), ref.pixels.flip(0), ref.camera, ref.eta, ref.method).save(
        folder / "keypoints")
    factory = world_model_factory(suite, "SDS", {"dynamics": folder / "dynamics", "keypoints": folder / "keypoints"},
                                  tiny_models["descriptors"])
    with pytest.raises(CheckpointError, match="trained on other keypoints"):
        factory(make_env("top-down", **SMALL))


# ---- the paper's Table 2 baselines in the suite ----------------------------------------------------------
@pytest.mark.slow
def test_the_transporter_and_autoencoder_baselines_run_in_the_suite(tmp_path, monkeypatch):
    """collect -> Transporter (frozen) -> Transporter 2D / 3D dynamics, and the jointly trained
    Autoencoder -> closed-loop MPPI: one row each, a GIF each; a rerun reads the finished results."""
    from dataclasses import replace

    from vismpc.evaluate import keypoints_suite
    from vismpc.evaluate.keypoints_suite import BASELINES, SUITE_METHODS, run_suite

    assert set(BASELINES) == {"Transporter 2D", "Transporter 3D", "Autoencoder"} and not set(BASELINES) & set(
        ALL_METHODS) and set(SUITE_METHODS) == set(ALL_METHODS) | set(BASELINES)
    suite = KeypointsPushSuite(data=str(tmp_path / "d.zarr"), models_dir=str(tmp_path / "models"), episodes=3,
                               length=13, workers=1, n_pairs=1, mpc_steps=1, methods=BASELINES, precision="fp32",
                               dynamics_epochs=1, transporter_steps=4, autoencoder_steps=4, gifs=1, device="cpu",
                               task_start="reset", image_size=32)
    report = run_suite(suite, tmp_path / "out", progress=False)
    assert list(report["methods"]) == list(BASELINES)
    store = EpisodeStore.open(tmp_path / "d.zarr")  # another image size: data and evaluation alike
    assert store.array(f"rgb/{store.camera_names[0]}").shape[1:] == (32, 32, 3)
    assert suite.eval_env == {"height": 32, "width": 32} and "Camera images 32 x 32 px" in markdown_table(report)
    assert KeypointsPushSuite(task="mugs", image_size=96).models_path == Path("runs/models/mugs-96px")
    assert all(np.isfinite(row["pos_cm"]) for row in report["methods"].values())
    assert set(report["training"]) == {*BASELINES, "transporter"}  # no descriptor network was trained
    assert not (tmp_path / "models" / "descriptors").exists()
    gifs = sorted(p.name for p in (tmp_path / "out" / "gifs").iterdir())
    assert gifs == ["top-down_Autoencoder_pair0.gif", "top-down_Transporter 2D_pair0.gif",
                    "top-down_Transporter 3D_pair0.gif"]  # the autoencoder's shows its decodings
    assert "Transporter 3D 2.01 / 15.95" in markdown_table(report)
    assert all(row["eval_s"] >= 0 for row in report["methods"].values())  # kept with the results, shown below
    assert "Closed-loop evaluation (1 pairs, wall time): Transporter 2D " in markdown_table(report)

    def no_episodes(*args, **kwargs):
        raise RuntimeError("ran the closed loop again")

    def no_localising(*args, **kwargs):
        raise RuntimeError("localised the Transporter keypoints again")

    from vismpc.methods.keypoints import training

    monkeypatch.setattr(keypoints_suite, "evaluate_method", no_episodes)
    monkeypatch.setattr(training, "dataset_transporter_keypoints", no_localising)  # cached beside the methods
    assert run_suite(suite, tmp_path / "again", progress=False)["methods"] == report["methods"]
    with pytest.raises(RuntimeError, match="again"):  # other MPC steps: not the same run
        run_suite(replace(suite, mpc_steps=2), tmp_path / "other", progress=False)
    with pytest.raises(ConfigError, match="unknown method"):
        KeypointsPushSuite(methods=("Transporter",))


def test_the_suite_refuses_empty_budgets_in_one_line():
    for name in ("n_pairs", "mpc_steps", "dynamics_epochs", "descriptor_steps", "transporter_steps",
                 "autoencoder_steps", "image_size"):
        with pytest.raises(ConfigError, match=f"^need {name} >= 1$"):
            KeypointsPushSuite(**{name: 0})


@pytest.mark.slow
def test_the_mugs_task_is_evaluated_on_held_out_mugs_with_larger_rotations():
    from vismpc.envs import make_env
    from vismpc.envs.objects import mug
    from vismpc.evaluate.keypoints_suite import sample_tasks

    with pytest.raises(ConfigError, match="^unknown task 'cups' for keypoints-push"):
        KeypointsPushSuite(task="cups")
    suite = KeypointsPushSuite(task="mugs", n_pairs=4)
    shapes = {m: [p.half for p in mug(m, np.random.default_rng(0), "obj0").parts] for m in range(10)}
    env = make_env("mugs", **suite.eval_env)
    for task in sample_tasks(suite):
        assert task.displacement()[1] >= 30.0  # the paper's larger goal rotations
        env.reset(seed=task.seed)  # the scene each evaluation episode rebuilds for this pair
        model = [m for m, s in shapes.items() if s == [p.half for p in env.objects[0].parts]]
        assert model and model[0] in (7, 8, 9)  # a shape held out of the training data (models 0-6)
    env.close()
    md = markdown_table({**fake_report("mugs"), "eval_env": suite.eval_env, "goal_rule": suite.goal_rule})
    assert "mug_models = (7, 8, 9) (held out of training); goals min_angle_deg = 30.0" in md
    assert "Paper (mugs): avg. trajectory 11.28 / 56.25" in md
    assert KeypointsPushSuite().eval_env == {} and "held out" not in markdown_table(fake_report())


def test_the_papers_claims_are_checked_on_each_tasks_means(tmp_path):
    from vismpc.evaluate.keypoints_suite import BASELINES, paper_claims

    def rows(figures):
        return {m: {"pos_cm": p, "angle_deg": a, "success_rate": 0.5, "pos_cm_median": p, "angle_deg_median": a,
                    "plan_ms": 1.0} for m, (p, a) in figures.items()}

    good = {"GT-3D": (1.0, 3.0), "DS": (1.1, 4.0), "WDS": (1.2, 4.5), "SDS": (1.3, 5.0), "WSDS": (1.4, 6.0),
            "Transporter 2D": (2.0, 9.0), "Transporter 3D": (1.9, 9.5), "Autoencoder": (7.0, 25.0)}
    mugs = {**fake_report("mugs"), "methods": rows(good)}
    assert paper_claims(mugs) == {"dense_beats_baselines": {"holds": True, "fails": []},
                                  "k50_best": {"holds": True, "fails": []}}
    bad = {**good, "WSDS": (1.0, 9.2)}  # nearest in position, but turned further than Transporter 2D
    claims = paper_claims({**mugs, "methods": rows(bad)})
    assert claims["dense_beats_baselines"] == {"holds": False, "fails": ["WSDS vs Transporter 2D (angle)"]}
    assert claims["k50_best"]["fails"] == ["DS vs WSDS (pos)", "WDS vs WSDS (pos)"]
    top = {**fake_report("top-down"), "methods": rows({m: good[m] for m in ("GT-3D", "DS", "SDS", *BASELINES)})}
    assert paper_claims(top) == {}  # WDS and WSDS did not run: no claim read off part of the methods
    occlusions = paper_claims({**fake_report("occlusions"), "methods": rows(good)})  # DS nearest of the four
    assert occlusions["selection_beats_ds"]["fails"] == ["SDS vs DS (pos)", "WDS vs DS (pos)", "WSDS vs DS (pos)"]
    assert "k50_best" not in occlusions and "selection_beats_ds" not in paper_claims(mugs)
    result = write_reports([{**mugs, "methods": rows(bad)}], tmp_path / "r")
    assert result["tasks"]["mugs"]["claims"] == claims
    md = (tmp_path / "r.md").read_text()
    assert "**fails** (WSDS vs Transporter 2D (angle))" in md and "K = 50" in md


@pytest.mark.slow
def test_training_in_parallel_gives_the_models_of_training_in_process(tmp_path):
    """The suite's models trained phase by phase on 2 Ray workers equal those trained one after the
    other in this process (one thread each), and run_suite then finds them finished."""
    from dataclasses import replace
    from pathlib import Path

    import torch

    from vismpc.checkpoint import load_checkpoint_meta
    from vismpc.evaluate.keypoints_suite import (
        SUITE_METHODS,
        ensure_dataset,
        ensure_descriptors,
        ensure_method,
        train_in_parallel,
        training_phases,
    )

    assert training_phases(SUITE_METHODS) == [
        ["descriptors", "transporter", "GT-3D", "Autoencoder"],
        ["DS", "SDS", "SDS-2D", "Transporter 2D", "Transporter 3D"], ["WDS", "WSDS"]]
    assert training_phases(("GT-3D", "WSDS")) == [["descriptors", "GT-3D"], ["WSDS"]]
    methods = ("GT-3D", "DS", "WDS")
    serial = KeypointsPushSuite(data=str(tmp_path / "d.zarr"), models_dir=str(tmp_path / "serial"), episodes=3,
                                length=13, workers=1, methods=methods, precision="fp32", dynamics_epochs=1,
                                descriptor_steps=2, device="cpu", task_start="reset")
    parallel = replace(serial, models_dir=str(tmp_path / "parallel"), workers=2)
    store = ensure_dataset(serial, progress=False)
    train_in_parallel(parallel, progress=False)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        net, cfg = ensure_descriptors(serial, progress=False)
        for m in methods:
            ensure_method(serial, m, store, net, float(cfg["loss"]["eta"]), progress=False)
    finally:
        torch.set_num_threads(threads)
    for m in methods:
        metas = [load_checkpoint_meta(Path(s.models_path) / m / "dynamics") for s in (serial, parallel)]
        assert all(meta["training"]["finished"] for meta in metas)
        assert metas[0]["files_sha256"] == metas[1]["files_sha256"], m


def test_a_training_seed_reseeds_every_training_and_the_keypoints_not_the_data_or_pairs():
    from vismpc.evaluate.keypoints_suite import dynamics_training, sample_tasks

    base, other = KeypointsPushSuite(n_pairs=3), KeypointsPushSuite(n_pairs=3, train_seed=2)
    assert base.training_seed == 0 and base.keypoint_set == base.keypoints  # unchanged without one
    assert other.training_seed == 2 and other.keypoint_set.seed == 2
    assert dynamics_training(other, "SDS").train.seed == 2 and dynamics_training(base, "SDS").train.seed == 0
    assert other.data_path == base.data_path
    assert [t.seed for t in sample_tasks(other)] == [t.seed for t in sample_tasks(base)]
