"""Visual Foresight's registration network R (§5.2-5.3): learning a known translation, the median
of eq. 9, the weights of eq. 10, training through the shared trainer, and the baseline trackers."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from vismpc.costs import registration_weights
from vismpc.methods.video.registration import (
    RegistrationConfig,
    RegistrationNet,
    curriculum_gap,
    locate,
    photometric_error,
    registration_loss,
)
from vismpc.nn.warp import warp


def textures(n: int, size: int, generator: torch.Generator) -> torch.Tensor:
    """Smooth random colour textures `[n,3,size,size]` in [0,1] (noise upsampled from 1/4 size)."""
    coarse = torch.rand(n, 3, size // 4, size // 4, generator=generator)
    return F.interpolate(coarse, size=(size, size), mode="bicubic", align_corners=False).clamp(0, 1)


def shifted(images: torch.Tensor, shifts: torch.Tensor) -> torch.Tensor:
    """`images` moved by constant (row, col) `shifts [n,2]` with the video model's warp."""
    flow = shifts[:, :, None, None].expand(-1, -1, *images.shape[-2:])
    return warp(images, flow)


@pytest.mark.slow
def test_r_learns_to_recover_a_known_translation_within_half_a_pixel():
    """Trained a few hundred steps on random textures moved by random sub-pixel translations
    (no labels: eq. 11's photometric loss only), R finds the translation of unseen textures
    (eq. 9's median over the 9x9 neighbourhood of the centre)."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    cfg = RegistrationConfig(channels=(12, 24, 24), kernel=5, smooth_weight=0.02)
    net = RegistrationNet(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 400)
    for _ in range(400):
        a = textures(8, 32, g)
        b = shifted(a, (torch.rand(8, 2, generator=g) - 0.5) * 6)  # up to 3 px each way
        loss, _ = registration_loss(net, a, b, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    true, centre = torch.tensor([[1.6, -2.1]]), torch.tensor([[16.0, 16.0]])
    errors = []
    for seed in range(4):
        a = textures(1, 32, torch.Generator().manual_seed(99 + seed))
        b = shifted(a, true)  # the content at p of a is at p + true in b
        with torch.no_grad():
            found = locate(net(a, b)[0], centre, radius=4)
        errors.append(float(torch.linalg.vector_norm(found - (centre + true))))
    assert np.mean(errors) < 0.5 and max(errors) < 0.8, errors


def test_the_median_ignores_a_corrupted_minority_of_flow_vectors():
    flow = torch.zeros(2, 20, 20)
    flow[0], flow[1] = 1.0, -2.0
    gen = torch.Generator().manual_seed(1)
    bad = torch.rand(20, 20, generator=gen) < 0.4
    flow[:, bad] = 50.0  # 40 % of the vectors wildly wrong
    pts = torch.tensor([[10.0, 10.0], [5.0, 14.0]])
    assert torch.allclose(locate(flow, pts, radius=2), pts - torch.tensor([1.0, -2.0]))
    assert not torch.allclose(pts - flow[:, 10, 10], pts[0] - torch.tensor([1.0, -2.0]))  # a single vector is not


def test_eq10_gives_the_better_registration_the_larger_weight():
    gen = torch.Generator().manual_seed(2)
    ref = textures(1, 32, gen)[0]
    good = ref + 0.02 * torch.randn(ref.shape, generator=gen)  # warped image close to the reference
    bad = ref.roll(5, dims=-1)  # a registration that landed on the wrong pixels
    pt = torch.tensor([[16.0, 16.0]])
    errors = torch.stack([photometric_error(ref, good, pt)[0], photometric_error(ref, bad, pt)[0]])
    lam = registration_weights(errors)
    assert errors[0] < errors[1] and lam[0] > 0.8 and torch.isclose(lam.sum(), torch.tensor(1.0))


def test_the_curriculum_grows_the_gap_from_one_to_its_maximum():
    cfg = RegistrationConfig(max_gap=8, curriculum=0.5)
    gaps = [curriculum_gap(s, 100, cfg) for s in range(100)]
    assert gaps[0] == 1 and gaps[25] in (4, 5) and gaps[50] == 8 and gaps[-1] == 8
    assert all(x <= y for x, y in zip(gaps, gaps[1:], strict=False))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from vismpc.data.collect import collect

    path = tmp_path_factory.mktemp("reg") / "d.zarr"
    collect("angled", path, episodes=6, length=20, seed=0, progress=False,
            env_overrides={"height": 32, "width": 32, "depth": False, "objects": "l-shape", "n_objects": 2,
                           "placement": "contact"})
    return path


@pytest.mark.slow
def test_a_tiny_r_trained_through_the_shared_trainer_reduces_the_photometric_loss(dataset, tmp_path):
    """`vismpc train registration`'s path: held-out photometric loss well below that of the identity
    (no registration), a checkpoint that loads, and the ground-truth registration error reported."""
    from vismpc.methods.video.registration import PRESETS, load_registration, train_registration

    cfg = PRESETS.make("small", {"train.steps": 300, "train.eval_every": 300, "train.lr": 3e-3,
                                 "model.max_gap": 4, "train.device": "cpu"})
    result = train_registration(dataset, tmp_path / "r", cfg, progress=False)
    m = result.metrics
    assert m["val_photometric"] < FACTOR * m["val_photometric_identity"], m
    assert m["val_registration_px"] < FACTOR * m["val_no_motion_px"], m  # it finds where the objects went
    net = load_registration(tmp_path / "r")
    assert (net.config.height, net.config.width) == (32, 32)  # the dataset's size


FACTOR = 0.92  # measured here: 0.87 (photometric) and 0.84 (registration error); most pixels do not move


def _moving_object_frames(env, task, steps: int = 20, step_m=(0.008, 0.004)):
    """Observations and infos while object 0 is slid across the table (pusher parked in a corner)."""
    import mujoco

    from vismpc.envs.wrappers import current_observation

    env.set_state(task.state)
    env.data.qpos[:2] = [0.19, -0.19]
    adr = env.model.jnt_qposadr[env.model.joint(f"{env.objects[0].name}_joint").id]
    frames = []
    for k in range(steps + 1):
        if k:
            env.data.qpos[adr:adr + 2] += step_m
        mujoco.mj_forward(env.model, env.data)
        frames.append((current_observation(env), {"object_points": env.object_points()}))
    return frames


@pytest.mark.slow
def test_the_mil_and_oracle_trackers_follow_a_moving_object_in_a_rendered_episode():
    from vismpc.envs.visual_tasks import make_benchmark_env, object_pixels, sample_pushing_task
    from vismpc.methods.video.tracking import MILTracker, OracleTracker

    env = make_benchmark_env()
    try:
        task = sample_pushing_task(env, 3)
        frames = _moving_object_frames(env, task)
        truth = lambda info: object_pixels(env, points=info["object_points"].mean(1))[:1]  # noqa: E731
        start, end = truth(frames[0][1]), truth(frames[-1][1])
        assert np.linalg.norm(end - start) > 10  # the object really moved
        for tracker, tolerance in ((MILTracker("angled_south"), 2.0), (OracleTracker(truth), 1e-9)):
            tracker.start(*frames[0], start, start, np.ones(1))
            for obs, info in frames[1:]:
                tracker.step(obs, info)
            assert np.linalg.norm(tracker.locate().estimate - end) < tolerance, tracker.name
    finally:
        env.close()
