"""The zarr v3 episode store: per-step arrays flattened over episodes, plus `meta/episode_ends`.

Layout (N steps in all, E episodes, O objects):
  data/rgb/<camera>      [N,h,w,3] uint8
  data/depth/<camera>    [N,h,w]   float16, metres along the optical axis
  data/action            [N,A]     float32, action[t] is taken after frame t (0 on an episode's last frame)
  data/robot             [N,R]     float32, pusher (x, y, vx, vy); an external env's proprioceptive vector
  data/object_pose       [N,O,7]   float32, ground truth (x, y, z, qw, qx, qy, qz): evaluation only
  data/object_points     [N,O,4,3] float32, ground-truth world points on each object: evaluation only
  data/object_contacts   [N,O,2]   uint8, ground truth: object touches (the pusher, another object);
                                   evaluation only, absent from datasets collected before it existed
  data/object_lifted     [N,O]     uint8, ground truth, gripper scenes only: the object is off the
                                   table and held by both fingers (a grasp); evaluation only
  data/object_pixels     [N,O,2]   float32, ground truth of an external env (its ground-truth hook,
                                   `vismpc.envs.ground_truth`): each object's (row, col) in the first
                                   camera's image; evaluation only
  (the object_* arrays are optional: a store of an external env without simulator ground truth,
  `n_objects=0`, has none of the first four, and object_pixels only with a hook;
  `ground_truth_keys` lists those present)
  meta/episode_ends      [E]       int64, exclusive end step of each episode
  meta/episode_seeds     [E]       int64, seed each episode was collected with
Root attributes: schema version, env config, camera parameters, collection settings.

Durability: an append writes every data array first and `episode_ends` last, with chunks of one
episode; zarr writes each file atomically. Integrity: every chunk is zstd-compressed with zstd's
content checksum (a flipped byte fails to read) and written even when it holds only the fill
value, so a chunk file missing from committed rows is detected and never read as zeros (datasets
made before this, without the `integrity` attribute, are read as they are). Arrays grow by
doubling, so they usually hold more rows than are committed; rows past the last committed end
(and meta slots holding the fill value -1) are invisible on read and overwritten by the next
append, so a crash loses at most the episode in flight.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path

import numpy as np
import zarr

from vismpc.atomic import write_error
from vismpc.errors import DatasetError, WriteError

SCHEMA_VERSION = 1
STORE_KIND = "vismpc-episodes"
GROUND_TRUTH_KEYS = ("object_pose", "object_points", "object_contacts", "object_lifted", "object_pixels")
PIXEL_MOTION_PX = 0.5  # an object "moves" in a step when its ground-truth pixel moves more than this
_UNCOMMITTED = -1  # fill value of meta arrays: a slot whose write never finished
INTEGRITY = 1  # attribute `integrity`: chunks checksummed and always written (see the module docstring)


def _ensure_capacity(arr: zarr.Array, rows: int) -> None:
    """Grows an array's first axis to hold `rows`, doubling so that resizes stay rare."""
    if arr.shape[0] < rows:
        arr.resize((max(rows, 2 * arr.shape[0], arr.chunks[0]), *arr.shape[1:]))


def _array_specs(cameras: list[dict], action_dim: int, robot_dim: int, n_objects: int,
                 depth: bool, grasp: bool = False, object_pixels: int = 0) -> dict[str, tuple[tuple[int, ...], str]]:
    """Per-step array name -> (shape of one step, dtype)."""
    specs = {}
    for cam in cameras:
        specs[f"rgb/{cam['name']}"] = ((cam["height"], cam["width"], 3), "uint8")
        if depth:
            specs[f"depth/{cam['name']}"] = ((cam["height"], cam["width"]), "float16")
    specs["action"] = ((action_dim,), "float32")
    specs["robot"] = ((robot_dim,), "float32")
    if n_objects > 0:  # simulator ground truth: absent for external envs without it
        specs["object_pose"] = ((n_objects, 7), "float32")
        specs["object_points"] = ((n_objects, 4, 3), "float32")
        specs["object_contacts"] = ((n_objects, 2), "uint8")
        if grasp:
            specs["object_lifted"] = ((n_objects,), "uint8")
    if object_pixels > 0:  # an external env's ground-truth hook
        specs["object_pixels"] = ((object_pixels, 2), "float32")
    return specs


_HEADER_KEYS = ("arrays", "cameras", "episode_length")  # written with kind and schema_version at creation


def _header_specs(path: Path, attrs: dict) -> dict[str, tuple[tuple[int, ...], str]]:
    """The per-step array specs of a store's header, after checking that the header's arrays,
    cameras and episode length are well formed and agree (one line naming what is wrong)."""
    bad = f"{path}/zarr.json: malformed dataset header"
    arrays, cameras, length = attrs["arrays"], attrs["cameras"], attrs["episode_length"]
    ok = isinstance(arrays, dict) and all(
        isinstance(v, list) and len(v) == 2 and isinstance(v[0], list) and isinstance(v[1], str)
        and all(isinstance(d, int) and d > 0 for d in v[0]) for v in arrays.values())
    if not ok:
        raise DatasetError(f"{bad}: 'arrays' must map names to [shape, dtype]")
    if not isinstance(length, int) or length < 1:
        raise DatasetError(f"{bad}: 'episode_length' must be a positive integer, got {length!r}")
    if not isinstance(cameras, list) or not all(isinstance(c, dict) and isinstance(c.get("name"), str)
                                                for c in cameras):
        raise DatasetError(f"{bad}: 'cameras' must be a list of camera records with names")
    missing = [c["name"] for c in cameras if f"rgb/{c['name']}" not in arrays]
    if missing or not {"action", "robot"} <= set(arrays):
        what = f"camera {missing[0]!r} has no rgb array" if missing else "no action or robot array"
        raise DatasetError(f"{bad}: {what}")
    return {k: (tuple(v[0]), v[1]) for k, v in arrays.items()}


class EpisodeStore:
    """A dataset of episodes on disk. Create with `create`, open with `open`; append with `append`."""

    def __init__(self, path: Path, group: zarr.Group, writable: bool):
        self.path, self._group, self.writable = path, group, writable
        self.attrs = dict(group.attrs)
        missing = [k for k in _HEADER_KEYS if k not in self.attrs]
        if missing:
            raise DatasetError(f"{path}/zarr.json: incomplete dataset header (no {', '.join(missing)})")
        self.specs = _header_specs(path, self.attrs)
        self._arrays = {k: self._node(f"data/{k}") for k in self.specs}
        self._ends = self._node("meta/episode_ends")
        self._seeds = self._node("meta/episode_seeds")
        self._validate()
        self.episode_ends = self._committed_ends()

    # ---- construction ------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, *, cameras: list[dict], action_dim: int, robot_dim: int, n_objects: int,
               depth: bool, episode_length: int, attrs: dict, grasp: bool = False,
               object_pixels: int = 0) -> EpisodeStore:
        """A new, empty store; `attrs` (JSON-able: env config, collection settings) is kept with it;
        `object_pixels`: objects a ground-truth hook gives (`data/object_pixels`; 0: none).

        Built in a hidden sibling folder and renamed into place, so `path` never holds a half-made store
        (a crash during creation leaves nothing there to open or resume)."""
        path = Path(path)
        if path.exists():
            raise DatasetError(f"{path}: already exists; open it to append or choose another path")
        specs = _array_specs(cameras, action_dim, robot_dim, n_objects, depth, grasp, object_pixels)
        building = path.with_name(f".{path.name}.creating-{os.getpid()}")
        shutil.rmtree(building, ignore_errors=True)
        codec = {"compressors": zarr.codecs.ZstdCodec(level=3, checksum=True), "config": {"write_empty_chunks": True}}
        # (the config is not stored with the array: `_node` sets it again whenever the store is opened)
        try:  # a failure (a full disk) removes the hidden folder and is one line naming `path`
            group = zarr.open_group(str(building), mode="w-", zarr_format=3)
            for name, (shape, dtype) in specs.items():
                group.create_array(f"data/{name}", shape=(0, *shape), chunks=(episode_length, *shape), dtype=dtype,
                                   fill_value=0, **codec)
            for name in ("episode_ends", "episode_seeds"):  # the first chunk written at once: its loss is detectable
                meta = group.create_array(f"meta/{name}", shape=(4096,), chunks=(4096,), dtype="int64",
                                          fill_value=_UNCOMMITTED, **codec)
                meta[:] = np.full(4096, _UNCOMMITTED, dtype=np.int64)
            group.attrs.update({"schema_version": SCHEMA_VERSION, "kind": STORE_KIND, "cameras": cameras,
                                "arrays": {k: [list(s), d] for k, (s, d) in specs.items()},
                                "episode_length": episode_length,
                                "ground_truth_keys": [k for k in GROUND_TRUTH_KEYS if k in specs],
                                "integrity": INTEGRITY,
                                **json.loads(json.dumps(attrs))})
            os.rename(building, path)
        except BaseException as exc:
            shutil.rmtree(building, ignore_errors=True)
            if isinstance(exc, OSError):
                raise write_error(path, exc) from exc
            raise
        return cls(path, zarr.open_group(str(path), mode="r+", zarr_format=3), writable=True)

    @classmethod
    def open(cls, path: str | Path, mode: str = "r") -> EpisodeStore:
        """Opens and validates a store ('r' read-only, 'a' to append: drops uncommitted data first)."""
        path = Path(path)
        if not path.exists():
            raise DatasetError(f"{path}: no such dataset")
        if not path.is_dir():
            raise DatasetError(f"{path}: is a file, not a vismpc dataset folder")
        if not (path / "zarr.json").is_file():
            raise DatasetError(f"{path}: not a zarr v3 store (no zarr.json); not a vismpc dataset")
        try:
            group = zarr.open_group(str(path), mode="r+" if mode == "a" else "r", zarr_format=3)
            attrs = dict(group.attrs)
        except Exception as exc:  # zarr raises many kinds on bad metadata
            raise DatasetError(f"{path}/zarr.json: unreadable zarr metadata ({type(exc).__name__}: {exc})") from exc
        if attrs.get("kind") != STORE_KIND:
            raise DatasetError(f"{path}: a zarr store but not a vismpc dataset (no kind={STORE_KIND!r} attribute)")
        if attrs.get("schema_version") != SCHEMA_VERSION:
            raise DatasetError(f"{path}: schema version {attrs.get('schema_version')!r}, this vismpc reads "
                               f"version {SCHEMA_VERSION}")
        store = cls(path, group, writable=mode == "a")
        if mode == "a":
            store._drop_uncommitted()
        return store

    def _node(self, name: str) -> zarr.Array:
        try:
            with zarr.config.set({"array.write_empty_chunks": True}):  # the array keeps it for its writes
                return self._group[name]
        except Exception as exc:
            raise DatasetError(f"{self.path}/{name}: missing or unreadable ({type(exc).__name__}: {exc})") from exc

    # ---- validation and recovery -------------------------------------------------------------
    def _validate(self) -> None:
        for name, (shape, dtype) in self.specs.items():
            arr = self._arrays[name]
            if tuple(arr.shape[1:]) != shape or str(arr.dtype) != dtype:
                raise DatasetError(f"{self.path}/data/{name}: expected [N,{','.join(map(str, shape))}] {dtype}, "
                                   f"found {list(arr.shape)} {arr.dtype}")
        for arr, name in ((self._ends, "episode_ends"), (self._seeds, "episode_seeds")):
            if arr.ndim != 1 or str(arr.dtype) != "int64":
                raise DatasetError(f"{self.path}/meta/{name}: expected [E] int64, found {list(arr.shape)} {arr.dtype}")

    def _committed_ends(self) -> np.ndarray:
        """The committed episode ends: the prefix before the first unwritten (fill value) slot."""
        self._check_meta_chunks(self._ends, "meta/episode_ends")
        ends = self._read(self._ends, slice(None), "meta/episode_ends")
        seeds = self._read(self._seeds, slice(None), "meta/episode_seeds")
        unwritten = np.flatnonzero(ends == _UNCOMMITTED)
        valid = int(unwritten[0]) if len(unwritten) else len(ends)
        ends = ends[:valid]
        n_data = min(a.shape[0] for a in self._arrays.values())
        if valid and (np.any(np.diff(ends) <= 0) or ends[0] <= 0 or ends[-1] > n_data
                      or np.any(seeds[:valid] == _UNCOMMITTED)):
            raise DatasetError(f"{self.path}/meta/episode_ends: inconsistent with the data ({valid} episodes ending "
                               f"at {int(ends[-1])}, {n_data} steps stored); the dataset is corrupt")
        return ends.astype(np.int64)

    def _drop_uncommitted(self) -> None:
        """Removes leftovers of a crash mid-append: files of killed writes and uncommitted meta slots.

        Data rows past the committed end need no cleaning: the next append overwrites them."""
        for partial in self.path.rglob("*.partial"):
            partial.unlink(missing_ok=True)
        e = self.n_episodes
        try:
            for arr, _name in ((self._seeds, "meta/episode_seeds"), (self._ends, "meta/episode_ends")):
                if arr.shape[0] > e:
                    arr[e:] = np.full(arr.shape[0] - e, _UNCOMMITTED, dtype=np.int64)
        except OSError as exc:
            raise self._write_failed(f"could not be opened to append ({exc.strerror or exc})", e, exc) from exc

    def _write_failed(self, what: str, episodes: int, exc: OSError) -> WriteError:
        """The one line for a failed write to the store: what failed, and that the finished episodes stay."""
        fix = "free some space and rerun" if exc.errno == errno.ENOSPC else "rerun"
        return WriteError(f"{self.path}: {what}; the {episodes} finished episodes are kept: {fix} to resume")

    def _check_chunks(self, arr: zarr.Array, name: str, rows: slice) -> None:
        """With the integrity attribute: every chunk file holding `rows` exists (a missing one is
        corruption, not zeros). Chunk files live at `<name>/c/<i>/0/...` (zarr v3's default keys)."""
        if self.attrs.get("integrity") != INTEGRITY or rows.stop <= rows.start:
            return
        size = arr.chunks[0]
        for i in range(rows.start // size, (rows.stop - 1) // size + 1):
            if not self.path.joinpath(name, "c", str(i), *["0"] * (arr.ndim - 1)).is_file():
                raise DatasetError(f"{self.path}/{name}: chunk {i} (rows {i * size}-{(i + 1) * size - 1}) is "
                                   f"missing; the dataset is damaged")

    def _check_meta_chunks(self, arr: zarr.Array, name: str) -> None:
        """With the integrity attribute: a meta array's first chunk (written at creation) and every
        chunk before the last one present exist (a later one may be missing after a crash mid-grow)."""
        if self.attrs.get("integrity") != INTEGRITY or arr.shape[0] == 0:
            return
        n = -(-arr.shape[0] // arr.chunks[0])
        present = [self.path.joinpath(name, "c", str(i)).is_file() for i in range(n)]
        last = max((i for i, p in enumerate(present) if p), default=-1)
        missing = [i for i in range(max(last, 0) + 1) if not present[i]]
        if missing:
            raise DatasetError(f"{self.path}/{name}: chunk {missing[0]} is missing; the dataset is damaged")

    def _read(self, arr: zarr.Array, sel, name: str) -> np.ndarray:
        if isinstance(sel, slice) and sel.start is not None:
            self._check_chunks(arr, name, slice(sel.start, min(sel.stop, arr.shape[0])))
        try:
            return np.asarray(arr[sel])
        except Exception as exc:
            raise DatasetError(f"{self.path}/{name}: corrupt or truncated chunk "
                               f"({type(exc).__name__}: {exc})") from exc

    # ---- reading -----------------------------------------------------------------------------
    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0

    @property
    def camera_names(self) -> list[str]:
        return [c["name"] for c in self.attrs["cameras"]]

    @property
    def episode_seeds(self) -> np.ndarray:
        return self._read(self._seeds, slice(0, self.n_episodes), "meta/episode_seeds")

    def episode_slice(self, k: int) -> slice:
        if not 0 <= k < self.n_episodes:
            raise DatasetError(f"{self.path}: episode {k} out of range (dataset has {self.n_episodes})")
        start = int(self.episode_ends[k - 1]) if k > 0 else 0
        return slice(start, int(self.episode_ends[k]))

    def episode(self, k: int, keys: list[str] | None = None) -> dict[str, np.ndarray]:
        """Episode k's arrays, keyed like the layout without 'data/' (e.g. 'rgb/top'), each [T,...]."""
        sl = self.episode_slice(k)
        return {name: self._read(self._arrays[name], sl, f"data/{name}") for name in (keys or self.specs)}

    def array(self, name: str) -> np.ndarray:
        """All committed steps of one array [N,...]."""
        if name not in self._arrays:
            raise DatasetError(f"{self.path}: no array {name!r}; it has {', '.join(self.specs)}")
        return self._read(self._arrays[name], slice(0, self.n_steps), f"data/{name}")

    def fingerprint(self) -> str:
        """A short hash of what defines the contents: settings, episode ends and seeds."""
        import hashlib

        h = hashlib.sha256(json.dumps({k: self.attrs.get(k) for k in ("env", "collection", "arrays")},
                                      sort_keys=True).encode())
        h.update(self.episode_ends.tobytes())
        h.update(self.episode_seeds.tobytes())
        return h.hexdigest()[:16]

    def verify(self) -> None:
        """Reads every committed chunk: raises DatasetError naming the first missing, truncated or
        altered one (altered: zstd's checksum, datasets with the integrity attribute)."""
        self._check_meta_chunks(self._seeds, "meta/episode_seeds")
        for k in range(self.n_episodes):
            self.episode(k)

    # ---- writing -----------------------------------------------------------------------------
    def append(self, episode: dict[str, np.ndarray], seed: int) -> None:
        """Appends one episode (every array [T,...] with equal T), durable once this returns."""
        if not self.writable:
            raise DatasetError(f"{self.path}: opened read-only")
        missing = set(self.specs) - set(episode)
        if missing:
            raise DatasetError(f"episode lacks arrays {sorted(missing)}")
        lengths = {len(episode[k]) for k in self.specs}
        if len(lengths) != 1 or 0 in lengths:
            raise DatasetError(f"episode arrays differ in length or are empty: {sorted(lengths)}")
        for name, (shape, _dtype) in self.specs.items():
            if tuple(np.shape(episode[name])[1:]) != shape:
                raise DatasetError(f"episode array {name}: expected [T,{','.join(map(str, shape))}], "
                                   f"got {list(np.shape(episode[name]))}")
        t = lengths.pop()
        start, e = self.n_steps, self.n_episodes
        try:  # zarr writes each chunk file atomically; a failure leaves the committed episodes as they were
            for name, (_shape, dtype) in self.specs.items():
                arr = self._arrays[name]
                _ensure_capacity(arr, start + t)
                arr[start:start + t] = np.asarray(episode[name]).astype(dtype, copy=False)
            for arr in (self._seeds, self._ends):
                _ensure_capacity(arr, e + 1)
            self._seeds[e] = seed
            self._ends[e] = start + t  # the commit point
        except OSError as exc:
            raise self._write_failed(f"episode {e} could not be written ({exc.strerror or exc})", e, exc) from exc
        self.episode_ends = np.append(self.episode_ends, start + t)

    # ---- summary -----------------------------------------------------------------------------
    @property
    def object_motion_source(self) -> str | None:
        """The ground truth object motion is counted from: object_pose (vismpc's scenes),
        object_pixels (an external env's hook) or None (the store has neither)."""
        return next((k for k in ("object_pose", "object_pixels") if k in self.specs), None)

    def object_motion_fraction(self, pos_tol: float = 0.002, angle_tol_deg: float = 1.0,
                               pixel_tol: float = PIXEL_MOTION_PX) -> float:
        """Fraction of transitions in which any object moved, from ground truth (`object_motion_source`):
        > pos_tol metres or turned > angle_tol (object_pose), or its pixel moved > pixel_tol px
        (object_pixels). The robot's own motion never counts."""
        source = self.object_motion_source
        if source is None:
            raise DatasetError(f"{self.path}: no ground truth of the objects (object_pose or object_pixels)")
        gt = self.array(source).astype(np.float64)
        moved, total = 0, 0
        for k in range(self.n_episodes):
            p = gt[self.episode_slice(k)]
            if source == "object_pixels":
                step = np.linalg.norm(np.diff(p, axis=0), axis=-1) > pixel_tol  # [T-1,O]
            else:
                dpos = np.linalg.norm(np.diff(p[..., :3], axis=0), axis=-1)
                dot = np.abs(np.sum(p[1:, :, 3:] * p[:-1, :, 3:], axis=-1)).clip(0, 1)
                step = (dpos > pos_tol) | (np.degrees(2 * np.arccos(dot)) > angle_tol_deg)
            moved += int(np.sum(np.any(step, axis=-1)))
            total += len(p) - 1
        return moved / total if total else 0.0

    def image_motion_fraction(self, camera: str | None = None, level: int = 12, area: float = 0.002) -> float:
        """Fraction of transitions in which more than `area` of the pixels of `camera` (default the
        first) changed by more than `level` (of 255) in some channel: motion in image space, for
        stores without metric ground truth. It counts the robot's own motion too."""
        name = f"rgb/{camera or self.camera_names[0]}"
        moved, total = 0, 0
        for k in range(self.n_episodes):
            rgb = self.episode(k, [name])[name].astype(np.int16)
            changed = (np.abs(np.diff(rgb, axis=0)) > level).any(-1).mean((1, 2))  # [T-1]
            moved += int(np.sum(changed > area))
            total += len(rgb) - 1
        return moved / total if total else 0.0

    def grasp_episode_fraction(self) -> float:
        """Fraction of episodes in which an object was lifted while held (gripper datasets; the
        paper's is about 20% with the reflex, §7)."""
        lifted = self.array("object_lifted")
        hits = [bool(lifted[self.episode_slice(k)].any()) for k in range(self.n_episodes)]
        return float(np.mean(hits)) if hits else 0.0

    def info(self) -> dict:
        """A JSON-able summary: episodes, steps, cameras, sizes, the object-motion fraction from ground
        truth and where it came from (`object_motion_from`; image motion when the store has none)."""
        size = sum(f.stat().st_size for f in self.path.rglob("*") if f.is_file())
        return {"path": str(self.path), "episodes": self.n_episodes, "steps": self.n_steps,
                "env": self.attrs.get("env"), "cameras": [
                    {"name": c["name"], "height": c["height"], "width": c["width"]} for c in self.attrs["cameras"]],
                "arrays": {k: [*s] for k, (s, _) in self.specs.items()},
                "episode_length": self.attrs.get("episode_length"),
                **({"object_motion_fraction": round(self.object_motion_fraction(), 4),
                    "object_motion_from": self.object_motion_source} if self.object_motion_source
                   else {"image_motion_fraction": round(self.image_motion_fraction(), 4)}),
                **({"grasp_episode_fraction": round(self.grasp_episode_fraction(), 4)}
                   if "object_lifted" in self.specs else {}),
                "disk_mb": round(size / 2**20, 2)}


def append_frame(frames: dict[str, list], obs: dict, info: dict, action: np.ndarray) -> None:
    """Adds one frame to `frames` (store array name -> list), as the episode store keeps it: each
    camera's RGB (and depth, float16), the robot state, the simulator ground truth the info has
    (`GROUND_TRUTH_KEYS`) and the action taken from it `[A]` (zeros after the last step)."""
    for cam, img in obs["rgb"].items():
        frames.setdefault(f"rgb/{cam}", []).append(img)
    for cam, img in obs.get("depth", {}).items():
        frames.setdefault(f"depth/{cam}", []).append(img.astype(np.float16))
    frames.setdefault("robot", []).append(obs["robot"])
    for key in GROUND_TRUTH_KEYS:
        if key in info:
            frames.setdefault(key, []).append(np.asarray(info[key]).astype(np.uint8 if key in (
                "object_lifted", "object_contacts") else np.float32))
    frames.setdefault("action", []).append(np.asarray(action, np.float32))
