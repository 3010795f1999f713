"""The few-shot goal classifier (VF §5.4): spatial soft-argmax, the CAML inner step, meta-learning on
a toy two-relation problem, the baselines, goal examples from the simulator and the planning cost."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from vismpc.errors import ConfigError, DatasetError
from vismpc.methods.classifier.goals import RELATIONS, GoalExamples, object_catalogue, relation_labels
from vismpc.methods.classifier.model import (
    ClassifierConfig,
    DistanceScorer,
    GoalClassifier,
    PredictedFrameCost,
    TaskSampler,
    adapt,
    adapt_params,
    caml_loss,
    train_from_scratch,
)
from vismpc.ops import spatial_soft_argmax


def test_spatial_soft_argmax_finds_a_single_bright_spot():
    maps = torch.zeros(1, 2, 9, 13)
    maps[0, 0, 2, 10] = 50.0
    maps[0, 1, 8, 0] = 50.0
    pts = spatial_soft_argmax(maps)[0]
    assert torch.allclose(pts[0], torch.tensor([2 / 8 * 2 - 1, 10 / 12 * 2 - 1]), atol=1e-3)
    assert torch.allclose(pts[1], torch.tensor([1.0, -1.0]), atol=1e-3)


def test_the_inner_step_follows_the_positives_gradient():
    torch.manual_seed(0)
    cfg = ClassifierConfig(height=8, width=8, channels=(2, 2, 2), hidden=(), inner_lr=0.3)
    net = GoalClassifier(cfg)
    positives = torch.rand(3, 3, 8, 8)
    adapted = adapt_params(net, positives)
    with torch.no_grad():  # hand-computed for the output bias: d/db sum_k -log sigmoid(z_k) = sum_k (sigmoid(z_k) - 1)
        z = net(positives)
        expected_bias = net.head[-1].bias - 0.3 * (torch.sigmoid(z) - 1).sum()
    assert torch.allclose(adapted["head.0.bias"], expected_bias, atol=1e-6)
    loss = F.binary_cross_entropy_with_logits(net(positives), torch.ones(3), reduction="sum")
    grads = torch.autograd.grad(loss, list(net.parameters()))
    for (name, p), g in zip(net.named_parameters(), grads, strict=True):
        assert torch.allclose(adapted[name], p - 0.3 * g, atol=1e-6), name
    from torch.func import functional_call

    assert (functional_call(net, adapted, (positives,)) > z).all()  # the positives' scores rise


def blobs(rows: np.ndarray, cols: np.ndarray, colours, size: int = 16) -> np.ndarray:
    """Images [N,size,size,3] with a 3x3 blob of each colour at (rows[:,k], cols[:,k]) on grey."""
    img = np.full((len(rows), size, size, 3), 90, np.uint8)
    for n in range(len(rows)):
        for k, colour in enumerate(colours):
            r, c = rows[n, k], cols[n, k]
            img[n, r - 1:r + 2, c - 1:c + 2] = colour
    return img


def toy_examples(n_pairs: int, per_pair: int, seed: int) -> GoalExamples:
    """Pairs of coloured blobs; relation 0: the first left of the second, 1: right of (others unlabelled)."""
    rng = np.random.default_rng(seed)
    images, pairs, labels = [], [], []
    for p in range(n_pairs):
        colours = rng.integers(0, 256, (2, 3))
        rows, cols = rng.integers(2, 14, (per_pair, 2)), rng.integers(2, 14, (per_pair, 2))
        images.append(blobs(rows, cols, colours))
        lab = np.full((per_pair, len(RELATIONS)), -1, np.int8)
        d = cols[:, 0] - cols[:, 1]
        lab[:, 0] = np.where(d <= -3, 1, np.where(d >= 1, 0, -1))
        lab[:, 1] = np.where(d >= 3, 1, np.where(d <= -1, 0, -1))
        labels.append(lab)
        pairs.append(np.full(per_pair, p))
    n = n_pairs * per_pair
    return GoalExamples(np.concatenate(images), np.concatenate(pairs), np.zeros((n_pairs, 2), np.int32),
                        np.zeros((n, 2, 3)), np.zeros(n, bool), np.concatenate(labels), "toy")


def few_shot_accuracy(net, examples, cfg, seed=1, n=24) -> float:
    sampler = TaskSampler(examples, cfg, np.arange(len(examples.pair_list)))
    support, query, labels = sampler.sample(np.random.default_rng(seed), n, "cpu")
    return float(caml_loss(net, support, query, labels, first_order=True)[1])


@pytest.mark.slow
def test_meta_training_on_a_toy_two_relation_problem_raises_held_out_few_shot_accuracy():
    torch.manual_seed(0)
    cfg = ClassifierConfig(height=16, width=16, channels=(8, 8, 8), hidden=(16,), k=5, query=5, inner_lr=0.05)
    train, held_out = toy_examples(12, 60, seed=0), toy_examples(6, 60, seed=1)
    net = GoalClassifier(cfg)
    before = few_shot_accuracy(net, held_out, cfg)
    sampler = TaskSampler(train, cfg, np.arange(12))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    for _ in range(300):
        loss, _ = caml_loss(net, *sampler.sample(rng, 4, "cpu"))
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = few_shot_accuracy(net, held_out, cfg)
    assert before < 0.65 and after > 0.72 and after > before + 0.15, (before, after)  # measured 0.50 -> 0.80
    # the adapted classifier a user gets from 5 goal images scores that task's positives above its negatives
    pos, neg = held_out.task_indices(0, 0)
    scorer = adapt(net, held_out.images[pos[:5]])
    x = lambda idx: torch.as_tensor(held_out.images[idx]).permute(0, 3, 1, 2).float() / 255
    assert scorer.prob(x(pos[5:])).mean() > scorer.prob(x(neg)).mean() + 0.2


@pytest.mark.slow
def test_the_baselines_score_their_goal_examples_as_success():
    examples = toy_examples(1, 80, seed=3)
    pos, neg = examples.task_indices(0, 0)
    goals = examples.images[pos[:5]]
    x = lambda idx: torch.as_tensor(examples.images[idx]).permute(0, 3, 1, 2).float() / 255
    distance = DistanceScorer(goals, (16, 16))
    assert (distance.prob(x(pos[:5])) == 1).all() and distance.threshold > 0
    assert (distance.cost(x(pos[:5])) == 0).all() and (distance.cost(x(neg)) > 0).all()
    with pytest.raises(ConfigError, match="at least two goal examples"):
        DistanceScorer(goals[:1], (16, 16))
    cfg = ClassifierConfig(height=16, width=16, channels=(8, 8, 8), hidden=(16,))
    scratch = train_from_scratch(cfg, goals, examples.images[neg[:20]])  # fits its own training images
    assert scratch.prob(x(pos[:5])).mean() > scratch.prob(x(neg[:20])).mean() + 0.3


def test_a_planning_cost_scores_the_last_predicted_frame():
    class Scorer(DistanceScorer):
        def __init__(self):
            self.size = (4, 4)

        def cost(self, images):
            return images.mean((-3, -2, -1))

    class Pred:
        images = torch.zeros(3, 5, 3, 4, 4)

    Pred.images[1, -1] = 1.0
    Pred.images[2, 0] = 1.0  # only the last frame counts
    assert PredictedFrameCost(Scorer())(Pred).tolist() == [0.0, 1.0, 0.0]


def test_relations_are_labelled_from_poses_with_an_ambiguous_margin():
    def poses(dx, dy):
        return np.array([[[dx, dy, 0.0], [0.0, 0.0, 0.0]]])

    left, right, behind, front, near, far = range(6)
    lab = relation_labels(poses(-0.12, 0.0))[0]
    assert lab[left] == 1 and lab[right] == 0 and lab[behind] == 0 and lab[near] == 1 and lab[far] == 0
    assert relation_labels(poses(-0.15, 0.0))[0][near] == -1  # between near's 13 and not-near's 17 cm
    assert relation_labels(poses(0.0, 0.25))[0][[behind, far, left]].tolist() == [1, 1, 0]
    assert relation_labels(poses(0.0, -0.10))[0][[front, near]].tolist() == [1, 1]
    assert relation_labels(poses(-0.1, 0.1))[0][left] == -1  # 45 degrees off: neither
    assert relation_labels(poses(-0.04, 0.0))[0][left] == 0  # too close to be "left of"


def test_training_and_evaluation_objects_differ_in_shape_and_colour():
    import colorsys

    train, held = object_catalogue("train"), object_catalogue("eval")
    assert max(o.parts[0].half[0] for o in train) < min(o.parts[0].half[0] for o in held)
    hue = lambda o: colorsys.rgb_to_hsv(*o.rgba[:3])[0]
    assert max(hue(o) for o in train) < 0.5 <= min(hue(o) for o in held)
    from vismpc.methods.classifier.goals import MIN_HUE_GAP, object_pairs

    for split, objects, n in (("train", train, 40), ("eval", held, 10)):  # a task's two objects look different
        pairs = object_pairs(split, n)
        assert len({frozenset(p) for p in pairs}) == n
        gaps = [abs(hue(objects[a]) - hue(objects[b])) for a, b in pairs]
        assert min(min(g, 1 - g) for g in gaps) >= MIN_HUE_GAP - 1e-3


@pytest.mark.slow
def test_goal_examples_from_the_simulator_round_trip_and_bad_files_fail_clearly(tmp_path):
    from vismpc.methods.classifier.goals import make_goal_examples

    ex = make_goal_examples("eval", 2, 12, size=32, progress=False)
    assert ex.images.shape[1:] == (32, 32, 3) and len(ex.images) >= 20 and ex.labels.shape[1] == len(RELATIONS)
    assert np.array_equal(ex.labels, relation_labels(ex.poses)) and 0 < ex.distractors.mean() < 1
    again = GoalExamples.load(ex.save(tmp_path / "g.npz"))
    assert np.array_equal(again.images, ex.images) and again.split == "eval"
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(DatasetError, match="not a readable goal-example file"):
        GoalExamples.load(tmp_path / "bad.npz")
    with pytest.raises(DatasetError, match="no goal-example file"):
        GoalExamples.load(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", images=np.zeros((2, 4, 4, 3), np.uint8))
    with pytest.raises(DatasetError, match="missing"):
        GoalExamples.load(tmp_path / "other.npz")


def test_a_goal_sequence_moves_to_the_next_task_when_its_scorer_says_done():
    from vismpc.control import StepEvent, StepRecord
    from vismpc.methods.classifier.sequence import GoalSequence, GoalSequenceCost

    class Bright(DistanceScorer):  # success: the image is brighter (task 0) / darker (task 1) than `level`
        def __init__(self, level, brighter):
            self.size, self.level, self.brighter = (4, 4), level, brighter

        def prob(self, images):
            m = images.mean((-3, -2, -1))
            return ((m > self.level) if self.brighter else (m < self.level)).float()

        def cost(self, images):
            return -self.prob(images)

    seq = GoalSequence([Bright(0.5, True), Bright(0.2, False)], "top")
    obs = lambda v: {"rgb": {"top": np.full((8, 8, 3), v, np.uint8)}}
    seq.on_reset(obs(0), {}, None)
    for i, v in enumerate([10, 200, 200, 20, 20]):
        seq.on_step(StepEvent(i, StepRecord(np.zeros(2)), obs(v)))
        if i == 1:
            assert seq.goal(2) == 1 and not seq.wants_stop()
    assert seq.done_at == [2, 4] and seq.wants_stop() and seq.goal(9) == 1
    single = GoalSequence([Bright(0.5, True)], "top")
    single.on_step(StepEvent(0, StepRecord(np.zeros(2)), obs(200)))
    assert single.done_at == [1] and not single.wants_stop()  # one task: the budget runs out, nothing follows

    class Pred:
        images = torch.stack([torch.zeros(2, 3, 4, 4), torch.ones(2, 3, 4, 4)])  # [B=2,H=2,3,4,4]

    cost = GoalSequenceCost([Bright(0.5, True), Bright(0.2, False)])
    assert cost(Pred, 0).tolist() == [-0.0, -1.0] and cost(Pred, 1).tolist() == [-1.0, -0.0]


def test_planning_towards_goal_images_runs_the_video_model_with_the_scorers_cost(tmp_path):
    from vismpc.api import SHIPPED_CLASSIFIER, SHIPPED_VIDEO, plan_with_goal_images, random_scene_images
    from vismpc.methods.classifier.sequence import goal_scorer
    from vismpc.mpc import PlanSettings

    goals = random_scene_images(3, seed=4)
    scorers = [goal_scorer("distance", goals), goal_scorer("distance", goals[::-1])]
    settings = PlanSettings(population=8, elites=2, iterations=1, blocks=2, repeat=2, plans=3)
    r = plan_with_goal_images(SHIPPED_VIDEO, scorers, tmp_path / "g.gif", seed=3, settings=settings, device="cpu",
                              goal_images=[goals, goals[::-1]])
    steps = len(r["episode"].steps)
    assert 1 <= steps <= 6 and len(r["probs"]) == steps and len(r["done_at"]) == 2
    assert (tmp_path / "g.gif").stat().st_size > 1000
    with pytest.raises(ConfigError, match="unknown goal scorer"):
        goal_scorer("telepathy", goals)
    with pytest.raises(ConfigError, match="needs a classifier checkpoint"):
        goal_scorer("caml", goals, classifier=None)
    assert goal_scorer("caml", goals, SHIPPED_CLASSIFIER).prob(torch.rand(2, 3, 32, 32)).shape == (2,)


@pytest.mark.slow
def test_meta_training_runs_through_the_shared_trainer_and_a_user_adapts_the_checkpoint(tmp_path):
    from vismpc.api import train_method
    from vismpc.methods.classifier.goals import make_goal_examples
    from vismpc.methods.classifier.model import load_classifier

    path = make_goal_examples("train", 5, 30, size=32, progress=False).save(tmp_path / "g.npz")
    result = train_method("classifier", path, tmp_path / "clf", "small",
                          {"train.steps": 4, "model.k": 2, "model.query": 2, "model.eval_tasks": 4,
                           "model.height": 16, "model.width": 16, "train.device": "cpu"}, progress=False)
    assert {"val_loss", "val_accuracy"} <= set(result.metrics)
    net = load_classifier(tmp_path / "clf")
    goals = GoalExamples.load(path)
    scorer = adapt(net, goals.images[:3])
    assert scorer.prob(torch.rand(4, 3, 16, 16)).shape == (4,)


def test_colour_augmentation_permutes_channels_alike_within_a_task():
    ex = toy_examples(3, 40, seed=5)
    ex.images[:] = np.array([10, 120, 240], np.uint8)  # every pixel the same colour: its channel order is visible
    cfg = ClassifierConfig(height=16, width=16, k=3, query=3)
    sampler = TaskSampler(ex, cfg, np.arange(3))
    support, query, _ = sampler.sample(np.random.default_rng(0), 24, "cpu", augment=True)
    s, q = support[:, :, :, 0, 0], query[:, :, :, 0, 0]  # [T,m,3] colour of each image
    assert torch.allclose(s, s[:, :1].expand_as(s)) and torch.allclose(q, s[:, :1].expand_as(q))  # one order per task
    assert len({tuple(c.tolist()) for c in s[:, 0]}) > 1  # but not the same order for every task
    plain, _, _ = sampler.sample(np.random.default_rng(0), 4, "cpu")
    assert torch.allclose(plain[:, :, :, 0, 0], torch.tensor([10, 120, 240]) / 255)


def test_direction_offset_is_zero_on_the_relations_axis_and_180_opposite():
    from vismpc.methods.classifier.goals import bearing_offset_deg

    left = RELATIONS.index("left_of")
    poses = np.array([[[-0.1, 0.0, 0.0], [0.0, 0.0, 0.0]], [[0.1, 0.0, 0.0], [0.0, 0.0, 0.0]],
                      [[0.0, 0.1, 0.0], [0.0, 0.0, 0.0]]])  # a left of, right of, behind b
    assert np.allclose(bearing_offset_deg(poses, "left_of"), [0.0, 180.0, 90.0])
    assert relation_labels(poses)[0, left] == 1 and relation_labels(poses)[1, left] == 0


@pytest.mark.slow
def test_a_goal_mpc_episode_reports_its_success_and_why_it_failed(tmp_path):
    from dataclasses import replace

    from vismpc.api import SHIPPED_VIDEO
    from vismpc.evaluate.goal_tasks import GoalTaskRunner
    from vismpc.methods.classifier.goals import make_goal_examples
    from vismpc.mpc import QUICK

    path = make_goal_examples("eval", 1, 120, progress=False).save(tmp_path / "e.npz")
    settings = replace(QUICK, population=8, elites=2, iterations=1, plans=2)
    r = GoalTaskRunner(str(path), str(SHIPPED_VIDEO), "unused by distance", settings)(("sequential", "distance", 0, 0))
    assert r["relations"] == ["left_of", "right_of"] and r["steps"] <= 2 * settings.repeat
    assert r["success"] in (True, False) and len(r["true_done_at"]) == 2
    for start, best, end in r["offset_deg"]:  # per relation, degrees
        assert 0 <= best <= min(start, end) <= 180
    assert r["offset_deg"][0][0] > 35  # the task starts with its first relation false
    assert len(r["moved_cm"]) == 2 and min(r["moved_cm"]) >= 0


def test_a_planner_row_changes_only_the_planner_and_refuses_the_reach_term():
    from vismpc.evaluate.goal_tasks import row_method
    from vismpc.mpc import QUICK

    assert row_method("caml", QUICK) == ("caml", QUICK)
    method, settings = row_method("scratch/icem", QUICK)
    assert method == "scratch" and settings.planner == "icem" and settings.population == 100
    assert (settings.plans, settings.repeat, settings.blocks) == (QUICK.plans, QUICK.repeat, QUICK.blocks)
    with pytest.raises(ConfigError, match="needs a designated pixel"):
        row_method("caml/icem_reach", QUICK)
    with pytest.raises(ConfigError, match="the method is one of"):
        row_method("nope/icem", QUICK)
