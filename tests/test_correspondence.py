import numpy as np
import pytest

from vismpc.data.correspondence import find_matches, object_mask_from_depth, sample_training_pairs
from vismpc.envs import make_env
from vismpc.envs.cameras import project
from vismpc.envs.tabletop import SEG_FIRST_OBJECT, SEG_PUSHER


def matrices(cam):
    return np.asarray(cam["K"]), np.asarray(cam["world_from_camera"])


@pytest.fixture(scope="module", params=["top-down", "angled"])
def scenes(request):
    """Three rendered scenes of one variant: (cameras, depth per camera, seg per camera, robot, object points)."""
    env = make_env(request.param, height=48, width=48)
    out = []
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        segs = {c: env.render_camera(c, "segmentation") for c in obs["depth"]}
        out.append((env.camera_params(), obs["depth"], segs, obs["robot"], info["object_points"].reshape(-1, 3)))
    env.close()
    return out


def test_matches_from_depth_agree_with_ground_truth_projection(scenes):
    n_valid = 0
    for cams, depth, _, _, points in scenes:
        a, b = cams
        truth_a = project(points, *matrices(a))[:, :2]
        truth_b = project(points, *matrices(b))[:, :2]
        pix_b, valid = find_matches(depth[a["name"]], a, depth[b["name"]], b, truth_a)
        assert np.all(np.linalg.norm(pix_b[valid] - truth_b[valid], axis=-1) < 1.0)
        n_valid += valid.sum()
    assert n_valid >= 0.75 * sum(len(s[4]) for s in scenes)  # the top-surface points are mostly seen by both


def test_occluded_or_outside_points_are_not_matches(scenes):
    cams, depth, _, _, points = scenes[0]
    a, b = cams
    truth_a = project(points, *matrices(a))[:, :2]
    occluded_b = depth[b["name"]] - 0.05  # something 5 cm in front of every surface b sees
    assert not find_matches(depth[a["name"]], a, occluded_b, b, truth_a)[1].any()
    outside = np.array([[-3.0, 5.0], [5.0, 1e4]])
    assert not find_matches(depth[a["name"]], a, depth[b["name"]], b, outside)[1].any()


def test_object_mask_from_depth_matches_segmentation(scenes):
    for cams, depth, segs, robot, _ in scenes:
        for cam in cams:
            mask = object_mask_from_depth(depth[cam["name"]], *matrices(cam), pusher_xy=robot[:2])
            obj = segs[cam["name"]] >= SEG_FIRST_OBJECT
            assert (mask & obj).sum() / (mask | obj).sum() > 0.85
            assert not (mask & (segs[cam["name"]] == SEG_PUSHER)).any()


def test_sampled_pairs_label_the_object_and_non_matches(scenes):
    cams, depth, segs, robot, _ = scenes[1]
    a, b = cams
    labels = sample_training_pairs(depth[a["name"]], a, depth[b["name"]], b, np.random.default_rng(0), n_matches=32,
                                   n_nonmatches=20, pusher_a=robot[:2], pusher_b=robot[:2])
    assert labels.match_a.shape == (32, 2) and labels.nonmatch_b.shape == (20, 2) and labels.match_valid.all()
    seg_a, seg_b = segs[a["name"]], segs[b["name"]]
    ra, ca = labels.match_a.astype(int).T
    rb, cb = np.rint(labels.match_b).astype(int).T
    assert (seg_a[ra, ca] >= SEG_FIRST_OBJECT).all() and (seg_b[rb, cb] >= SEG_FIRST_OBJECT).mean() > 0.9
    assert np.allclose(labels.match_depth_b, depth[b["name"]][rb, cb])
    nv = labels.nonmatch_valid
    assert nv.mean() > 0.9
    same_pixel = np.all(labels.nonmatch_a[:, None] == labels.match_a[None], axis=-1)  # [20,32]
    true_b = labels.match_b[np.argmax(same_pixel, axis=1)]  # a's pixel determines its match in b
    assert (np.linalg.norm(labels.nonmatch_b - true_b, axis=-1)[nv] >= 3).all()
    on, off = np.rint(labels.nonmatch_b[:10]).astype(int).T, np.rint(labels.nonmatch_b[10:]).astype(int).T
    assert (seg_b[on[0], on[1]] >= SEG_FIRST_OBJECT).mean() > 0.9
    assert (seg_b[off[0], off[1]] < SEG_FIRST_OBJECT).mean() > 0.9
    again = sample_training_pairs(depth[a["name"]], a, depth[b["name"]], b, np.random.default_rng(0), n_matches=32,
                                  n_nonmatches=20, pusher_a=robot[:2], pusher_b=robot[:2])
    assert np.array_equal(again.match_a, labels.match_a) and np.array_equal(again.nonmatch_b, labels.nonmatch_b)


def test_no_object_in_view_gives_invalid_labels():
    env = make_env("top-down", height=32, width=32)
    cams = env.camera_params()
    table = np.full((32, 32), 0.72, dtype=np.float32)  # flat table only: nothing above it
    labels = sample_training_pairs(table, cams[0], table, cams[1], np.random.default_rng(0), n_matches=8,
                                   n_nonmatches=4)
    env.close()
    assert not labels.match_valid.any() and not labels.nonmatch_valid.any()
