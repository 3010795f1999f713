import json

import numpy as np
import pytest
import zarr

from vismpc.data.collect import collect, collect_episode, episode_seed
from vismpc.data.store import EpisodeStore
from vismpc.envs import make_env
from vismpc.errors import DatasetError

SMALL = {"height": 16, "width": 16}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("ds") / "d.zarr"
    collect("top-down", path, episodes=3, length=6, seed=3, env_overrides=SMALL, progress=False)
    return path


@pytest.mark.slow
def test_round_trip_equals_direct_collection(dataset):
    store = EpisodeStore.open(dataset)
    assert store.n_episodes == 3 and store.n_steps == 18
    assert list(store.episode_ends) == [6, 12, 18]
    env = make_env("top-down", **SMALL)
    for k in range(3):
        direct = collect_episode(env, episode_seed(3, k), 6)
        stored = store.episode(k)
        assert set(stored) == set(direct)
        for name, arr in direct.items():
            assert stored[name].dtype == np.dtype(store.specs[name][1])
            np.testing.assert_array_equal(stored[name], arr.astype(store.specs[name][1]))
    assert store.episode_seeds.tolist() == [episode_seed(3, k) for k in range(3)]
    info = store.info()
    assert info["episodes"] == 3 and info["cameras"][0]["height"] == 16
    assert 0.0 <= info["object_motion_fraction"] <= 1.0
    cams = store.attrs["cameras"]
    assert np.array(cams[0]["K"]).shape == (3, 3) and np.array(cams[0]["world_from_camera"]).shape == (4, 4)


def _copy(src, dst):
    import shutil
    shutil.copytree(src, dst)
    return dst


def test_uncommitted_data_is_invisible_then_dropped(dataset, tmp_path):
    path = _copy(dataset, tmp_path / "c.zarr")
    store = EpisodeStore.open(path, mode="a")
    ep = store.episode(0)
    # simulate a crash after the data and the seed of a 4th episode were written, before episode_ends
    for name, arr in store._arrays.items():
        arr.resize((max(arr.shape[0], 24), *arr.shape[1:]))
        arr[18:24] = np.flip(ep[name], axis=0)
    store._seeds.resize((max(store._seeds.shape[0], 4),))
    store._seeds[3] = 12345
    (path / "data/action/c").mkdir(exist_ok=True)
    (path / "data/action/c/junk.partial").write_bytes(b"half a chunk")  # a write killed mid-file
    reader = EpisodeStore.open(path)
    assert reader.n_episodes == 3 and reader.n_steps == 18 and len(reader.array("action")) == 18
    appender = EpisodeStore.open(path, mode="a")
    assert not list(path.rglob("*.partial"))
    appender.append(ep, seed=1)
    again = EpisodeStore.open(path)
    assert again.n_episodes == 4 and again.episode_seeds.tolist()[3] == 1
    for name in ep:
        np.testing.assert_array_equal(again.episode(3)[name], ep[name])


def test_append_rejects_bad_episodes(dataset, tmp_path):
    path = _copy(dataset, tmp_path / "c.zarr")
    store = EpisodeStore.open(path, mode="a")
    ep = store.episode(0)
    with pytest.raises(DatasetError, match="lacks arrays"):
        store.append({k: v for k, v in ep.items() if k != "action"}, seed=0)
    bad = dict(ep, **{"rgb/top": ep["rgb/top"][:, :8]})
    with pytest.raises(DatasetError, match="rgb/top: expected"):
        store.append(bad, seed=0)
    with pytest.raises(DatasetError, match="differ in length"):
        store.append(dict(ep, action=ep["action"][:3]), seed=0)
    assert EpisodeStore.open(path).n_episodes == 3  # nothing was written by the failed appends
    with pytest.raises(DatasetError, match="read-only"):
        EpisodeStore.open(path).append(ep, seed=0)


def test_missing_foreign_and_corrupt_files_give_clear_errors(dataset, tmp_path):
    with pytest.raises(DatasetError, match="no such dataset"):
        EpisodeStore.open(tmp_path / "missing.zarr")
    (tmp_path / "file.zarr").write_text("hello")
    with pytest.raises(DatasetError, match="is a file"):
        EpisodeStore.open(tmp_path / "file.zarr")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no zarr.json"):
        EpisodeStore.open(tmp_path / "empty")
    zarr.open_group(str(tmp_path / "foreign.zarr"), mode="w").create_array("x", shape=(3,), dtype="f4")
    with pytest.raises(DatasetError, match="not a vismpc dataset"):
        EpisodeStore.open(tmp_path / "foreign.zarr")

    bad_json = _copy(dataset, tmp_path / "badjson.zarr")
    (bad_json / "zarr.json").write_text("{ not json")
    with pytest.raises(DatasetError, match=r"badjson.zarr/zarr.json: unreadable"):
        EpisodeStore.open(bad_json)

    version = _copy(dataset, tmp_path / "version.zarr")
    meta = json.loads((version / "zarr.json").read_text())
    meta["attributes"]["schema_version"] = 99
    (version / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="schema version 99"):
        EpisodeStore.open(version)

    header = _copy(dataset, tmp_path / "header.zarr")
    meta = json.loads((header / "zarr.json").read_text())
    del meta["attributes"]["arrays"]
    (header / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="incomplete dataset header \\(no arrays\\)"):
        EpisodeStore.open(header)
    assert [p.name for p in dataset.parent.iterdir()] == ["d.zarr"]  # no building folder left behind

    truncated = _copy(dataset, tmp_path / "trunc.zarr")
    chunk = next(p for p in (truncated / "data/rgb/top").rglob("*") if p.is_file() and p.name != "zarr.json")
    chunk.write_bytes(chunk.read_bytes()[:10])
    store = EpisodeStore.open(truncated)
    with pytest.raises(DatasetError, match="data/rgb/top: corrupt or truncated"):
        store.verify()

    dtype = _copy(dataset, tmp_path / "dtype.zarr")
    meta = json.loads((dtype / "data/action/zarr.json").read_text())
    meta["data_type"] = "float64"
    (dtype / "data/action/zarr.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"data/action: expected \[N,2\] float32"):
        EpisodeStore.open(dtype)


def test_resume_with_other_settings_is_refused(dataset, tmp_path):
    path = _copy(dataset, tmp_path / "c.zarr")
    with pytest.raises(DatasetError, match="other collection settings"):
        collect("top-down", path, episodes=4, length=6, seed=4, env_overrides=SMALL, progress=False)
    with pytest.raises(DatasetError, match="more than the 2"):
        collect("top-down", path, episodes=2, length=6, seed=3, env_overrides=SMALL, progress=False)
    assert EpisodeStore.open(path).n_episodes == 3
    store = collect("top-down", path, episodes=4, length=6, seed=3, env_overrides=SMALL, progress=False)
    assert store.n_episodes == 4
