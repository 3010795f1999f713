"""The one trainer: every learned model in vismpc trains through `train(recipe, out_dir, config)`.

A method supplies a `Recipe` (its model, batches, loss and evaluation); the trainer owns the rest:
seeding, device, precision (fp32 or bf16 autocast), the Adam optimiser and its schedule, budgets in
steps or epochs, best-on-validation selection, TensorBoard (`<out>/tensorboard`), the progress
bar, data-parallel training under `torchrun` and checkpoints.

Determinism and resume. Every step's randomness comes from the step number: `StepContext.rng`
(numpy) and `.generator` (torch) are seeded with (seed, step), epoch orders with (seed, epoch),
so the data order needs no state. Every `checkpoint_every` steps the run state (weights, optimiser,
best weights, torch RNG, history) is written atomically to `<out>/train_state.safetensors`; the
same command after a kill (even SIGKILL) resumes from it and ends with weights bitwise equal, on
CPU, to an uninterrupted run. The finished checkpoint (`model.safetensors`, `config.json`,
`meta.json`, best-on-validation weights) is written only when the budget is done, so a finished
checkpoint is never replaced by an unfinished or killed run. Same command again: nothing to do.

In memory: `out_dir=None` trains without writing anything (no checkpoint, resume state or
TensorBoard; one process; torch's global RNG is left as it was) and returns the trained model in
`TrainResult.model` — for small fits made at use time, e.g. the goal classifier trained from scratch
on a user's few examples.

Data parallel: under `torchrun --nproc_per_node N` (gloo on CPU, NCCL on CUDA) each process takes
its `ctx.shard` of the same global batch and gradients are averaged, so N processes train the
model that one process would with the same global batch (up to float summation order).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor, nn

from vismpc.checkpoint import load_checkpoint_meta, save_checkpoint
from vismpc.config import to_dict
from vismpc.device import describe_machine, resolve_device, resolve_precision
from vismpc.errors import CheckpointError, ConfigError, TrainingError

STATE_FILE = "train_state.safetensors"
TENSORBOARD = "tensorboard"


@dataclass(frozen=True)
class TrainConfig:
    """How to train; the defaults of each method's presets are its paper's settings where given.

    Budget: `steps` optimiser steps, or `epochs` passes over the recipe's data (steps = epochs x
    the recipe's steps per epoch); exactly one is non-zero. `patience` > 0 ends it earlier at a
    plateau of the validation value (a finished run; meta.json's `training.plateau` says when and why;
    with the cosine schedule the learning rate is then not yet decayed). `max_time_s` is only a safety
    cap: a run it cuts short says so in meta.json (`training.cut_short`). meta.json's
    `training.machines` names every machine (CPU, flags, cores, GPU, torch, device) that ran a part."""

    steps: int = 0
    epochs: int = 0
    batch_size: int = 16               # global batch, split across torchrun processes
    lr: float = 1e-3
    weight_decay: float = 0.0
    schedule: str = "constant"         # or "cosine": lr decays to 0 over the budget
    grad_clip: float = 0.0             # max gradient norm (0: none)
    precision: str = "fp32"            # "bf16": autocast (fp32 kept where numerics need it); "auto": bf16 where
                                       # the hardware does it natively (AMX, AVX512-BF16, CUDA), else fp32
    eval_every: int = 0                # steps between evaluations (0: every epoch, or 10 per run)
    checkpoint_every: int = 0          # steps between resume states (0: at every evaluation)
    log_every: int = 25
    max_time_s: float | None = None
    seed: int = 0
    device: str = "auto"
    threads: int = 0                   # torch intra-op threads (0: leave as is: torch's default, every core)
    channels_last: bool = False        # the model's weights (so its convolutions' activations) channels-last
    compile: bool = False              # torch.compile the model for the training steps (forward, and backward
                                       # through AOTAutograd); evaluation runs the same weights eagerly
    init: str = ""                     # a finished checkpoint of the same kind and shapes whose weights start
                                       # the run (fine-tuning, e.g. on aggregated data); "": the recipe's init
    patience: int = 0                  # stop at a plateau: when `patience` evaluations in a row have not
                                       # improved on the best validation value (0: train the whole budget)

    def __post_init__(self) -> None:
        if (self.steps > 0) == (self.epochs > 0) or self.steps < 0 or self.epochs < 0:
            raise ConfigError(f"train: give a budget of steps or of epochs (one of them > 0), got steps={self.steps}, "
                              f"epochs={self.epochs}")
        if self.batch_size < 1 or self.log_every < 1:
            raise ConfigError("train: batch_size and log_every must be >= 1")
        if self.patience < 0:
            raise ConfigError(f"train.patience must be >= 0 (0: no plateau stop), got {self.patience}")
        for name, low in (("lr", "> 0"), ("weight_decay", ">= 0"), ("grad_clip", ">= 0")):
            value = getattr(self, name)
            if not (math.isfinite(value) and (value > 0 if low == "> 0" else value >= 0)):
                raise ConfigError(f"train.{name} must be a finite number {low}, got {value!r}")
        if self.schedule not in ("constant", "cosine"):
            raise ConfigError(f"train.schedule must be constant or cosine, got {self.schedule!r}")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ConfigError(f"train.precision must be auto, fp32 or bf16, got {self.precision!r}")


@dataclass
class StepContext:
    """What a recipe's `batch`/`loss` get for one step: the step, its epoch and index in the
    epoch, seeded randomness, the device and this process's share of the global batch."""

    step: int
    epoch: int
    index: int
    total_steps: int
    seed: int
    batch_size: int
    device: torch.device
    rank: int = 0
    world: int = 1
    training: bool = True

    @cached_property
    def rng(self) -> np.random.Generator:
        """numpy randomness of this step, the same on every process and after a resume."""
        return np.random.default_rng([self.seed, 0, self.step])

    @cached_property
    def generator(self) -> torch.Generator:
        """torch (CPU) randomness of this step."""
        return torch.Generator().manual_seed(int(np.random.default_rng([self.seed, 1, self.step]).integers(2**62)))

    def permutation(self, n: int) -> np.ndarray:
        """This epoch's order of `n` items."""
        return np.random.default_rng([self.seed, 2, self.epoch]).permutation(n)

    def epoch_batch(self, n: int) -> np.ndarray:
        """The global batch of item indices `[<=batch_size]` of this step in this epoch's order of `n`
        items (an epoch of ceil(n / batch_size) steps ends with a partial batch)."""
        return self.permutation(n)[self.index * self.batch_size:(self.index + 1) * self.batch_size]

    def shard(self, x):
        """This process's share `x[rank::world]` of a global batch (array, tensor or list)."""
        return x[self.rank::self.world] if self.world > 1 else x


class Recipe(Protocol):
    """What a method gives the trainer. `kind` names the checkpoint; `select` the validation
    metric to minimise; `fingerprint` identifies the data (a resume on other data is refused)."""

    kind: str
    select: str
    fingerprint: str

    def build(self) -> nn.Module:
        """A fresh model (seeded by the trainer)."""

    def steps_per_epoch(self, batch_size: int) -> int:
        """Optimiser steps in one pass over the training data."""

    def batch(self, ctx: StepContext) -> Any:
        """This process's share of step `ctx.step`'s batch, on `ctx.device`."""

    def loss(self, model: nn.Module, batch: Any, ctx: StepContext) -> tuple[Tensor, dict[str, float]]:
        """(scalar loss to minimise, named parts to log)."""

    def evaluate(self, model: nn.Module, log: Logger, step: int) -> dict[str, float]:
        """Held-out metrics (must include `select`); may log images through `log`."""

    def checkpoint_config(self) -> dict:
        """config.json of the checkpoint (enough to rebuild the model)."""


@dataclass
class TrainResult:
    """The finished checkpoint folder (None for an in-memory run) and its meta.json content; `model`,
    the trained model with the best-on-validation weights, only for an in-memory run."""

    path: Path | None
    meta: dict
    model: nn.Module | None = None

    @property
    def metrics(self) -> dict:
        return self.meta.get("metrics", {})


class Logger:
    """TensorBoard scalars and images (process 0 only), plus a folder for sample files.

    TensorBoard logs are diagnostics, not results: if its writer fails (a full disk, no permission)
    one `vismpc: warning:` names the folder and training carries on without them; the checkpoint
    and the training state are still written (and a full disk stops there with one error line)."""

    def __init__(self, folder: Path | None, purge_step: int | None = None):
        self.folder = folder
        self.writer = None
        if folder is not None:
            from torch.utils.tensorboard import SummaryWriter

            _quiet_tensorboard_thread()
            try:
                self.writer = SummaryWriter(str(folder / TENSORBOARD), purge_step=purge_step)
            except OSError as exc:
                self._failed(exc)

    def _failed(self, exc: BaseException) -> None:
        """Warns once and stops logging to TensorBoard."""
        import warnings

        from vismpc.errors import VismpcWarning

        writer, self.writer = self.writer, None
        reason = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
        warnings.warn(f"{self.folder / TENSORBOARD}: TensorBoard logging stopped ({reason}); training goes on "
                      f"without it", VismpcWarning, stacklevel=3)
        if writer is not None:
            try:
                writer.close()
            except Exception:  # noqa: BLE001 - the writer already failed; its error was just reported
                pass

    def scalars(self, prefix: str, values: dict[str, float], step: int) -> None:
        if self.writer is not None:
            try:
                for k, v in values.items():
                    if isinstance(v, (int, float)) and not isinstance(v, bool):
                        self.writer.add_scalar(f"{prefix}/{k}", v, step)
            except OSError as exc:
                self._failed(exc)

    def image(self, name: str, image: np.ndarray, step: int) -> None:
        """An image `[H,W,3]` uint8 or float in [0,1]."""
        if self.writer is not None:
            try:
                self.writer.add_image(name, image, step, dataformats="HWC")
            except OSError as exc:
                self._failed(exc)

    def close(self) -> None:
        if self.writer is not None:
            try:
                self.writer.close()
            except OSError as exc:
                self._failed(exc)


def _quiet_tensorboard_thread() -> None:
    """TensorBoard's writer thread prints a traceback when a write fails and hands the error to the
    next call, which `Logger` turns into one warning: the thread's own traceback is not printed."""
    import threading

    from tensorboard.summary.writer.event_file_writer import _AsyncWriterThread

    previous = threading.excepthook
    if getattr(previous, "_vismpc_tensorboard", False):
        return

    def hook(args) -> None:
        if not (isinstance(args.thread, _AsyncWriterThread) and issubclass(args.exc_type, OSError)):
            previous(args)

    hook._vismpc_tensorboard = True
    threading.excepthook = hook


# ---- distributed --------------------------------------------------------------------------------
@dataclass
class _Processes:
    rank: int = 0
    world: int = 1

    @classmethod
    def start(cls, device: torch.device) -> _Processes:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls()
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        return cls(dist.get_rank(), dist.get_world_size())

    def average_gradients(self, params: list[nn.Parameter]) -> None:
        """Mean of the gradients over processes, in one flat all-reduce."""
        if self.world == 1:
            return
        import torch.distributed as dist

        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for p, g in zip(params, grads, strict=False):
            n = g.numel()
            p.grad = flat[offset:offset + n].view_as(p).clone()
            offset += n

    def barrier(self) -> None:
        if self.world > 1:
            import torch.distributed as dist

            dist.barrier()


def local_device(name: str) -> torch.device:
    """`resolve_device(name)`, on CUDA one GPU per torchrun process (LOCAL_RANK)."""
    device = resolve_device(name)
    if device.type == "cuda" and device.index is None and "LOCAL_RANK" in os.environ:
        device = torch.device("cuda", int(os.environ["LOCAL_RANK"]))
        torch.cuda.set_device(device)
    return device


# ---- run state (resume) -------------------------------------------------------------------------
def _optimizer_state(opt: torch.optim.Optimizer) -> tuple[dict[str, Tensor], dict]:
    """An optimiser's state_dict split into tensors and JSON (never pickled)."""
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, entries in sd["state"].items():
        for key, value in entries.items():
            if torch.is_tensor(value):
                tensors[f"optim.{pid}.{key}"] = value
            else:
                scalars[f"{pid}.{key}"] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _load_optimizer_state(opt: torch.optim.Optimizer, tensors: dict[str, Tensor], info: dict) -> None:
    state: dict[int, dict] = {}
    for name, value in tensors.items():
        if name.startswith("optim."):
            _, pid, key = name.split(".", 2)
            state.setdefault(int(pid), {})[key] = value
    for name, value in info["scalars"].items():
        pid, key = name.split(".", 1)
        state.setdefault(int(pid), {})[key] = value
    opt.load_state_dict({"state": state, "param_groups": info["param_groups"]})


def _write_state(path: Path, tensors: dict[str, Tensor], info: dict) -> None:
    """Serialised in memory, then written atomically (`vismpc.atomic`: a full disk is one WriteError
    naming the file, the last complete state kept)."""
    from safetensors.torch import save

    from vismpc.atomic import write_atomic

    write_atomic(path, save({k: v.detach().cpu().contiguous() for k, v in tensors.items()},
                            metadata={"state": json.dumps(info)}))


def _read_state(path: Path) -> tuple[dict[str, Tensor], dict]:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            info = json.loads(f.metadata()["state"])
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as exc:  # a torn or foreign file
        raise CheckpointError(f"{path}: unreadable training state ({type(exc).__name__}: {exc}); "
                              f"delete it to start this run again") from exc
    return tensors, info


# ---- the loop -----------------------------------------------------------------------------------
# settings added after checkpoints existed: at these defaults they are left out of the run key, so those
# checkpoints and resume states keep theirs
LATER_DEFAULTS = {"patience": 0}


def _lr(config: TrainConfig, step: int, total: int) -> float:
    if config.schedule == "constant":
        return config.lr
    return config.lr * 0.5 * (1 + math.cos(math.pi * min(step / total, 1.0)))


@contextmanager
def autocast(precision: str, device: torch.device) -> Iterator[None]:
    """bf16 autocast on CPU or CUDA for 'bf16' (and 'auto' where bf16 is native), nothing for 'fp32'."""
    if resolve_precision(precision, device) == "bf16":
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16):
            yield
    else:
        yield


def _load_init(model: torch.nn.Module, kind: str, path: Path) -> None:
    """Loads the weights of the finished `kind` checkpoint at `path` into `model`, strictly (one
    line naming the first tensor that does not fit)."""
    from vismpc.checkpoint import load_checkpoint

    if finished_meta(path) is None:
        raise ConfigError(f"train.init {path}: not a finished checkpoint folder")
    tensors, _, _ = load_checkpoint(path, kind)
    mine = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    theirs = {k: tuple(v.shape) for k, v in tensors.items()}
    if mine != theirs:
        k = (sorted(set(mine) ^ set(theirs)) or [k for k in mine if mine[k] != theirs[k]])[0]
        raise ConfigError(f"train.init {path}: its weights do not fit this model ({k}: model {mine.get(k, 'absent')}, "
                          f"checkpoint {theirs.get(k, 'absent')}); give the model settings it was trained with")
    model.load_state_dict(tensors)  # copied onto the model's device


def run_key(recipe: Recipe, config: TrainConfig, legacy: bool = False) -> str:
    """What makes two runs the same run: model config, training config (less how it executes: device,
    threads, memory format, compilation, and the time cap) and the data, by its fingerprint rather
    than the path it was named by, so the same command from another folder is the same run.
    `legacy`: the key as written before 2026-12-21 (with the dataset's path as given), still accepted."""
    execution = ("device", "threads", "channels_last", "compile", "max_time_s", "init")
    train = {k: v for k, v in to_dict(config).items()
             if k not in execution and not (k in LATER_DEFAULTS and v == LATER_DEFAULTS[k])}
    if config.init:  # the starting weights, by digest (not path), are part of the run; absent keeps old keys
        from vismpc.checkpoint import weights_digest

        train["init"] = weights_digest(config.init)
    model = recipe.checkpoint_config()
    if recipe.fingerprint and not legacy:
        model = {k: v for k, v in model.items() if k != "dataset"}
    return json.dumps({"kind": recipe.kind, "config": model, "train": train, "data": recipe.fingerprint},
                      sort_keys=True)


def same_run(stored: str | None, recipe: Recipe, config: TrainConfig) -> bool:
    """Whether a run key from a checkpoint or resume state is this run's (its current or legacy form)."""
    return stored is not None and stored in (run_key(recipe, config), run_key(recipe, config, legacy=True))


def finished_meta(out: Path) -> dict | None:
    """meta.json of a finished checkpoint folder, or None."""
    if not (out / "meta.json").exists():
        return None
    try:
        meta = load_checkpoint_meta(out)
    except CheckpointError:
        return None
    return meta if meta.get("training", {}).get("finished") else None


def train(recipe: Recipe, out_dir: str | Path | None, config: TrainConfig, progress: bool = True,
          overwrite: bool = False) -> TrainResult:
    """Trains `recipe` for `config`'s budget into the checkpoint folder `out_dir` (see the module
    docstring); returns the finished checkpoint. `overwrite` lets a run of another configuration
    replace a finished checkpoint there (the old one stays until the new one finishes).
    `out_dir=None`: in memory, the model comes back in `TrainResult.model`."""
    if out_dir is None:
        with torch.random.fork_rng(devices=[]):
            return _train(recipe, None, config, progress, overwrite)
    return _train(recipe, Path(out_dir), config, progress, overwrite)


def _train(recipe: Recipe, out: Path | None, config: TrainConfig, progress: bool, overwrite: bool) -> TrainResult:
    from tqdm import tqdm

    device = local_device(config.device)
    if config.threads:
        torch.set_num_threads(config.threads)
    procs = _Processes.start(device) if out is not None else _Processes()
    if config.batch_size % procs.world:
        raise ConfigError(f"train.batch_size {config.batch_size} must divide by the {procs.world} processes")
    key = run_key(recipe, config)
    finished = finished_meta(out) if out is not None else None
    if finished is not None and not overwrite:
        if same_run(finished["training"].get("run_key"), recipe, config):
            return TrainResult(out, finished)
        raise ConfigError(f"{out} holds a finished {finished.get('kind')} checkpoint of another configuration: "
                          f"choose another --out, or --overwrite (the old one is kept until the new run finishes)")
    state_path = out / STATE_FILE if out is not None else None

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        model = recipe.build()
    model = model.to(device, memory_format=torch.channels_last if config.channels_last else torch.preserve_format)
    step_model = torch.compile(model, dynamic=False) if config.compile else model  # shares model's parameters
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=config.lr, weight_decay=config.weight_decay)
    spe = max(1, recipe.steps_per_epoch(config.batch_size))
    total = config.steps or config.epochs * spe
    eval_every = config.eval_every or (spe if config.epochs else max(1, total // 10))
    ckpt_every = config.checkpoint_every or eval_every

    step, best, history, elapsed, best_tensors, machines = 0, None, [], 0.0, None, []
    if state_path is not None and state_path.exists():
        tensors, info = _read_state(state_path)
        if not same_run(info.get("run_key"), recipe, config):
            raise ConfigError(f"{state_path} belongs to an unfinished run of another configuration or dataset: "
                              f"use another --out, or delete that file to start over")
        model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")}, strict=True)
        _load_optimizer_state(opt, tensors, info["optimizer"])
        best_tensors = {k[5:]: v for k, v in tensors.items() if k.startswith("best.")} or None
        torch.set_rng_state(tensors["rng.torch"])
        step, best, history, elapsed = info["step"], info["best"], info["history"], info["elapsed_s"]
        machines = info.get("machines", [])
    elif config.init:
        _load_init(model, recipe.kind, Path(config.init))
    if step == 0:  # a fresh run: torch's global RNG (if a recipe uses it) starts from the seed
        torch.manual_seed(config.seed + 7919 * procs.rank)

    here = {**describe_machine(), "device": str(device), "processes": procs.world}
    if here not in machines:  # every machine that ran a part of it (a resumed run may move)
        machines.append(here)
    main = procs.rank == 0
    if main and out is not None:
        out.mkdir(parents=True, exist_ok=True)
    log = Logger(out if main else None, purge_step=step + 1 if step else None)
    bar = tqdm(total=total, initial=step, desc=f"train {recipe.kind}", disable=not (progress and main),
               dynamic_ncols=True, unit="step")
    start, cut_short, plateau, parts = time.perf_counter() - elapsed, None, None, {}

    def save_state() -> None:
        if not main or state_path is None:
            return
        tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
        opt_tensors, opt_info = _optimizer_state(opt)
        tensors.update(opt_tensors)
        if best_tensors is not None:
            tensors.update({f"best.{k}": v for k, v in best_tensors.items()})
        tensors["rng.torch"] = torch.get_rng_state()
        _write_state(state_path, tensors, {"run_key": key, "step": step, "best": best, "history": history,
                                           "elapsed_s": time.perf_counter() - start, "optimizer": opt_info,
                                           "machines": machines})

    model.train()
    try:
        while step < total:
            ctx = StepContext(step, step // spe, step % spe, total, config.seed, config.batch_size, device,
                              procs.rank, procs.world)
            for group in opt.param_groups:
                group["lr"] = _lr(config, step, total)
            batch = recipe.batch(ctx)
            with autocast(config.precision, device):
                loss, parts = recipe.loss(step_model, batch, ctx)
            if not torch.isfinite(loss.detach()):
                kept = f"; the last resume state in {out} is kept" if out is not None else ""
                raise TrainingError(f"{recipe.kind}: the loss became {float(loss)} at step {step + 1}{kept} "
                                    f"(try a lower train.lr, or train.precision=fp32)")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            procs.average_gradients(params)
            if config.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
            opt.step()
            step += 1
            bar.update(1)
            if step % config.log_every == 0 or step == 1:
                log.scalars("train", {"loss": float(loss.detach()), **parts, "lr": opt.param_groups[0]["lr"]}, step)
                bar.set_postfix(loss=f"{float(loss.detach()):.4g}", best=f"{best['value']:.4g}" if best else "-")
            if config.max_time_s is not None and time.perf_counter() - start > config.max_time_s and step < total:
                cut_short = f"the {config.max_time_s:g} s time cap stopped it at step {step} of {total}"
            if step % eval_every == 0 or step == total or cut_short:
                model.eval()
                with torch.no_grad():
                    metrics = recipe.evaluate(model, log, step)
                model.train()
                if recipe.select not in metrics:
                    raise ConfigError(f"{recipe.kind}: evaluation gave no {recipe.select!r} to select the best "
                                      f"model on")
                log.scalars("val", metrics, step)
                history.append({"step": step, **metrics})
                value = float(metrics[recipe.select])
                if best is None or (math.isfinite(value) and value <= best["value"]):
                    best = {"value": value, "step": step, "metrics": metrics}
                    best_tensors = {k: v.detach().clone().cpu() for k, v in model.state_dict().items()}
                since = sum(h["step"] > best["step"] for h in history)
                if config.patience and since >= config.patience and step < total:
                    plateau = (f"{recipe.select} had not improved on step {best['step']}'s {best['value']:.5g} for "
                               f"{since} evaluations (patience {config.patience}): stopped at step {step} of {total}")
            if step % ckpt_every == 0 or step == total or cut_short or plateau:
                save_state()
            if cut_short or plateau:
                break
    finally:
        bar.close()
        log.close()
    train_s = time.perf_counter() - start
    meta = {"dataset_fingerprint": recipe.fingerprint, "metrics": best["metrics"] if best else {},
            "training": {"finished": True, "run_key": key, "config": to_dict(config), "steps": step,
                         "total_steps": total, "steps_per_epoch": spe, "epochs": round(step / spe, 3),
                         "best_step": best["step"] if best else None, "select": recipe.select,
                         "cut_short": cut_short, "plateau": plateau, "train_time_s": round(train_s, 1),
                         "processes": procs.world, "machines": machines,
                         "precision": resolve_precision(config.precision, device), "history": history}}
    if out is None:
        if best_tensors is not None:
            model.load_state_dict(best_tensors)
        return TrainResult(None, {"kind": recipe.kind, **meta}, model.eval())
    if main:
        save_checkpoint(out, best_tensors if best_tensors is not None else model.state_dict(),
                        recipe.checkpoint_config(), kind=recipe.kind, meta=meta)
        state_path.unlink(missing_ok=True)
    procs.barrier()
    return TrainResult(out, {"kind": recipe.kind, **meta})


def describe_training(meta: dict) -> str:
    """One line for reports: steps, epochs, time and whether a time cap cut the run short."""
    t = meta.get("training", {})
    if not t:
        return "trained before the shared trainer (no budget recorded)"
    line = f"{t['steps']} steps ({t['epochs']:g} epochs), {t['train_time_s'] / 60:.1f} min"
    line += f" in {t['precision']}" if t.get("precision") else ""
    if machines := t.get("machines"):
        line += " on " + " + ".join(dict.fromkeys(m["gpu"] if str(m.get("device", "")).startswith("cuda") and m["gpu"]
                                                  else f"{m['cpu']} ({m['cores']} cores)" for m in machines))
    line += f"; stopped at a plateau: {t['plateau']}" if t.get("plateau") else ""
    return line + (f"; CUT SHORT: {t['cut_short']}" if t.get("cut_short") else "")
