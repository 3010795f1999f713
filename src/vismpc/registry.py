"""The method registry: a method name -> its presets (config + training budget), how it trains,
how a checkpoint becomes a world model, its default cost and planner. The CLI and the library look
methods up here, so adding a method is one package under `vismpc/methods/` and one `register(...)`
call; `method_of(folder)` says which method trained a checkpoint folder, for every entry point.

    from vismpc.registry import get_method, method_of
    m = get_method("sna")
    result = m.train(data="runs/data/angled.zarr", out="runs/sna", preset="cpu", overrides={"train.steps": 100})
    world = method_of("runs/sna").world_model("runs/sna", env)

One vocabulary: a method's `name` ("gt3d", "sds", "transporter2d") is what users type and what
code compares; its `label` ("GT-3D", "SDS", "Transporter 2D") is the papers' spelling, shown in
tables and stored in keypoint checkpoints; `get_method` accepts either.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vismpc.config import Presets, override
from vismpc.errors import CheckpointError, ConfigError

# train_fn(data, out, config, inputs, progress, overwrite) -> vismpc.train.TrainResult
TrainFn = Callable[..., Any]
# world_model_fn(checkpoint, env, device, precision, **options) -> a WorldModel
WorldModelFn = Callable[..., Any]


@dataclass(frozen=True)
class Method:
    """One trainable method. `fixed` are overrides the method implies (e.g. the video model kind);
    `inputs` names extra paths its training needs (e.g. "descriptors"); `label` is its name in the
    papers' tables (default: `name`); `planner` the planner it plans with by default (a name in
    `vismpc.planning.PLANNERS`); `ground_truth`: its world model reads the simulator's object
    points (GT-3D), so envs are wrapped in `vismpc.envs.wrappers.GroundTruthPoints` for it."""

    name: str
    family: str
    summary: str
    presets: Presets
    default_preset: str
    train_fn: TrainFn
    fixed: Mapping[str, Any] = field(default_factory=dict)
    inputs: tuple[str, ...] = ()
    world_model_fn: WorldModelFn | None = None
    default_cost_fn: Callable[[], Any] | None = None
    label: str = ""
    planner: str = "cem"
    ground_truth: bool = False

    def __post_init__(self) -> None:
        if not self.label:
            object.__setattr__(self, "label", self.name)

    def config(self, preset: str | None = None, overrides: Mapping[str, Any] | None = None) -> Any:
        """The method's full config: defaults, then the preset, then its fixed keys, then `overrides`."""
        cfg = self.presets.make(preset or self.default_preset)
        cfg = override(cfg, self.fixed) if self.fixed else cfg
        bad = sorted(set(overrides or {}) & set(self.fixed))
        if bad:
            raise ConfigError(f"{self.name}: {', '.join(bad)} is fixed by the method (choose another method instead)")
        return override(cfg, overrides) if overrides else cfg

    def train(self, data: str | Path, out: str | Path, preset: str | None = None,
              overrides: Mapping[str, Any] | None = None, inputs: Mapping[str, Any] | None = None,
              progress: bool = True, overwrite: bool = False):
        """Trains through the shared trainer; returns its TrainResult."""
        inputs = dict(inputs or {})
        missing = [k for k in self.inputs if inputs.get(k) is None]
        if missing:
            raise ConfigError(f"{self.name} needs --{missing[0]} (a checkpoint folder)")
        return self.train_fn(Path(data), Path(out), self.config(preset, overrides), inputs, progress, overwrite)

    @property
    def plans(self) -> bool:
        """Whether the method is a world model that can be planned with."""
        return self.world_model_fn is not None

    def world_model(self, checkpoint: str | Path, env, device: str = "cpu", precision: str = "fp32", **options):
        """The method's WorldModel for `env` from a checkpoint it trained; `options` are its own
        (video: `repeat`, `compile`)."""
        if self.world_model_fn is None:
            raise ConfigError(f"{self.name} is not a world model (it is trained as a part of another method)")
        return self.world_model_fn(Path(checkpoint), env, device, precision, **options)

    def default_cost(self):
        """The cost the method plans with by default (the paper's)."""
        if self.default_cost_fn is None:
            raise ConfigError(f"{self.name} has no planning cost of its own")
        return self.default_cost_fn()


METHODS: dict[str, Method] = {}
RENAMED = {"video": "dna, sna or sna_all", "dynamics": "gt3d, ds, sds, wds or wsds"}


def register(method: Method) -> Method:
    """Adds a method (its name must be new)."""
    if method.name in METHODS:
        raise ConfigError(f"method {method.name!r} is registered twice")
    METHODS[method.name] = method
    return method


def get_method(name: str) -> Method:
    """The registered method `name` (case-insensitive; 'GT-3D' is 'gt3d'), else a one-line error."""
    _register_builtin()
    key = name.lower().replace("-", "").replace(" ", "")
    if key in RENAMED:
        raise ConfigError(f"`{name}` is no longer a method name: train one of {RENAMED[key]} "
                          f"(e.g. `vismpc train {RENAMED[key].split(',')[0]} --data ... --out ...`)")
    if key not in METHODS:
        raise ConfigError(f"unknown method {name!r}: choose one of {', '.join(METHODS)}")
    return METHODS[key]


def method_names() -> list[str]:
    _register_builtin()
    return list(METHODS)


def method_of(checkpoint: str | Path) -> Method:
    """The method that wrote the checkpoint folder `checkpoint` (a `vismpc train` --out folder),
    read from its config (no weights are loaded), else a one-line CheckpointError."""
    import json

    folder = Path(checkpoint)
    if not folder.is_dir():
        raise CheckpointError(f"{folder}: no such checkpoint folder")
    try:
        if (folder / "dynamics" / "config.json").is_file():  # a keypoint method's folder (its parts inside)
            return get_method(json.loads((folder / "dynamics" / "config.json").read_text())["method"])
        meta = json.loads((folder / "meta.json").read_text())
        kind = meta["kind"]
        if kind == "dynamics":
            raise CheckpointError(f"{folder}: the dynamics part of a {meta.get('method', 'keypoint')} model; "
                                  f"give the folder above it (with descriptors/, keypoints/, dynamics/)")
        if kind == "video":
            return get_method(json.loads((folder / "config.json").read_text())["model"]["model"])
        return get_method(kind)
    except FileNotFoundError as exc:
        raise CheckpointError(f"{folder}: not a checkpoint folder (no {Path(exc.filename).name}; give a folder "
                              f"written by `vismpc train`)") from exc
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{folder}: unreadable checkpoint config ({type(exc).__name__}: {exc})") from exc
    except ConfigError as exc:
        raise CheckpointError(f"{folder}: written by no registered method ({exc})") from exc


# ---- the built-in methods ---------------------------------------------------------------------------
def _train_video(data, out, cfg, inputs, progress, overwrite):
    from vismpc.methods.video.model import train_video

    return train_video(data, out, cfg, progress=progress, overwrite=overwrite)


def _video_world(checkpoint, env, device, precision, repeat: int = 1, compile: bool = False):
    """A DNA/SNA checkpoint as a `VideoWorldModel`, each planned action held `repeat` steps, for
    `env`'s observation images (a vismpc scene's size; 64x64 when `env` is None or another env:
    `plan_in_env` sets it from the env's first observation)."""
    from vismpc.device import resolve_device
    from vismpc.methods.video.model import load_video_model
    from vismpc.methods.video.world import VideoWorldModel

    dev = resolve_device(device)
    config = getattr(getattr(env, "unwrapped", env), "config", None)
    size = (config.height, config.width) if hasattr(config, "height") else (64, 64)
    return VideoWorldModel(load_video_model(checkpoint, dev), obs_size=size, repeat=repeat, device=dev,
                           precision=precision, compile=compile)


def _video_cost():
    from vismpc.costs import PixelDistanceCost

    return PixelDistanceCost(kind="expected")


def _train_registration(data, out, cfg, inputs, progress, overwrite):
    from vismpc.methods.video.registration import train_registration

    return train_registration(data, out, cfg, progress=progress, overwrite=overwrite)


def _train_classifier(data, out, cfg, inputs, progress, overwrite):
    from vismpc.methods.classifier.model import train_classifier

    return train_classifier(data, out, cfg, progress=progress, overwrite=overwrite)


def _train_transporter(data, out, cfg, inputs, progress, overwrite):
    from vismpc.methods.transporter.model import train_transporter

    return train_transporter(data, out, cfg, progress=progress, overwrite=overwrite)


def _train_descriptors(data, out, cfg, inputs, progress, overwrite):
    from vismpc.methods.keypoints.descriptors import train_descriptors

    return train_descriptors(data, out, cfg, progress=progress, overwrite=overwrite)


def _keypoint_trainer(method: str) -> TrainFn:
    def train_fn(data, out, cfg, inputs, progress, overwrite):
        from vismpc.data.store import EpisodeStore
        from vismpc.methods.keypoints.descriptors import load_descriptor_net
        from vismpc.methods.keypoints.training import train_keypoint_method
        from vismpc.train import TrainResult, finished_meta

        net, eta = None, 1.0
        if inputs.get("descriptors") is not None:
            net, dcfg = load_descriptor_net(inputs["descriptors"], "cpu")
            eta = float(dcfg["loss"]["eta"])
        train_keypoint_method(EpisodeStore.open(data), method, out, cfg, net, eta, progress=progress,
                              overwrite=overwrite, descriptors=inputs.get("descriptors"),
                              transporter=getattr(cfg, "transporter", None) or None)
        return TrainResult(out / "dynamics", finished_meta(out / "dynamics") or {})
    return train_fn


def _keypoint_world(method: str) -> WorldModelFn:
    def world_fn(folder, env, device, precision, **options):
        """A method folder (`keypoints/`, `dynamics/`) as a world model; the descriptor network is
        the one its dynamics config names, else `folder/descriptors`. GT-3D reads
        obs["ground_truth"]: run it in an env wrapped in `vismpc.envs.wrappers.GroundTruthPoints`."""
        import json

        from vismpc.methods.keypoints.world import KeypointModelFactory

        descriptors, transporter = None, None
        if method.startswith("Transporter"):  # the frozen Transporter its dynamics config names
            config = json.loads((folder / "dynamics" / "config.json").read_text())
            transporter = Path(config.get("transporter") or folder / "transporter")
        elif method != "GT-3D":
            config = json.loads((folder / "dynamics" / "config.json").read_text())
            descriptors = Path(config.get("descriptors") or folder / "descriptors")
        return KeypointModelFactory(folder / "dynamics", folder / "keypoints", descriptors, precision, str(device),
                                    transporter)(env)
    return world_fn


def _train_autoencoder(data, out, cfg, inputs, progress, overwrite):
    from vismpc.methods.autoencoder.model import train_autoencoder

    return train_autoencoder(data, out, cfg, progress=progress, overwrite=overwrite)


def _autoencoder_world(checkpoint, env, device, precision, **options):
    from vismpc.methods.autoencoder.model import AutoencoderModelFactory

    return AutoencoderModelFactory(checkpoint, precision, str(device))(env)


def _keypoint_cost():
    from vismpc.methods.keypoints.world import KeypointLatentCost

    return KeypointLatentCost()


_DONE = {"builtin": False}


def _register_builtin() -> None:
    if _DONE["builtin"]:
        return
    _DONE["builtin"] = True
    from vismpc.methods.autoencoder import model as autoencoder
    from vismpc.methods.classifier import model as classifier
    from vismpc.methods.keypoints import descriptors, dynamics, training
    from vismpc.methods.transporter import model as transporter
    from vismpc.methods.video import model as video
    from vismpc.methods.video import registration

    for name, summary in (("dna", "Visual Foresight DNA: warps the previous frame by a predicted flow (eq. 1)"),
                          ("sna", "Visual Foresight SNA: composites the warped frame with the context frame (eq. 4)"),
                          ("sna_all", "SNA over the context frame and every previous frame (eq. 3)")):
        register(Method(name, "video", summary, video.PRESETS, "cpu", _train_video, {"model.model": name},
                        world_model_fn=_video_world, default_cost_fn=_video_cost))
    register(Method("registration", "video", "Visual Foresight's registration network R (§5.3), self-supervised "
                    "on the same data; re-localises designated pixels in closed loop", registration.PRESETS, "cpu",
                    _train_registration))
    register(Method("classifier", "video", "Visual Foresight's few-shot goal classifier (§5.4), meta-learned with "
                    "CAML on goal examples (`vismpc dataset goals`); a cost from ~5 goal images",
                    classifier.PRESETS, "cpu", _train_classifier))
    register(Method("transporter", "keypoints", "the Transporter keypoint autoencoder (Kulkarni et al.), the keypoint "
                    "paper's baseline: unsupervised image keypoints from frame pairs", transporter.PRESETS, "cpu",
                    _train_transporter))
    register(Method("descriptors", "keypoints", "dense correspondence descriptors, self-supervised from two views "
                    "(keypoint paper eqs. 9-14); needed by ds, sds, wds, wsds", descriptors.PRESETS, "small",
                    _train_descriptors))
    for name, label, summary in (("gt3d", "GT-3D", "ground-truth 3-D object points + dynamics (baseline)"),
                                 ("ds", "DS", "50 random descriptor keypoints + dynamics"),
                                 ("sds", "SDS", "5 confident, spread, rigid descriptor keypoints + dynamics"),
                                 ("wds", "WDS", "DS with the learnt convex combination of eq. 3"),
                                 ("wsds", "WSDS", "SDS with the learnt convex combination of eq. 3")):
        register(Method(name, "keypoints", summary, dynamics.PRESETS, "cpu", _keypoint_trainer(label),
                        inputs=() if name == "gt3d" else ("descriptors",), world_model_fn=_keypoint_world(label),
                        default_cost_fn=_keypoint_cost, label=label, planner="mppi", ground_truth=name == "gt3d"))
    # variants of the paper's method without depth: one camera, image-plane keypoints
    register(Method("descriptors2d", "keypoints", "variant: descriptors from synthetic warps (homography, crop, colour "
                    "jitter) of one camera's frames, no depth (--set camera=NAME); for sds2d", descriptors.WARP_PRESETS,
                    "small", _train_descriptors))
    register(Method("sds2d", "keypoints", "variant: SDS in the image plane, 2-D keypoints [K,2] without depth or "
                    "cameras + dynamics (no SE(2) augmentation)", dynamics.PRESETS, "cpu", _keypoint_trainer("SDS-2D"),
                    {"model.augment": False, "model.relative": False}, inputs=("descriptors",),
                    world_model_fn=_keypoint_world("SDS-2D"), default_cost_fn=_keypoint_cost, label="SDS-2D",
                    planner="mppi"))
    # the keypoint paper's latent-state baselines (Appendix 9.3, Table 2)
    for name, label, dims in (("transporter2d", "Transporter 2D", 2), ("transporter3d", "Transporter 3D", 3)):
        where = "image points [6,2]" if dims == 2 else "world points [6,3] lifted with depth"
        fixed = {"model.augment": False, "model.relative": False} if dims == 2 else {}
        register(Method(name, "keypoints", f"baseline: a frozen Transporter's keypoints as {where} + dynamics "
                        "(--set transporter=FOLDER of `vismpc train transporter`)", training.TRANSPORTER_PRESETS,
                        "cpu", _keypoint_trainer(label), fixed, world_model_fn=_keypoint_world(label),
                        default_cost_fn=_keypoint_cost, label=label, planner="mppi"))
    register(Method("autoencoder", "keypoints", "baseline: a convolutional autoencoder trained jointly with the "
                    "dynamics on its 64-d latent (eq. 1 + image reconstruction)", autoencoder.PRESETS, "cpu",
                    _train_autoencoder, world_model_fn=_autoencoder_world, default_cost_fn=_keypoint_cost,
                    label="Autoencoder", planner="mppi"))
