"""Property-based fuzzing (hypothesis) of what users hand vismpc: `--set` values, dataset stores
(header attributes and chunk bytes) and checkpoint configs. Every input ends in a `VismpcError`
(one CLI line) or a correct result: never another exception, a hang, or data read wrong."""

import hashlib
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vismpc.config import parse_sets
from vismpc.data.collect import collect
from vismpc.data.store import EpisodeStore
from vismpc.envs.tabletop import EnvConfig, variant_config
from vismpc.errors import VismpcError

FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
SHIPPED_SNA = Path(__file__).resolve().parents[1] / "assets" / "demo" / "sna-angled"

values = st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
                   st.text(max_size=12), st.lists(st.integers(-5, 5), max_size=3), st.none())


@pytest.mark.slow
@FUZZ
@given(key=st.sampled_from(sorted(EnvConfig.__dataclass_fields__)), value=values)
def test_fuzzed_env_sets_end_in_a_config_or_one_clear_error(key, value):
    text = json.dumps(value) if not isinstance(value, str) else value
    try:
        config = variant_config("top-down", **parse_sets([f"{key}={text}"]))
    except VismpcError:
        return
    # accepted: the value is usable (types as declared, ranges checked in EnvConfig)
    assert 8 <= config.height <= 1024 and 1 <= config.n_objects <= 8 and config.max_speed > 0


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    path = tmp_path_factory.mktemp("fuzz") / "d.zarr"
    collect("top-down", path, 3, 6, env_overrides={"height": 16, "width": 16}, progress=False)
    store = EpisodeStore.open(path)
    return path, {k: store.array(k) for k in store.specs}


def _copy(path: Path) -> Path:
    dest = Path(tempfile.mkdtemp()) / "d.zarr"
    shutil.copytree(path, dest)
    return dest


def _read_all(path: Path) -> dict | None:
    """Every array of the store, or None when it refuses with a VismpcError."""
    try:
        store = EpisodeStore.open(path)
        store.verify()
        return {k: store.array(k) for k in store.specs}
    except VismpcError:
        return None


@FUZZ
@given(key=st.sampled_from(["arrays", "cameras", "episode_length", "kind", "schema_version", "env", "collection",
                            "integrity", "ground_truth_keys"]), value=values, delete=st.booleans())
@pytest.mark.slow
def test_fuzzed_dataset_headers_are_refused_or_read_exactly(pristine, key, value, delete):
    path = _copy(pristine[0])
    try:
        meta = json.loads((path / "zarr.json").read_text())
        if delete:
            meta["attributes"].pop(key, None)
        else:
            meta["attributes"][key] = value
        (path / "zarr.json").write_text(json.dumps(meta))
        data = _read_all(path)
        if data is not None:  # accepted: then it reads exactly what was written
            assert data.keys() == pristine[1].keys()
            assert all(np.array_equal(data[k], pristine[1][k]) for k in data)
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)


@FUZZ
@given(pick=st.integers(0, 10**6), how=st.sampled_from(["flip", "truncate", "delete", "zero", "append"]),
       where=st.floats(0, 1))
@pytest.mark.slow
def test_fuzzed_chunks_are_refused_or_read_exactly(pristine, pick, how, where):
    path = _copy(pristine[0])
    try:
        chunks = sorted(p for p in path.rglob("*") if p.is_file() and "/c/" in p.as_posix())
        chunk = chunks[pick % len(chunks)]
        raw = bytearray(chunk.read_bytes())
        i = min(int(where * len(raw)), len(raw) - 1)
        if how == "flip":
            raw[i] ^= 0xFF
        elif how == "truncate":
            raw = raw[:i]
        elif how == "zero":
            raw[i:] = bytes(len(raw) - i)
        elif how == "append":
            raw += b"\x00junk"
        if how == "delete":
            chunk.unlink()
        else:
            chunk.write_bytes(bytes(raw))
        data = _read_all(path)
        if data is not None:
            assert all(np.array_equal(data[k], pristine[1][k]) for k in data), (chunk, how)
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)


@FUZZ
@given(key=st.sampled_from(["model", "camera", "height", "width", "context", "channels", "action_dim", "robot_dim",
                            "action_scale", "max_flow", "max_sources", "horizon", "cameras", "action_from_robot",
                            "nonsense_key"]), value=values)
@pytest.mark.slow
def test_fuzzed_checkpoint_configs_load_or_fail_with_one_clear_error(key, value):
    from vismpc.methods.video.model import load_video_model

    folder = Path(tempfile.mkdtemp()) / "m"
    shutil.copytree(SHIPPED_SNA, folder)
    try:
        config = json.loads((folder / "config.json").read_text())
        config["model"][key] = value
        (folder / "config.json").write_text(json.dumps(config))
        meta = json.loads((folder / "meta.json").read_text())  # as if a user edited both files
        meta["files_sha256"]["config.json"] = hashlib.sha256((folder / "config.json").read_bytes()).hexdigest()
        (folder / "meta.json").write_text(json.dumps(meta))
        try:
            model = load_video_model(folder)
        except VismpcError:
            return
        assert getattr(model.config, key) == (tuple(value) if isinstance(value, list) else value)
    finally:
        shutil.rmtree(folder.parent, ignore_errors=True)
