"""LeRobot dataset export and import: a vismpc episode store <-> a `LeRobotDataset` folder.

Format version: LeRobotDataset v3.0 (`codebase_version: "v3.0"`), the version `lerobot >= 0.4` writes
and reads. Specification: lerobot's `docs/source/lerobot-dataset-v3.mdx` (huggingface/lerobot) and, for
the details the page leaves out, the reference code of the `lerobot` 0.4.4 wheel from PyPI, read but never
imported (`datasets/utils.py`: paths, `DEFAULT_FEATURES`, `create_empty_dataset_info`;
`datasets/lerobot_dataset.py`: `CODEBASE_VERSION`, `_save_episode_data`, `save_episode`, `load_hf_dataset`;
`datasets/compute_stats.py`). `lerobot` itself does not install beside vismpc's pins (it requires
torch<2.11, torchvision, opencv-python-headless<4.13, packaging<26), so tests check this module against
that specification with an independent pyarrow + PIL reader.

Layout written (N frames, E episodes, T frames in an episode):
  meta/info.json      codebase_version, robot_type, total_episodes/frames/tasks, chunks_size,
                      data_files_size_in_mb, video_files_size_in_mb, fps, splits, data_path,
                      video_path (null: no videos), features {name: {dtype, shape, names}}
  meta/stats.json     per feature: min, max, mean, std, count, q01, q10, q50, q90, q99 (numbers: per
                      dimension [D]; images: per channel [3,1,1] in [0,1]; count [1])
  meta/tasks.parquet  one row per task: `task_index` int64 and `task` string (the pandas index)
  meta/episodes/chunk-000/file-000.parquet
                      one row per episode: episode_index, tasks [str], length, data/chunk_index,
                      data/file_index, dataset_from_index, dataset_to_index, meta/episodes/chunk_index,
                      meta/episodes/file_index, stats/<feature>/<stat>
  meta/vismpc.json    vismpc's own extras (env name, camera records with intrinsics and poses,
                      episode seeds); LeRobot readers ignore it, `import_lerobot` restores them
  data/chunk-{c:03d}/file-{f:03d}.parquet
                      one row per frame, one row group per episode, many episodes per file (a new file
                      past `data_files_size_in_mb`, a new chunk every `chunks_size` files):
    observation.images.<camera>  image    [h,w,3]  struct{bytes: PNG, path: null}
    observation.state            float32  [R]      the store's `robot` array
    action                       float32  [A]      action[t] is taken after frame t (0 on the last frame)
    timestamp                    float32  [1]      frame_index / fps
    frame_index, episode_index, index, task_index  int64 [1]
    next.done                    bool     [1]      true on an episode's last frame

Camera frames use the format's `image` dtype (PNG bytes inside the parquet rows) rather than `video`
(mp4): PNG is lossless, so store -> LeRobot -> store is exact, and it needs no video codec (AV1/H.264
via ffmpeg or PyAV) that vismpc does not otherwise depend on. v3.0 allows both; an image-only
dataset has `video_path: null`. `import_lerobot` reads `image` features only and refuses `video` ones.

Not exported: depth maps and vismpc's simulator ground truth (`object_pose`, `object_points`,
`object_contacts`, `object_lifted`), which are evaluation-only and never observations. An imported
store has neither (`n_objects=0`); LeRobot features other than cameras, state and action (reward,
environment state, ...) are not imported.
"""

from __future__ import annotations

import io
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from PIL import Image
from tqdm import tqdm

from vismpc.atomic import write_error
from vismpc.data.store import EpisodeStore
from vismpc.errors import DatasetError, WriteError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder (lerobot's DEFAULT_CHUNK_SIZE)
DATA_FILES_SIZE_IN_MB = 100  # a data file is closed once it reaches this size (lerobot's default)
VIDEO_FILES_SIZE_IN_MB = 200  # written to info.json for completeness; no videos are written
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INFO, STATS, TASKS, VISMPC_META = "meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/vismpc.json"
IMAGES, STATE, ACTION, DONE = "observation.images.", "observation.state", "action", "next.done"
INDEX_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")  # DEFAULT_FEATURES
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
NUMERIC = ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64")
IMAGE_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
_EPISODE_COLUMNS = ("episode_index", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                    "dataset_to_index")


# ---- features and schema ---------------------------------------------------------------------------
def _features(store: EpisodeStore) -> dict[str, dict]:
    """info.json's features of a store's export: name -> {dtype, shape, names}."""
    feats = {}
    for cam in store.attrs["cameras"]:
        feats[IMAGES + cam["name"]] = {"dtype": "image", "shape": [cam["height"], cam["width"], 3],
                                       "names": ["height", "width", "channels"]}
    for name, key, prefix in ((STATE, "robot", "state"), (ACTION, "action", "action")):
        dim = store.specs[key][0][0]
        feats[name] = {"dtype": "float32", "shape": [dim], "names": [f"{prefix}_{i}" for i in range(dim)]}
    feats["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for name in INDEX_FEATURES[1:]:
        feats[name] = {"dtype": "int64", "shape": [1], "names": None}
    feats[DONE] = {"dtype": "bool", "shape": [1], "names": None}
    return feats


def _arrow_type(ft: dict) -> pa.DataType:
    """The parquet column type of a feature, as `datasets` stores it (Image, Value, fixed-length List)."""
    if ft["dtype"] == "image":
        return IMAGE_STRUCT
    value = pa.from_numpy_dtype(np.dtype(ft["dtype"]))
    return value if list(ft["shape"]) == [1] else pa.list_(value, ft["shape"][0])


def _hf_feature(ft: dict) -> dict:
    """The `datasets.Features` JSON of a feature (the parquet's `huggingface` schema metadata)."""
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": ft["dtype"], "_type": "Value"}
    return value if list(ft["shape"]) == [1] else {"feature": value, "length": ft["shape"][0], "_type": "List"}


def _schema(features: dict[str, dict]) -> pa.Schema:
    """The data files' arrow schema, with the metadata `datasets` reads to decode images."""
    hf = {"info": {"features": {k: _hf_feature(ft) for k, ft in features.items()}}}
    return pa.schema([(k, _arrow_type(ft)) for k, ft in features.items()],
                     metadata={"huggingface": json.dumps(hf)})


# ---- one episode's frames ----------------------------------------------------------------------------
def _episode_arrays(store: EpisodeStore, k: int, start: int, fps: int) -> dict[str, np.ndarray]:
    """Episode k of a store as feature name -> [T,...] arrays (images [T,h,w,3] uint8); `start` is the
    dataset index of its first frame."""
    ep = store.episode(k, [f"rgb/{c}" for c in store.camera_names] + ["robot", "action"])
    t = len(ep["action"])
    frame = np.arange(t, dtype=np.int64)
    arrays = {IMAGES + c: ep[f"rgb/{c}"] for c in store.camera_names}
    arrays.update({STATE: ep["robot"].astype(np.float32), ACTION: ep["action"].astype(np.float32),
                   "timestamp": (frame / fps).astype(np.float32), "frame_index": frame,
                   "episode_index": np.full(t, k, dtype=np.int64), "index": start + frame,
                   "task_index": np.zeros(t, dtype=np.int64), DONE: frame == t - 1})
    for name in (STATE, ACTION):
        _check_finite(arrays[name], f"{store.path}: episode {k}", name)
    return arrays


def _check_finite(x: np.ndarray, where: str, name: str) -> None:
    """Raises a one-line DatasetError naming the first frame of x [T,D] holding NaN or infinity."""
    bad = ~np.isfinite(x).reshape(len(x), -1).all(axis=1)
    if bad.any():
        raise DatasetError(f"{where}: {name!r} has NaN or infinite values (first at frame {int(np.argmax(bad))})")


def _png(image: np.ndarray) -> bytes:
    """PNG bytes of one [h,w,3] uint8 image."""
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


def _column(x: np.ndarray, ft: dict) -> pa.Array:
    """One feature's [T,...] array as an arrow column of `_arrow_type(ft)`."""
    if ft["dtype"] == "image":
        return pa.StructArray.from_arrays([pa.array([_png(im) for im in x], pa.binary()),
                                           pa.nulls(len(x), pa.string())], fields=list(IMAGE_STRUCT))
    if list(ft["shape"]) == [1]:
        return pa.array(x.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), ft["shape"][0])


# ---- statistics --------------------------------------------------------------------------------------
def _stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """min, max, mean, std, count and quantiles of samples x [n,D] per dimension (each [D], count [1])."""
    x = x.astype(np.float64)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    out.update({k: np.quantile(x, q, axis=0) for k, q in QUANTILES.items()})
    return out


def _feature_stats(x: np.ndarray, ft: dict) -> dict[str, np.ndarray]:
    """A feature's statistics over one episode x [T,...]: images per channel, [3,1,1] in [0,1]."""
    if ft["dtype"] != "image":
        return _stats(x.reshape(len(x), -1))
    stats = {k: v.reshape(3, 1, 1) for k, v in _stats(x.reshape(-1, 3) / 255.0).items() if k != "count"}
    return {**stats, "count": np.array([len(x)])}  # count: frames, as lerobot counts images


def _aggregate(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Dataset statistics of one feature from its per-episode ones: exact min, max, mean and std;
    quantiles bounded as lerobot does (the smallest lower and the largest upper per-episode quantile)."""
    counts = np.array([s["count"][0] for s in per_episode], dtype=np.float64)
    w = (counts / counts.sum()).reshape(-1, *[1] * per_episode[0]["mean"].ndim)
    means = np.stack([s["mean"] for s in per_episode])
    mean = (w * means).sum(0)
    var = (w * (np.stack([s["std"] for s in per_episode]) ** 2 + (means - mean) ** 2)).sum(0)
    out = {"min": np.min([s["min"] for s in per_episode], 0), "max": np.max([s["max"] for s in per_episode], 0),
           "mean": mean, "std": np.sqrt(var), "count": np.array([int(counts.sum())])}
    for k, q in QUANTILES.items():
        out[k] = (np.min if q <= 0.5 else np.max)([s[k] for s in per_episode], 0)
    return out


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    return {name: {k: v.tolist() for k, v in s.items()} for name, s in stats.items()}


# ---- export ------------------------------------------------------------------------------------------
class _DataWriter:
    """Appends episode tables to data/chunk-*/file-*.parquet, one row group each, starting a new file
    once the current one reaches `DATA_FILES_SIZE_IN_MB` and a new chunk every `CHUNKS_SIZE` files."""

    def __init__(self, root: Path, schema: pa.Schema):
        self.root, self.schema = root, schema
        self.n_files, self.file_bytes, self.writer = 0, 0, None

    def write(self, table: pa.Table) -> tuple[int, int]:
        """Writes one episode's table; returns (chunk_index, file_index) of the file holding it."""
        if self.writer is not None and self.file_bytes + table.nbytes >= DATA_FILES_SIZE_IN_MB * 2**20:
            self.close()
            self.n_files += 1
        chunk, file = divmod(self.n_files, CHUNKS_SIZE)
        if self.writer is None:
            path = self.root / DATA_PATH.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(path, self.schema, compression="snappy")
        self.writer.write_table(table, row_group_size=max(table.num_rows, 1))
        self.file_bytes += table.nbytes
        return chunk, file

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.writer, self.file_bytes = None, 0


def _write_tasks(root: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet: `task_index` and `task`, with pandas metadata making `task` the index (as
    lerobot's `DataFrame.to_parquet` writes it, so `pd.read_parquet` gives the same frame)."""
    pandas_meta = {"index_columns": ["task"], "column_indexes": [
        {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
         "metadata": {"encoding": "UTF-8"}}], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
         "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())],
                       metadata={"pandas": json.dumps(pandas_meta)})
    pq.write_table(pa.table({"task_index": np.arange(len(tasks), dtype=np.int64), "task": tasks}, schema=schema),
                   root / TASKS)


def _episode_row(k: int, task: str, sl: slice, where: tuple[int, int], stats: dict) -> dict:
    """One row of meta/episodes: lengths, offsets, file indices and flattened per-episode statistics."""
    row = {"episode_index": k, "tasks": [task], "length": sl.stop - sl.start, "data/chunk_index": where[0],
           "data/file_index": where[1], "dataset_from_index": sl.start, "dataset_to_index": sl.stop,
           "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
    row.update({f"stats/{name}/{k2}": v.tolist() for name, s in stats.items() for k2, v in s.items()})
    return row


def _info(store: EpisodeStore, features: dict, fps: int) -> dict:
    """meta/info.json, keys in the order lerobot's `create_empty_dataset_info` writes them."""
    env = store.attrs.get("env")
    return {"codebase_version": CODEBASE_VERSION, "robot_type": env if isinstance(env, str) else None,
            "total_episodes": store.n_episodes, "total_frames": store.n_steps, "total_tasks": 1,
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB, "fps": fps,
            "splits": {"train": f"0:{store.n_episodes}"}, "data_path": DATA_PATH, "video_path": None,
            "features": features}


def _write_json(obj, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=4, allow_nan=False))


def _write_dataset(store: EpisodeStore, root: Path, fps: int, task: str, progress: bool) -> None:
    """Writes the whole LeRobot dataset of `store` under `root` (an empty folder)."""
    features = _features(store)
    schema = _schema(features)
    writer, rows, stats = _DataWriter(root, schema), [], {name: [] for name in features}
    try:
        for k in tqdm(range(store.n_episodes), desc="export lerobot", unit="episode", disable=not progress):
            sl = store.episode_slice(k)
            arrays = _episode_arrays(store, k, sl.start, fps)
            table = pa.Table.from_arrays([_column(arrays[n], ft) for n, ft in features.items()], schema=schema)
            ep_stats = {n: _feature_stats(arrays[n], ft) for n, ft in features.items()}
            rows.append(_episode_row(k, task, sl, writer.write(table), ep_stats))
            for n, s in ep_stats.items():
                stats[n].append(s)
    finally:
        writer.close()
    path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), path)
    _write_tasks(root, [task])
    _write_json(_jsonable({n: _aggregate(s) for n, s in stats.items()}), root / STATS)
    _write_json({"env": store.attrs.get("env"), "cameras": store.attrs["cameras"],
                 "episode_seeds": store.episode_seeds.tolist()}, root / VISMPC_META)
    _write_json(_info(store, features, fps), root / INFO)


def export_lerobot(store_path: str | Path, out_dir: str | Path, fps: int = 10,
                   task: str = "push the objects to their goal positions", progress: bool = True) -> Path:
    """Writes the episode store at `store_path` as a LeRobotDataset v3.0 folder `out_dir` (which must not
    exist) and returns its path. Built in a hidden sibling folder and renamed into place, so a failure
    never leaves a half-written dataset at `out_dir`. `task` is every episode's task description."""
    out = Path(out_dir)
    if out.exists():
        raise DatasetError(f"{out}: already exists; choose another folder for the LeRobot dataset")
    if not isinstance(fps, int) or fps < 1:
        raise DatasetError(f"fps must be a positive integer, got {fps!r}")
    store = EpisodeStore.open(store_path)
    if store.n_episodes == 0:
        raise DatasetError(f"{store.path}: has no episodes to export")
    building = out.with_name(f".{out.name}.exporting-{os.getpid()}")
    shutil.rmtree(building, ignore_errors=True)
    try:
        building.mkdir(parents=True)
        _write_dataset(store, building, fps, task, progress)
        os.rename(building, out)
    except BaseException as exc:
        shutil.rmtree(building, ignore_errors=True)
        if isinstance(exc, OSError):
            raise write_error(out, exc) from exc
        raise
    return out


# ---- import: metadata --------------------------------------------------------------------------------
def _read_json(path: Path) -> dict:
    """A JSON object file, or a one-line DatasetError naming the file."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing; not a LeRobot dataset folder")
    try:
        obj = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: unreadable JSON ({exc})") from exc
    if not isinstance(obj, dict):
        raise DatasetError(f"{path}: expected a JSON object")
    return obj


def _read_info(src: Path) -> dict:
    """meta/info.json, checked: version v3.0, fps, features with dtype and shape, the required ones present."""
    path = src / INFO
    info = _read_json(path)
    version = info.get("codebase_version")
    if version != CODEBASE_VERSION:
        raise DatasetError(f"{path}: codebase_version {version!r}; vismpc reads LeRobotDataset {CODEBASE_VERSION}")
    if not isinstance(info.get("fps"), int | float) or info["fps"] <= 0:
        raise DatasetError(f"{path}: 'fps' must be a positive number, got {info.get('fps')!r}")
    feats = info.get("features")
    if not isinstance(feats, dict):
        raise DatasetError(f"{path}: no 'features' object")
    for name, ft in feats.items():
        if not (isinstance(ft, dict) and isinstance(ft.get("dtype"), str) and isinstance(ft.get("shape"), list)
                and all(isinstance(d, int) and d > 0 for d in ft["shape"])):
            raise DatasetError(f"{path}: feature {name!r} needs a dtype and a shape of positive integers")
    missing = [n for n in (STATE, ACTION, "episode_index", "frame_index", "index") if n not in feats]
    if missing:
        raise DatasetError(f"{path}: missing feature(s) {', '.join(map(repr, missing))}")
    videos = [n for n, ft in feats.items() if ft["dtype"] == "video"]
    if videos:
        raise DatasetError(f"{path}: feature {videos[0]!r} is stored as mp4 video; vismpc imports camera frames "
                           f"stored in the parquet files (dtype 'image', PNG or JPEG bytes) only")
    for name in (STATE, ACTION):
        if len(feats[name]["shape"]) != 1 or feats[name]["dtype"] not in NUMERIC:
            raise DatasetError(f"{path}: feature {name!r} must be a numeric vector, got {feats[name]['dtype']} "
                               f"{feats[name]['shape']}")
    if not _cameras(info):
        raise DatasetError(f"{path}: no camera feature of dtype 'image'")
    return info


def _hwc(ft: dict, path: Path, name: str) -> tuple[int, int, int]:
    """(height, width, channels) of an image feature, channel-first or channel-last by its names."""
    shape, names = ft["shape"], ft.get("names") or ["height", "width", "channels"]
    if len(shape) != 3:
        raise DatasetError(f"{path}: image feature {name!r} has shape {shape}, expected [height, width, 3]")
    h, w, c = (shape[1], shape[2], shape[0]) if names[0] in ("channel", "channels") else shape
    if c != 3:
        raise DatasetError(f"{path}: image feature {name!r} has {c} channels; vismpc reads RGB (3)")
    return h, w, c


def _cameras(info: dict) -> dict[str, str]:
    """Camera name -> image feature: `observation.images.<name>`, or the last part of other names
    (`observation.image` -> `image`)."""
    name = lambda key: key.removeprefix(IMAGES) if key.startswith(IMAGES) else key.rsplit(".", 1)[-1]
    return {name(n): n for n, ft in info["features"].items() if ft["dtype"] == "image"}


def _read_episodes(src: Path, info: dict) -> list[dict]:
    """meta/episodes rows sorted by episode index, checked against info.json's totals."""
    paths = sorted((src / "meta" / "episodes").glob("*/*.parquet"))
    where = src / "meta" / "episodes"
    if not paths:
        raise DatasetError(f"{where}: no episode metadata (chunk-*/file-*.parquet)")
    rows = []
    for path in paths:
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowException) as exc:
            raise DatasetError(f"{path}: unreadable parquet ({exc})") from exc
        missing = [c for c in _EPISODE_COLUMNS if c not in table.column_names]
        if missing:
            raise DatasetError(f"{path}: missing column(s) {', '.join(map(repr, missing))}")
        rows += table.select(list(_EPISODE_COLUMNS)).to_pylist()
    rows.sort(key=lambda r: r["episode_index"])
    if [r["episode_index"] for r in rows] != list(range(len(rows))) or len(rows) != info.get("total_episodes"):
        raise DatasetError(f"{where}: episode indices are not 0..{info.get('total_episodes', '?')}-1 "
                           f"({len(rows)} rows); the dataset is incomplete")
    for r in rows:
        if r["length"] < 1 or r["dataset_to_index"] - r["dataset_from_index"] != r["length"]:
            raise DatasetError(f"{where}: episode {r['episode_index']} has length {r['length']} but frames "
                               f"{r['dataset_from_index']}..{r['dataset_to_index']}")
    if sum(r["length"] for r in rows) != info.get("total_frames"):
        raise DatasetError(f"{src / INFO}: total_frames {info.get('total_frames')} but the episodes hold "
                           f"{sum(r['length'] for r in rows)}")
    return rows


# ---- import: frames ----------------------------------------------------------------------------------
def _image(cell: dict | None, src: Path, where: str) -> np.ndarray:
    """One image struct {bytes, path} decoded to [h,w,3] uint8 (a path-only cell is read from `src`)."""
    data = (cell or {}).get("bytes")
    try:
        if data is None:
            data = (src / cell["path"]).read_bytes()
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im.convert("RGB"))
    except Exception as exc:  # PIL raises many kinds on bad bytes
        raise DatasetError(f"{where}: an image cannot be decoded ({type(exc).__name__}: {exc})") from exc


def _vector(col: pa.ChunkedArray, dim: int, where: str, name: str) -> np.ndarray:
    """A numeric feature column (scalar, list or fixed-size list) as [T,dim] float32."""
    arr = col.combine_chunks()
    if pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type) or pa.types.is_fixed_size_list(arr.type):
        lengths = np.unique(arr.value_lengths().to_numpy(zero_copy_only=False)) if len(arr) else np.array([dim])
        if arr.null_count or list(lengths) != [dim]:
            raise DatasetError(f"{where}: {name!r} rows have {sorted(set(lengths.tolist()))} values, info.json "
                               f"says [{dim}]")
        values = arr.flatten()
    elif dim == 1:
        values = arr
    else:
        raise DatasetError(f"{where}: {name!r} is a {arr.type} column, info.json says shape [{dim}]")
    try:
        return values.to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(arr), dim)
    except (pa.ArrowException, TypeError, ValueError) as exc:
        raise DatasetError(f"{where}: {name!r} is not numeric ({exc})") from exc


class _DataReader:
    """Reads episodes from the data files, keeping the most recently read file's table."""

    def __init__(self, src: Path, info: dict):
        self.src, self.info = src, info
        self.columns = [*_cameras(info).values(), STATE, ACTION, "episode_index", "frame_index", "index"]
        self.path, self.table = None, None

    def _table(self, path: Path) -> pa.Table:
        if path != self.path:
            if not path.is_file():
                raise DatasetError(f"{path}: missing data file")
            try:
                schema = pq.read_schema(path)
                missing = [c for c in self.columns if c not in schema.names]
                if missing:
                    raise DatasetError(f"{path}: missing column(s) {', '.join(map(repr, missing))}")
                self.table, self.path = pq.read_table(path, columns=self.columns), path
            except (OSError, pa.ArrowException) as exc:
                raise DatasetError(f"{path}: unreadable parquet ({exc})") from exc
        return self.table

    def episode(self, ep: dict) -> dict[str, np.ndarray]:
        """One episode's frames as store arrays: rgb/<camera> [T,h,w,3] uint8, robot [T,R], action [T,A]."""
        path = self.src / self.info.get("data_path", DATA_PATH).format(chunk_index=ep["data/chunk_index"],
                                                                       file_index=ep["data/file_index"])
        table = self._table(path)
        k, t = ep["episode_index"], ep["length"]
        rows = table.filter(pc.equal(table["episode_index"], k))
        where = f"{path}: episode {k}"
        frames, index = (rows[c].to_numpy() for c in ("frame_index", "index"))
        order = np.argsort(frames, kind="stable")
        if len(rows) != t or not np.array_equal(frames[order], np.arange(t)) or not np.array_equal(
                index[order], ep["dataset_from_index"] + np.arange(t)):
            raise DatasetError(f"{where}: holds {len(rows)} frames not matching its metadata (length {t}, "
                               f"indices {ep['dataset_from_index']}..{ep['dataset_to_index']})")
        rows = rows.take(pa.array(order))
        feats = self.info["features"]
        out = {}
        for key, name in ((STATE, "robot"), (ACTION, "action")):
            out[name] = _vector(rows[key], feats[key]["shape"][0], where, key)
            _check_finite(out[name], where, key)
        for cam, key in _cameras(self.info).items():
            h, w, _ = _hwc(feats[key], self.src / INFO, key)
            images = np.stack([_image(c, self.src, where) for c in rows[key].to_pylist()])
            if images.shape[1:] != (h, w, 3):
                raise DatasetError(f"{where}: {key!r} images are {list(images.shape[1:])}, info.json says "
                                   f"{[h, w, 3]}")
            out[f"rgb/{cam}"] = images
        return out


def _store_setup(src: Path, info: dict, episodes: list[dict]) -> tuple[list[dict], list[int], dict]:
    """(camera records, episode seeds, store attributes) of an import: vismpc's own from meta/vismpc.json
    when it matches the dataset, else camera names and sizes only and seeds 0..E-1."""
    feats = info["features"]
    cameras = [dict(zip(("name", "height", "width"), (cam, *_hwc(feats[key], src / INFO, key)[:2]), strict=True))
               for cam, key in _cameras(info).items()]
    extra = _read_json(src / VISMPC_META) if (src / VISMPC_META).is_file() else {}
    sizes = lambda cams: [(c.get("name"), c.get("height"), c.get("width")) for c in cams]
    if isinstance(extra.get("cameras"), list) and sizes(extra["cameras"]) == sizes(cameras):
        cameras = extra["cameras"]
    seeds = extra.get("episode_seeds")
    if not (isinstance(seeds, list) and len(seeds) == len(episodes) and all(isinstance(s, int) for s in seeds)):
        seeds = list(range(len(episodes)))
    env = extra.get("env") or info.get("robot_type") or f"lerobot:{src.name}"
    attrs = {"env": env, "source": {"format": "lerobot", "codebase_version": CODEBASE_VERSION,
                                    "path": str(src.resolve()), "fps": info["fps"],
                                    "robot_type": info.get("robot_type")}}
    return cameras, seeds, attrs


def import_lerobot(src_dir: str | Path, out_store: str | Path, progress: bool = True) -> EpisodeStore:
    """Reads a LeRobotDataset v3.0 folder (camera features of dtype 'image') into a new episode store at
    `out_store` and returns it opened read-only: cameras from the image features, `robot` from
    observation.state, `action` from action, no ground truth (n_objects=0). Built in a hidden sibling
    folder and renamed into place, so a failure never leaves a half-imported store at `out_store`."""
    src, out = Path(src_dir), Path(out_store)
    if out.exists():
        raise DatasetError(f"{out}: already exists; choose another path for the imported store")
    if not src.is_dir():
        raise DatasetError(f"{src}: no such LeRobot dataset folder")
    info = _read_info(src)
    episodes = _read_episodes(src, info)
    cameras, seeds, attrs = _store_setup(src, info, episodes)
    building = out.with_name(f".{out.name}.importing-{os.getpid()}")
    shutil.rmtree(building, ignore_errors=True)
    try:
        store = EpisodeStore.create(building, cameras=cameras, action_dim=info["features"][ACTION]["shape"][0],
                                    robot_dim=info["features"][STATE]["shape"][0], n_objects=0, depth=False,
                                    episode_length=max(ep["length"] for ep in episodes), attrs=attrs)
        reader = _DataReader(src, info)
        for ep, seed in tqdm(list(zip(episodes, seeds, strict=True)), desc="import lerobot", unit="episode",
                             disable=not progress):
            store.append(reader.episode(ep), seed=seed)
        os.rename(building, out)
    except BaseException as exc:
        shutil.rmtree(building, ignore_errors=True)
        if isinstance(exc, OSError):
            raise write_error(out, exc) from exc
        if isinstance(exc, WriteError) and isinstance(exc.__cause__, OSError):  # named: the hidden folder is gone
            raise write_error(out, exc.__cause__) from exc.__cause__
        raise
    return EpisodeStore.open(out)
