"""LeRobot v3.0 export/import: exact round trips, the format's required metadata, an independent reader
(pyarrow + PIL, written from the specification), bad inputs and crash safety."""

import io
import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

import vismpc.data.lerobot as lr
from vismpc.data.lerobot import export_lerobot, import_lerobot
from vismpc.data.store import EpisodeStore
from vismpc.errors import DatasetError

LENGTHS = (8, 5, 8)
CAMERAS = [{"name": "top", "height": 16, "width": 16, "K": [[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]]},
           {"name": "side", "height": 12, "width": 16}]
INFO_KEYS = {"codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
             "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path",
             "features"}  # lerobot 0.4.4's create_empty_dataset_info


def make_store(path, lengths=LENGTHS, nan_at=None):
    """A store of random episodes (2 cameras, 2-D actions, 4-D robot state, 2 objects of ground truth)."""
    store = EpisodeStore.create(path, cameras=CAMERAS, action_dim=2, robot_dim=4, n_objects=2, depth=False,
                                episode_length=8, attrs={"env": "test-env"})
    rng = np.random.default_rng(0)
    for k, t in enumerate(lengths):
        ep = {}
        for name, (shape, dtype) in store.specs.items():
            ep[name] = (rng.integers(0, 256, (t, *shape)) if dtype == "uint8" else rng.normal(size=(t, *shape)))
        if nan_at == k:
            ep["action"][2, 1] = np.nan
        store.append(ep, seed=100 + k)
    return EpisodeStore.open(path)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("lr")
    store = make_store(root / "s.zarr")
    return store, export_lerobot(store.path, root / "lerobot", fps=5, task="push it", progress=False)


def _data_rows(root):
    """Every frame of the data files, read with pyarrow alone, in file order."""
    tables = [pq.read_table(p) for p in sorted(root.glob("data/chunk-*/file-*.parquet"))]
    return pa.concat_tables(tables).to_pylist()


def test_round_trip_is_exact(exported, tmp_path):
    store, root = exported
    back = import_lerobot(root, tmp_path / "back.zarr", progress=False)
    assert back.n_episodes == 3 and list(back.episode_ends) == list(np.cumsum(LENGTHS))
    assert set(back.specs) == {"rgb/top", "rgb/side", "action", "robot"}  # ground truth is not exported
    for k in range(3):
        a, b = store.episode(k), back.episode(k)
        for name in back.specs:
            np.testing.assert_array_equal(b[name], a[name])
    assert back.episode_seeds.tolist() == [100, 101, 102]
    assert back.attrs["cameras"] == CAMERAS and back.attrs["env"] == "test-env"
    assert back.attrs["source"]["format"] == "lerobot" and back.attrs["source"]["fps"] == 5


def test_info_json_has_the_specs_keys_and_features(exported):
    store, root = exported
    info = json.loads((root / "meta/info.json").read_text())
    assert set(info) == INFO_KEYS
    assert info["codebase_version"] == "v3.0" and info["fps"] == 5 and info["video_path"] is None
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, sum(LENGTHS), 1)
    assert info["splits"] == {"train": "0:3"} and info["chunks_size"] == 1000
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    feats = info["features"]
    assert all(set(ft) == {"dtype", "shape", "names"} for ft in feats.values())
    assert feats["observation.images.top"] == {"dtype": "image", "shape": [16, 16, 3],
                                               "names": ["height", "width", "channels"]}
    assert feats["observation.images.side"]["shape"] == [12, 16, 3]
    assert feats["observation.state"]["dtype"] == "float32" and feats["observation.state"]["shape"] == [4]
    assert len(feats["observation.state"]["names"]) == 4 and feats["action"]["shape"] == [2]
    assert {k: (ft["dtype"], ft["shape"]) for k, ft in feats.items() if ft["names"] is None} == {
        "timestamp": ("float32", [1]), "frame_index": ("int64", [1]), "episode_index": ("int64", [1]),
        "index": ("int64", [1]), "task_index": ("int64", [1]), "next.done": ("bool", [1])}
    assert not any("object" in k or "depth" in k for k in feats)
    schema = pq.read_schema(next(root.glob("data/chunk-000/file-000.parquet")))
    assert schema.names == list(feats)  # every feature is a column, and only those


def test_an_independent_reader_sees_the_same_frames(exported):
    """Reads the dataset as the spec describes it: episode offsets from meta/episodes, rows from the data
    files, images as PNG bytes in {bytes, path} structs."""
    store, root = exported
    info = json.loads((root / "meta/info.json").read_text())
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    rows = _data_rows(root)
    assert len(rows) == info["total_frames"]
    for k, ep in enumerate(episodes):
        sl = store.episode_slice(k)
        assert (ep["episode_index"], ep["dataset_from_index"], ep["dataset_to_index"]) == (k, sl.start, sl.stop)
        assert ep["length"] == LENGTHS[k] and ep["tasks"] == ["push it"]
        assert (root / info["data_path"].format(chunk_index=ep["data/chunk_index"],
                                                file_index=ep["data/file_index"])).is_file()
        data = store.episode(k)
        for t, row in enumerate(rows[sl.start:sl.stop]):
            assert (row["episode_index"], row["frame_index"], row["index"], row["task_index"]) == (k, t, sl.start + t,
                                                                                                   0)
            assert row["timestamp"] == pytest.approx(t / 5) and row["next.done"] == (t == LENGTHS[k] - 1)
            assert row["observation.state"] == pytest.approx(data["robot"][t].tolist())
            assert row["action"] == pytest.approx(data["action"][t].tolist())
            for cam in ("top", "side"):
                png = row[f"observation.images.{cam}"]["bytes"]
                assert png[:8] == b"\x89PNG\r\n\x1a\n"
                np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(png))), data[f"rgb/{cam}"][t])


def test_stats_and_tasks_follow_the_spec(exported):
    store, root = exported
    stats = json.loads((root / "meta/stats.json").read_text())
    action = store.array("action").astype(np.float64)
    s = stats["action"]
    assert {"min", "max", "mean", "std", "count", "q01", "q99"} <= set(s)
    np.testing.assert_allclose(s["mean"], action.mean(0), rtol=1e-6)
    np.testing.assert_allclose(s["std"], action.std(0), rtol=1e-6)
    np.testing.assert_allclose(s["min"], action.min(0)) and np.testing.assert_allclose(s["max"], action.max(0))
    assert s["count"] == [sum(LENGTHS)]
    top = store.array("rgb/top").reshape(-1, 3) / 255.0
    assert np.array(stats["observation.images.top"]["mean"]).shape == (3, 1, 1)
    np.testing.assert_allclose(np.ravel(stats["observation.images.top"]["mean"]), top.mean(0), rtol=1e-6)
    np.testing.assert_allclose(np.ravel(stats["observation.images.top"]["std"]), top.std(0), rtol=1e-6)
    assert set(stats) == set(json.loads((root / "meta/info.json").read_text())["features"])
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.to_pylist() == [{"task_index": 0, "task": "push it"}]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # pandas: task is the index


def test_many_files_and_chunks_round_trip(tmp_path, monkeypatch):
    monkeypatch.setattr(lr, "DATA_FILES_SIZE_IN_MB", 1e-4)  # every episode in its own file
    monkeypatch.setattr(lr, "CHUNKS_SIZE", 2)  # two files a chunk
    store = make_store(tmp_path / "s.zarr")
    root = export_lerobot(store.path, tmp_path / "lr", progress=False)
    files = sorted(p.relative_to(root).as_posix() for p in root.glob("data/*/*.parquet"))
    assert files == ["data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet",
                     "data/chunk-001/file-000.parquet"]
    back = import_lerobot(root, tmp_path / "back.zarr", progress=False)
    np.testing.assert_array_equal(back.array("rgb/side"), store.array("rgb/side"))
    assert list(back.episode_ends) == list(store.episode_ends)


def test_existing_out_dir_is_refused(exported, tmp_path):
    store, root = exported
    with pytest.raises(DatasetError, match="already exists"):
        export_lerobot(store.path, root, progress=False)
    (tmp_path / "taken.zarr").mkdir()
    with pytest.raises(DatasetError, match="already exists"):
        import_lerobot(root, tmp_path / "taken.zarr", progress=False)


def _broken_copy(root, tmp_path, edit_info=None):
    dst = tmp_path / "broken"
    shutil.copytree(root, dst)
    if edit_info:
        info = json.loads((dst / "meta/info.json").read_text())
        edit_info(info)
        (dst / "meta/info.json").write_text(json.dumps(info))
    return dst


def _one_line_error(src, out):
    with pytest.raises(DatasetError) as err:
        import_lerobot(src, out, progress=False)
    assert "\n" not in str(err.value) and not out.exists()
    assert not list(out.parent.glob(f".{out.name}.*"))  # no half-built store left beside it either
    return str(err.value)


def test_missing_info_json(exported, tmp_path):
    src = _broken_copy(exported[1], tmp_path)
    (src / "meta/info.json").unlink()
    assert "meta/info.json: missing" in _one_line_error(src, tmp_path / "o.zarr")


@pytest.mark.parametrize("edit, message", [
    (lambda i: i.update(codebase_version="v2.1"), "codebase_version 'v2.1'"),
    (lambda i: i["features"].pop("action"), "missing feature(s) 'action'"),
    (lambda i: i["features"]["observation.images.top"].update(dtype="video"), "mp4 video"),
    (lambda i: i["features"]["observation.state"].update(shape=[5]), "'observation.state' rows have [4] values"),
    (lambda i: i["features"]["observation.images.side"].update(shape=[16, 16, 3]), "'observation.images.side' "
                                                                                   "images are [12, 16, 3]"),
    (lambda i: i.update(total_frames=99), "total_frames 99"),
])
def test_bad_metadata_is_one_line_error(exported, tmp_path, edit, message):
    src = _broken_copy(exported[1], tmp_path, edit)
    assert message in _one_line_error(src, tmp_path / "o.zarr")


def test_nan_action_in_parquet_is_refused(exported, tmp_path):
    src = _broken_copy(exported[1], tmp_path)
    path = src / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    actions = table["action"].to_pylist()
    actions[10][0] = float("nan")  # episode 1, frame 2
    table = table.set_column(table.schema.get_field_index("action"), table.schema.field("action"),
                             pa.array(actions, table.schema.field("action").type))
    pq.write_table(table, path)
    msg = _one_line_error(src, tmp_path / "o.zarr")
    assert "file-000.parquet: episode 1" in msg and "'action' has NaN" in msg and "frame 2" in msg


def test_nan_action_in_store_is_refused_and_leaves_nothing(tmp_path):
    store = make_store(tmp_path / "s.zarr", nan_at=1)
    with pytest.raises(DatasetError, match="episode 1: 'action' has NaN or infinite values"):
        export_lerobot(store.path, tmp_path / "lr", progress=False)
    assert not (tmp_path / "lr").exists() and not list(tmp_path.glob(".lr.*"))


def test_crash_midway_leaves_no_dataset(tmp_path, monkeypatch):
    store = make_store(tmp_path / "s.zarr")
    real = lr._DataWriter.write
    calls = []

    def crash_on_third(self, table):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("killed")
        return real(self, table)

    monkeypatch.setattr(lr._DataWriter, "write", crash_on_third)
    with pytest.raises(RuntimeError, match="killed"):
        export_lerobot(store.path, tmp_path / "lr", progress=False)
    assert not (tmp_path / "lr").exists() and not list(tmp_path.glob(".lr.*"))
    monkeypatch.setattr(lr._DataWriter, "write", real)
    assert export_lerobot(store.path, tmp_path / "lr", progress=False).is_dir()  # the same path works afterwards
