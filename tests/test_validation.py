"""Validation at every leaf of a nested config: finite numbers (the error names the dotted path),
the camera's domain and consistency rules, and a non-finite learning rate, through the config
layer and through the CLI (issue 44)."""

import re

import pytest

from vismpc.config import check_finite, parse_sets
from vismpc.envs.cameras import CameraSpec
from vismpc.envs.tabletop import EnvConfig, variant_config
from vismpc.errors import ConfigError
from vismpc.train import TrainConfig


def env_with(*sets):
    return variant_config("top-down", **parse_sets(list(sets)))


@pytest.mark.parametrize("cameras, path", [
    ("[{name: a, pos: [0, 0, 0.7]}, {name: b, pos: [0, 0, .nan]}]", "cameras[1].pos[2]"),
    ("[{name: a, pos: [nan, 0, 0.7]}]", "cameras[0].pos[0]"),
    ("[{name: a, pos: [0, 0, 0.7], lookat: [0, inf, 0]}]", "cameras[0].lookat[1]"),
    ("[{name: a, pos: [0, 0, 0.7], fovy_deg: -inf}]", "cameras[0].fovy_deg"),
])
def test_non_finite_nested_camera_value_names_its_path(cameras, path):
    with pytest.raises(ConfigError, match=re.escape(f".{path}: expected a finite")):
        env_with(f"cameras={cameras}")


@pytest.mark.parametrize("fovy", [0, 180, -10, 200])
def test_field_of_view_out_of_range_refused(fovy):
    with pytest.raises(ConfigError, match=r"cameras\[0\]\.fovy_deg: must be in \(0, 180\)"):
        env_with(f"cameras=[{{name: a, pos: [0, 0, 0.7], fovy_deg: {fovy}}}]")


def test_camera_on_its_look_at_point_refused():
    with pytest.raises(ConfigError, match=r"cameras\[0\]\.lookat: must differ from the camera's pos"):
        env_with("cameras=[{name: a, pos: [0.1, 0.2, 0.3], lookat: [0.1, 0.2, 0.3]}]")
    with pytest.raises(ConfigError, match="lookat: must differ"):
        env_with("cameras=[{name: a, pos: [0, 0, 0]}]")  # the default look-at point is the origin


def test_other_camera_rules():
    with pytest.raises(ConfigError, match=r"cameras\[0\]\.up: must be a non-zero"):
        env_with("cameras=[{name: a, pos: [0, 0, 0.7], up: [0, 0, 0]}]")
    with pytest.raises(ConfigError, match="distinct names"):
        env_with("cameras=[{name: a, pos: [0, 0, 0.7]}, {name: a, pos: [0, 0.1, 0.7]}]")
    with pytest.raises(ConfigError, match=r"cameras\[0\]\.name"):
        env_with("cameras=[{name: a/b, pos: [0, 0, 0.7]}]")


def test_direct_construction_is_checked_too():
    with pytest.raises(ConfigError, match=r"camera 'a'\.pos\[1\]: expected a finite"):
        CameraSpec("a", (0.0, float("nan"), 0.7))
    with pytest.raises(ConfigError, match=r"camera 'a'\.fovy_deg"):
        CameraSpec("a", (0.0, 0.0, 0.7), fovy_deg=0.0)
    with pytest.raises(ConfigError, match=r"max_speed: expected a finite"):
        EnvConfig(max_speed=float("inf"))


def test_valid_nested_camera_override_accepted():
    cfg = env_with("cameras=[{name: a, pos: [1e-3, -0.4, 0.5], fovy_deg: 60}, {name: b, pos: [0, -1, 0], "
                   "up: [0, 1, 0]}]")  # 1e-3 inside a list (YAML 1.1 reads it as a string); up along the view
    assert [c.name for c in cfg.cameras] == ["a", "b"]
    assert cfg.cameras[0].pos == (0.001, -0.4, 0.5) and cfg.cameras[0].fovy_deg == 60.0
    for cam in cfg.cameras:
        import numpy as np

        assert np.isfinite(cam.axes()).all()


def test_every_float_leaf_of_any_config():
    from vismpc.config import override

    with pytest.raises(ConfigError, match=r"TrainConfig\.lr: expected a finite number, got nan"):
        override(TrainConfig(steps=1), parse_sets(["lr=nan"]))
    with pytest.raises(ConfigError, match=r"x\.a\[1\]\.b: expected a finite"):
        check_finite({"a": [1.0, {"b": float("inf")}]}, "x")
    check_finite({"a": [1, 2.5, "nan", None, True]}, "x")  # strings, ints and None are not float leaves


@pytest.mark.parametrize("lr", ["nan", "inf", "-inf", ".nan", "0", "-1e-3"])
def test_learning_rate_must_be_finite_and_positive(lr):
    from vismpc.config import override

    with pytest.raises(ConfigError, match=r"lr"):
        override(TrainConfig(steps=1), parse_sets([f"lr={lr}"]))
    with pytest.raises(ConfigError, match=r"train\.lr must be a finite number > 0"):
        TrainConfig(steps=1, lr=float(parse_sets([f"x={lr}"])["x"]))


def run_cli(monkeypatch, capsys, *args):
    """(exit code, stdout + stderr) of the CLI run in this process."""
    from test_cli import run_cli as run

    code, out, err = run(monkeypatch, capsys, *args)
    return code, out + err


@pytest.mark.parametrize("camera, message", [
    ("{name: a, pos: [0, 0, .nan]}", "cameras[0].pos[2]: expected a finite number, got nan"),
    ("{name: a, pos: [0, 0, 0.7], fovy_deg: 0}", "cameras[0].fovy_deg: must be in (0, 180) degrees"),
    ("{name: a, pos: [0, 0, 0]}", "cameras[0].lookat: must differ"),
])
def test_cli_collect_refuses_bad_camera_and_writes_nothing(monkeypatch, capsys, tmp_path, camera, message):
    out = tmp_path / "x.zarr"
    code, text = run_cli(monkeypatch, capsys, "collect", "--episodes", "1", "--length", "3", "--out", str(out),
                         "--set", "height=16", "--set", "width=16", "--set", f"cameras=[{camera}]")
    errors = [ln for ln in text.splitlines() if ln.startswith("vismpc: error:")]
    assert code != 0 and len(errors) == 1 and message in errors[0], text
    assert "failed unexpectedly" not in text and "Traceback" not in text
    assert not out.exists()


@pytest.mark.parametrize("lr", ["nan", "inf"])
def test_cli_train_refuses_non_finite_lr(monkeypatch, capsys, tmp_path, lr):
    code, text = run_cli(monkeypatch, capsys, "train", "sna", "--data", str(tmp_path / "none.zarr"), "--out",
                         str(tmp_path / "m"), "--steps", "1", "--set", f"train.lr={lr}")
    errors = [ln for ln in text.splitlines() if ln.startswith("vismpc: error:")]
    assert code != 0 and len(errors) == 1 and f"train.lr: expected a finite number, got {lr}" in errors[0], text
    assert "failed unexpectedly" not in text
    assert not (tmp_path / "m").exists()


_floats = __import__("hypothesis").strategies.floats(allow_nan=True, allow_infinity=True)


def test_fuzzed_cameras_end_in_a_usable_camera_or_one_clear_error():
    import json

    import numpy as np
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from vismpc.envs.cameras import camera_params

    vec = st.lists(st.one_of(_floats, st.sampled_from([0.0, 0.5, -0.5])), min_size=3, max_size=3)
    camera = st.fixed_dictionaries({"name": st.just("a"), "pos": vec},
                                   optional={"lookat": vec, "up": vec, "fovy_deg": _floats})

    @settings(max_examples=60, deadline=None)
    @given(cam=camera)
    def check(cam):
        text = json.dumps(cam).replace("NaN", ".nan").replace("-Infinity", "-.inf").replace("Infinity", ".inf")
        try:
            cfg = env_with(f"cameras=[{text}]")
        except ConfigError as exc:
            assert "\n" not in str(exc)
            return
        params = camera_params(cfg.cameras[0], 16, 16)  # accepted: finite intrinsics and extrinsics
        assert np.isfinite(params["K"]).all() and np.isfinite(params["world_from_camera"]).all()

    check()
