"""The mugs category task's procedural mugs (keypoint paper §4): ten distinct models, upright and
free of contact after a reset, rendered, with per-episode colours; models 7-9 held out."""

import numpy as np
import pytest

from vismpc.envs import make_env
from vismpc.envs.objects import MUG_MODELS, mug
from vismpc.errors import ConfigError


def test_ten_distinct_mug_models_with_colours_drawn_per_episode():
    rng = np.random.default_rng(0)
    shapes = {tuple(p.half + p.offset for p in mug(m, rng, "obj0").parts) for m in range(MUG_MODELS)}
    assert len(shapes) == MUG_MODELS == 10
    a, b = mug(3, np.random.default_rng(1), "obj0"), mug(3, np.random.default_rng(2), "obj0")
    assert a.parts == b.parts and a.rgba != b.rgba  # same model, another episode's colour
    assert a.parts[0].shape == "cylinder" and max(p.offset[0] for p in a.parts) > a.parts[0].half[0]  # the handle
    with pytest.raises(ValueError, match="0..9"):
        mug(10, rng, "obj0")


@pytest.mark.parametrize("model", range(MUG_MODELS))
def test_every_mug_stands_upright_untouched_and_renders(model):
    env = make_env("mugs", mug_models=(model,), height=32, width=32)
    env.reset(seed=model)
    start = env.object_poses()[0].copy()
    for _ in range(5):
        env.step(np.zeros(2, np.float32))
    pose = env.object_poses()[0]
    assert abs(pose[2] - env.objects[0].height) < 2e-3  # standing on its base, not tipped or lifted
    assert np.linalg.norm(pose[:2] - start[:2]) < 1e-3  # nothing touches it: it stays where it was placed
    assert not env.object_contacts().any()
    seg = env.render_camera("top", "segmentation")
    assert (seg == 2).sum() > 10  # the mug is in view
    env.close()


def test_mug_models_are_checked():
    with pytest.raises(ConfigError, match="mug_models"):
        make_env("mugs", mug_models=(12,))
