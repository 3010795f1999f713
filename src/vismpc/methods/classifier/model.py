"""The few-shot goal classifier of Visual Foresight §5.4, meta-learned with CAML (concept acquisition
through meta-learning, a MAML variant that adapts on positive examples only).

Classifier f(o; θ) (§5.4.3): three convolutions, each followed by layer normalisation and a ReLU,
a spatial soft-argmax turning each of the last layer's channels into a feature point (row, col),
then fully connected layers to one logit. Input: RGB images `[N,3,h,w]` in [0,1] at the video
model's size (predicted frames are scored directly).

Adaptation (eq. of §5.4.2): from the K positives `D+` of a new task,
    θ' = θ - α ∇_θ Σ_{o ∈ D+} L(1, f(o; θ))          (`inner_steps` such steps, L = cross entropy)
Meta-training (§5.4.3): min_θ Σ_i Σ_{(o,y) ∈ D_i^test} L(y, f(o; θ'_i)), Adam on θ; θ'_i from the
task's K positives, the outer loss on that task's held-out positives and negatives (second-order
gradients through the inner step unless `first_order`).

Baselines (§8.3): `train_from_scratch` (the same network from a random initialisation trained on the
K positives plus random negatives) and `DistanceScorer` (pixel distance to the nearest goal example).
All three are `GoalScorer`s: `prob(images) -> [N]` success probability, `cost(images) -> [N]`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.func import functional_call

from vismpc.checkpoint import load_model
from vismpc.config import Presets, to_dict
from vismpc.costs import classifier_cost
from vismpc.data.windows import resize_images
from vismpc.errors import ConfigError
from vismpc.methods.classifier.goals import RELATIONS, GoalExamples
from vismpc.ops import spatial_soft_argmax
from vismpc.train import Logger, StepContext, TrainConfig, TrainResult, train


@dataclass(frozen=True)
class ClassifierConfig:
    """Network and meta-learning settings (budget: `ClassifierTraining.train`)."""

    height: int = 32                      # the video model's image size (the shipped SNA: 32x32)
    width: int = 32
    channels: tuple[int, int, int] = (16, 16, 16)  # 0.57 s per meta-batch of 8 on one core here (16/32/32: 1.2 s)
    kernel: int = 3
    hidden: tuple[int, ...] = (64,)
    inner_steps: int = 1                  # CAML/MAML inner gradient steps (the paper does not say)
    inner_lr: float = 0.05                # α, on the loss summed over the K positives (0.5 kept a toy task at chance)
    first_order: bool = False
    k: int = 5                            # positives a task is adapted from (the paper's 5)
    query: int = 5                        # held-out positives and as many negatives per task (outer loss)
    augment: bool = True                  # a random colour-channel permutation per task (support and query alike)
    val_fraction: float = 0.2             # pairs of the training file held out for validation
    eval_tasks: int = 48

    def __post_init__(self) -> None:
        if len(self.channels) != 3 or min(self.channels) < 1 or self.kernel < 1 or self.kernel % 2 == 0:
            raise ConfigError(f"the classifier needs three positive widths and an odd kernel, got "
                              f"{self.channels} / {self.kernel}")
        if self.k < 1 or self.query < 1 or self.inner_steps < 0 or self.inner_lr < 0:
            raise ConfigError("the classifier needs k >= 1, query >= 1, inner_steps >= 0 and inner_lr >= 0")
        if min(self.height, self.width) < 8:
            raise ConfigError(f"classifier images must be at least 8x8, got {self.height}x{self.width}")


@dataclass(frozen=True)
class ClassifierTraining:
    """What `vismpc train classifier` runs: `train.batch_size` is the meta-batch (tasks per step)."""

    model: ClassifierConfig = field(default_factory=ClassifierConfig)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(steps=2000, batch_size=8, lr=1e-3,
                                                                   eval_every=250, precision="fp32"))


PRESETS = Presets(ClassifierTraining(), {
    "small": {"model.channels": (8, 8, 8), "model.hidden": (16,), "train.steps": 200, "train.eval_every": 100,
              "train.threads": 1},
    "cpu": {"train.threads": 1},
})


class GoalClassifier(nn.Module):
    """`forward(images [N,3,h,w] in [0,1]) -> logits [N]` (§5.4.3)."""

    def __init__(self, config: ClassifierConfig):
        super().__init__()
        self.config = config
        layers, cin = [], 3
        for c in config.channels:
            layers += [nn.Conv2d(cin, c, config.kernel, padding=config.kernel // 2), nn.GroupNorm(1, c), nn.ReLU()]
            cin = c
        self.features = nn.Sequential(*layers)
        dims, head = [2 * cin, *config.hidden], []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            head += [nn.Linear(a, b), nn.ReLU()]
        self.head = nn.Sequential(*head, nn.Linear(dims[-1], 1))

    def forward(self, images: Tensor) -> Tensor:
        points = spatial_soft_argmax(self.features(images))  # [N,C,2] in [-1, 1]
        return self.head(points.flatten(1)).squeeze(-1)


def params_of(model: nn.Module) -> dict[str, Tensor]:
    return dict(model.named_parameters())


def adapt_params(model: GoalClassifier, positives: Tensor, params: dict[str, Tensor] | None = None,
                 steps: int | None = None, lr: float | None = None, create_graph: bool = False) -> dict[str, Tensor]:
    """θ' after `steps` inner steps of cross entropy towards label 1 on `positives [K,3,h,w]` (§5.4.2)."""
    cfg = model.config
    params = dict(params or params_of(model))
    steps = cfg.inner_steps if steps is None else steps
    lr = cfg.inner_lr if lr is None else lr
    for _ in range(steps):
        logits = functional_call(model, params, (positives,))
        loss = F.binary_cross_entropy_with_logits(logits, torch.ones_like(logits), reduction="sum")
        grads = torch.autograd.grad(loss, list(params.values()), create_graph=create_graph)
        params = {k: p - lr * g for (k, p), g in zip(params.items(), grads, strict=True)}
    return params


def caml_loss(model: GoalClassifier, support: Tensor, query: Tensor, labels: Tensor,
              first_order: bool = False) -> tuple[Tensor, Tensor]:
    """Outer loss (mean cross entropy) and accuracy over tasks: support `[T,K,3,h,w]` positives,
    query `[T,Q,3,h,w]` with labels `[T,Q]` in {0,1}."""
    losses, correct = [], []
    for s, q, y in zip(support, query, labels, strict=True):
        adapted = adapt_params(model, s, create_graph=not first_order and torch.is_grad_enabled())
        logits = functional_call(model, adapted, (q,))
        losses.append(F.binary_cross_entropy_with_logits(logits, y.float()))
        correct.append(((logits > 0) == (y > 0.5)).float().mean())
    return torch.stack(losses).mean(), torch.stack(correct).mean()


# ---- data --------------------------------------------------------------------------------------
def to_input(images, size: tuple[int, int], device="cpu") -> Tensor:
    """uint8 `[N,h,w,3]` -> float `[N,3,H,W]` in [0,1] at the classifier's size (area averaging)."""
    x = resize_images(torch.as_tensor(np.ascontiguousarray(images)), *size).float() / 255.0
    return x.to(device)


class TaskSampler:
    """Draws meta-learning tasks from a `GoalExamples` file: (support, query, labels) tensors."""

    def __init__(self, examples: GoalExamples, config: ClassifierConfig, pairs: np.ndarray):
        self.examples, self.config = examples, config
        need = config.k + config.query
        self.tasks = [t for t in examples.tasks(need) if t[0] in set(pairs.tolist())
                      and len(examples.task_indices(*t)[1]) >= config.query]
        if not self.tasks:
            raise ConfigError(f"no task in {examples.split} has {need} positives and {config.query} negatives: "
                              f"make more scenes per pair")
        self.images = to_input(examples.images, (config.height, config.width))

    def sample(self, rng: np.random.Generator, n: int, device, augment: bool = False
               ) -> tuple[Tensor, Tensor, Tensor]:
        """n tasks: support `[n,K,3,h,w]`, query `[n,2Q,3,h,w]`, labels `[n,2Q]`; `augment`: each task's
        images get one random permutation of the colour channels (objects of unseen colours)."""
        cfg = self.config
        support, query, labels, perms = [], [], [], []
        for i in rng.integers(len(self.tasks), size=n):
            pos, neg = self.examples.task_indices(*self.tasks[i])
            pos, neg = rng.permutation(pos), rng.permutation(neg)
            support.append(pos[:cfg.k])
            query.append(np.concatenate([pos[cfg.k:cfg.k + cfg.query], neg[:cfg.query]]))
            labels.append(np.r_[np.ones(cfg.query), np.zeros(cfg.query)])
            perms.append(rng.permutation(3) if augment else np.arange(3))
        s, q = np.stack(support), np.stack(query)
        colours = lambda x: torch.stack([x[i][:, p] for i, p in enumerate(perms)])  # [n,m,3,h,w], channels permuted
        return (colours(self.images[s]).to(device), colours(self.images[q]).to(device),
                torch.as_tensor(np.stack(labels), dtype=torch.float32, device=device))


def split_pairs(n_pairs: int, val_fraction: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(training, validation) pair indices of a training file."""
    order = np.random.default_rng([seed, 9]).permutation(n_pairs)
    n_val = max(1, round(val_fraction * n_pairs)) if n_pairs > 1 else 0
    return np.sort(order[n_val:]), np.sort(order[:n_val])


class ClassifierRecipe:
    """The trainer's recipe for CAML: meta-batches of tasks; selected on held-out pairs' outer loss."""

    kind = "classifier"
    select = "val_loss"

    def __init__(self, data_path: str | Path, config: ClassifierConfig, seed: int = 0):
        import hashlib

        self.data_path, self.config, self.seed = str(data_path), config, seed
        examples = GoalExamples.load(data_path)
        train_pairs, val_pairs = split_pairs(len(examples.pair_list), config.val_fraction, seed)
        self.train_tasks = TaskSampler(examples, config, train_pairs)
        self.val_tasks = TaskSampler(examples, config, val_pairs if len(val_pairs) else train_pairs)
        self.val_batch = self.val_tasks.sample(np.random.default_rng([seed, 10]), config.eval_tasks, "cpu")
        self.fingerprint = hashlib.sha256(examples.images[:: max(1, len(examples.images) // 64)].tobytes()
                                          + examples.labels.tobytes()).hexdigest()[:16]

    def build(self) -> GoalClassifier:
        return GoalClassifier(self.config)

    def steps_per_epoch(self, batch_size: int) -> int:
        return max(1, len(self.train_tasks.tasks) // batch_size)

    def batch(self, ctx: StepContext):
        return self.train_tasks.sample(ctx.rng, ctx.batch_size, ctx.device, augment=self.config.augment)

    def loss(self, model: GoalClassifier, batch, ctx: StepContext) -> tuple[Tensor, dict]:
        loss, acc = caml_loss(model, *batch, first_order=self.config.first_order)
        return loss, {"outer_loss": loss.item(), "query_accuracy": acc.item()}

    def evaluate(self, model: GoalClassifier, log: Logger, step: int) -> dict:
        device = next(model.parameters()).device
        support, query, labels = (t.to(device) for t in self.val_batch)
        with torch.enable_grad():  # the inner step needs gradients even though the trainer evaluates without
            loss, acc = caml_loss(model, support, query, labels, first_order=True)
        metrics = {"val_loss": float(loss), "val_accuracy": float(acc)}
        log.scalars("val", metrics, step)
        return metrics

    def checkpoint_config(self) -> dict:
        return {"model": to_dict(self.config), "data": self.data_path, "relations": list(RELATIONS)}


def train_classifier(data_path: str | Path, out_dir: str | Path, training: ClassifierTraining | None = None,
                     progress: bool = True, overwrite: bool = False) -> TrainResult:
    """Meta-trains the goal classifier through the shared trainer into the checkpoint folder `out_dir`."""
    training = training or ClassifierTraining()
    recipe = ClassifierRecipe(data_path, training.model, training.train.seed)
    return train(recipe, out_dir, training.train, progress=progress, overwrite=overwrite)


def load_classifier(path: str | Path, device: str | torch.device = "cpu") -> GoalClassifier:
    """A meta-trained classifier (θ) in eval mode."""
    return load_model(path, GoalClassifier, ClassifierConfig, "classifier", device)


# ---- scorers: what the planning cost calls ------------------------------------------------------
class GoalScorer(ABC):
    """`prob(images [N,3,h,w] in [0,1]) -> [N]` success probability; `cost = -prob` (§5.4.2)."""

    size: tuple[int, int]

    @abstractmethod
    def prob(self, images: Tensor) -> Tensor:
        """Success probability `[...]` of images `[...,3,h,w]`."""

    def cost(self, images: Tensor) -> Tensor:
        return classifier_cost(self.prob(images))

    def _fit(self, images: Tensor) -> Tensor:
        if tuple(images.shape[-2:]) != tuple(self.size):
            images = F.interpolate(images.flatten(0, -4), size=self.size, mode="area").unflatten(0, images.shape[:-3])
        return images


class AdaptedClassifier(GoalScorer):
    """f(·; θ') of a network adapted to K goal images (`adapt`)."""

    def __init__(self, model: GoalClassifier, params: dict[str, Tensor]):
        self.model, self.params = model, {k: v.detach() for k, v in params.items()}
        self.size = (model.config.height, model.config.width)

    @torch.no_grad()
    def prob(self, images: Tensor) -> Tensor:
        x = self._fit(images.float())
        flat = x.reshape(-1, *x.shape[-3:])
        out = torch.cat([torch.sigmoid(functional_call(self.model, self.params, (c,))) for c in flat.split(512)])
        return out.reshape(x.shape[:-3])


def adapt(model: GoalClassifier, goal_images, device="cpu") -> AdaptedClassifier:
    """The meta-learned classifier adapted to goal images (uint8 `[K,h,w,3]`, any size): §5.4.2."""
    model = model.to(device)
    positives = to_input(goal_images, (model.config.height, model.config.width), device)
    with torch.enable_grad():
        params = adapt_params(model, positives)
    return AdaptedClassifier(model, params)


class ScratchRecipe:
    """The trainer's recipe for the from-scratch baseline: the K goal images (label 1) and the
    negatives (label 0) as one full batch, binary cross entropy with the positives weighted up so
    both labels count alike; `loss` on that same batch selects (there is nothing held out)."""

    kind = "classifier-scratch"
    select = "loss"
    fingerprint = "in-memory"

    def __init__(self, config: ClassifierConfig, images: Tensor, labels: Tensor):
        self.config, self.images, self.labels = config, images, labels
        n_pos = float(labels.sum())
        self.weight = torch.where(labels > 0.5, (len(labels) - n_pos) / max(n_pos, 1.0), 1.0)

    def build(self) -> GoalClassifier:
        return GoalClassifier(self.config)

    def steps_per_epoch(self, batch_size: int) -> int:
        return 1

    def batch(self, ctx: StepContext):
        return self.images, self.labels, self.weight

    def loss(self, model: GoalClassifier, batch, ctx: StepContext) -> tuple[Tensor, dict]:
        x, y, w = batch
        return F.binary_cross_entropy_with_logits(model(x), y, weight=w), {}

    def evaluate(self, model: GoalClassifier, log: Logger, step: int) -> dict:
        loss, _ = self.loss(model, self.batch(None), None)
        return {"loss": float(loss)}

    def checkpoint_config(self) -> dict:
        return {"model": to_dict(self.config)}


def train_from_scratch(config: ClassifierConfig, goal_images, negatives, steps: int = 300, lr: float = 3e-3,
                       seed: int = 0, device="cpu") -> AdaptedClassifier:
    """Baseline: the same network from a random initialisation, trained in memory through the shared
    trainer (Adam, `steps` full-batch steps) on the K goal images (uint8 `[K,h,w,3]`, label 1) and
    random scene images `negatives` (uint8 `[M,h,w,3]`, label 0)."""
    size = (config.height, config.width)
    x = torch.cat([to_input(goal_images, size, device), to_input(negatives, size, device)])
    y = torch.cat([torch.ones(len(goal_images)), torch.zeros(len(negatives))]).to(device)
    result = train(ScratchRecipe(config, x, y), None,
                   TrainConfig(steps=steps, batch_size=len(x), lr=lr, eval_every=steps, seed=seed,
                               device=str(device)), progress=False)
    return AdaptedClassifier(result.model, params_of(result.model))


class DistanceScorer(GoalScorer):
    """Baseline distance metric: the pixel distance (RMS over pixels and channels, at `size`) of an
    image to its nearest goal example; `prob` is 1 below the threshold τ = the largest distance of a
    goal example to its nearest other example (leave one out), else 0."""

    def __init__(self, goal_images, size: tuple[int, int] = (32, 32), device="cpu"):
        self.size = tuple(size)
        self.goals = to_input(goal_images, self.size, device)  # [K,3,h,w]
        if len(self.goals) < 2:
            raise ConfigError("the distance baseline needs at least two goal examples (its threshold is leave-one-out)")
        flat = self.goals.flatten(1)
        loo = torch.cdist(flat, flat) / np.sqrt(flat.shape[1]) + torch.eye(len(flat), device=flat.device) * 1e9
        self.threshold = float(loo.min(1).values.max())

    @torch.no_grad()
    def distance(self, images: Tensor) -> Tensor:
        x = self._fit(images.float())
        flat = x.reshape(-1, self.goals[0].numel())
        d = torch.cdist(flat, self.goals.flatten(1).to(flat.device)) / np.sqrt(self.goals[0].numel())
        return d.min(1).values.reshape(x.shape[:-3])

    def prob(self, images: Tensor) -> Tensor:
        return (self.distance(images) <= self.threshold).float()

    def cost(self, images: Tensor) -> Tensor:
        return self.distance(images)


@dataclass
class PredictedFrameCost:
    """The planning cost of a goal scorer on a video model's predictions: `scorer.cost` of the last
    predicted frame, `pred.images [B,H,3,h,w] -> [B]` (Visual Foresight §5.4.2: cost = -probability)."""

    scorer: GoalScorer

    def __call__(self, pred, goal=None) -> Tensor:
        return self.scorer.cost(pred.images[:, -1].float())
