"""Contacts in the env and the store, and the foresight metric (prediction apart from planning)."""

import numpy as np
import pytest
import torch

from vismpc.data.collect import collect
from vismpc.data.store import EpisodeStore
from vismpc.envs import make_env
from vismpc.envs.policy import RandomPushConfig, RandomPushPolicy
from vismpc.envs.tabletop import PUSHER_RADIUS
from vismpc.methods.video.foresight import STEPS, ForesightWindows, describe_foresight, foresight_error
from vismpc.methods.video.foresight_metric import motion_ratio
from vismpc.methods.video.model import VideoConfig, VideoPredictor, VideoSequences

pytestmark = pytest.mark.slow  # every test here collects data or simulates contacts


def test_object_contacts_agree_with_geometry():
    env = make_env("l-shape", height=16, width=16, depth=False)
    env.reset(seed=3)
    policy = RandomPushPolicy(RandomPushConfig(p_aim=1.0), np.random.default_rng(3))
    touched = 0
    for _ in range(60):
        _, _, _, _, info = env.step(policy.act(env))
        contacts = info["object_contacts"]
        assert contacts.shape == (1, 2) and contacts.dtype == np.uint8 and contacts[0, 1] == 0  # one object
        if contacts[0, 0]:
            touched += 1
            gap = np.linalg.norm(info["pusher"] - info["object_pose"][0, :2])
            assert gap < env.footprint_radius(env.objects[0]) + PUSHER_RADIUS + 0.005
    assert touched > 0
    env.close()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("fs") / "d.zarr"
    collect("angled", path, episodes=4, length=20, seed=0, progress=False,
            env_overrides={"height": 16, "width": 16, "depth": False, "objects": "l-shape", "n_objects": 2,
                           "placement": "contact"})
    return path


def test_store_records_contacts(dataset):
    store = EpisodeStore.open(dataset)
    c = np.asarray(store.array("object_contacts"))
    assert c.shape == (store.n_steps, 2, 2) and set(np.unique(c)) <= {0, 1}


def test_foresight_of_a_still_model_is_the_true_motion(dataset):
    """A model that predicts no motion keeps each designated pixel where it was: its error is zero
    on still objects and equals the object's true displacement on moved ones, its motion ratio 0."""
    cfg = VideoConfig(model="dna", camera="angled_south", height=16, width=16, channels=(2, 4), horizon=2,
                      val_fraction=0.5)
    model = VideoPredictor(cfg)
    with torch.no_grad():
        model.head.weight.zero_()
        model.head.bias.zero_()
    data = VideoSequences(dataset, cfg)
    windows = ForesightWindows(data, dataset, cfg.camera, cfg.context, per_class=8, seed=0)
    assert len(windows) > 0 and windows.truth.shape == (len(windows), max(STEPS), 2)
    metrics = foresight_error(model, data, windows, "cpu")
    displacement = np.linalg.norm(windows.truth - windows.first[:, None], axis=-1)
    for name, m in metrics.items():
        sel = np.array(windows.labels) == name
        for t in STEPS:
            assert m[f"step{t}_px"][0] == pytest.approx(displacement[sel, t - 1].mean(), abs=0.3)
            assert m[f"no_motion_step{t}_px"][0] == pytest.approx(displacement[sel, t - 1].mean(), abs=1e-3)
            assert m[f"pred_motion_step{t}_px"][0] < 0.3  # it moves nothing, so it predicts no motion:
            if name != "still":                           # a ratio of predicted to true motion of about 0
                assert m[f"motion_ratio_step{t}"] < 0.3 / displacement[sel, t - 1].mean()
    if "still" in metrics:
        assert metrics["still"]["step15_px"][0] < 0.5
    assert "after 5 / 10 / 15 predicted steps" in describe_foresight(metrics)


def test_motion_ratio_is_predicted_over_true_mean_displacement():
    assert motion_ratio(np.array([1.0, 3.0]), np.array([4.0, 4.0])) == 0.5
    assert motion_ratio(np.array([2.0]), np.array([2.0])) == 1.0
    assert motion_ratio(np.array([1.0]), np.array([0.0])) is None  # nothing moved: no ratio
