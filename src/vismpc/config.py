"""Configs: frozen dataclasses, one strict (de)serialiser, one preset mechanism, `--set` overrides.

- `to_dict(cfg)` / `from_dict(cls, d)`: JSON-ready dicts; an unknown or mistyped key is a one-line
  ConfigError naming it (checkpoint configs and `--set` go through the same code).
- `override(cfg, {"train.steps": 100, "channels": [8, 16]})`: dotted keys into nested dataclasses.
- `parse_sets(["train.steps=100", "model=dna"])`: `--set key=value` pairs, values read as YAML
  scalars/lists (`safe_load`: no code runs).
- Every float leaf of a config read here is finite (`check_finite`: NaN and inf are refused, the error
  names the dotted path, e.g. `env 'top-down'.cameras[1].pos[2]`); a config's own `__post_init__`
  checks its domain (ranges, consistency) and may raise `FieldError`, which `from_dict` names by path.
- `Presets`: named override dicts applied to a default config; the one way sizes are named.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

import yaml

from vismpc.errors import ConfigError

T = TypeVar("T")


def to_dict(cfg: Any) -> dict:
    """A (nested) config dataclass as a JSON-ready dict (tuples become lists)."""
    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v
    return plain(cfg)


class FieldError(ConfigError):
    """A config's `__post_init__` check failing on one field (`field`, dotted from the config; "" for
    the whole config): `from_dict` reports it under the config's own path in what is being read."""

    def __init__(self, owner: str, field: str, detail: str):
        self.field, self.detail = field, detail
        super().__init__(self.at(owner))

    def at(self, where: str) -> str:
        return f"{where}{'.' + self.field if self.field else ''}: {self.detail}"


def check_finite(value: Any, where: str) -> None:
    """Every float leaf of `value` (nested dataclasses, lists, tuples, mappings, arrays) finite;
    otherwise a one-line ConfigError naming the first bad leaf by its path below `where`."""
    if isinstance(value, (bool, str, bytes)) or value is None:
        return
    if isinstance(value, numbers.Real):
        if not isinstance(value, numbers.Integral) and not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {float(value)!r}")
        return
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            check_finite(getattr(value, f.name), f"{where}.{f.name}")
    elif isinstance(value, Mapping):
        for k, v in value.items():
            check_finite(v, f"{where}.{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            check_finite(v, f"{where}[{i}]")
    elif hasattr(value, "__array__"):  # numpy arrays, tensors
        import numpy as np

        try:
            arr = np.asarray(value)
        except (TypeError, ValueError, RuntimeError):  # e.g. a tensor on a GPU: not an option a user typed
            return
        if arr.dtype.kind in "fc" and not np.isfinite(arr).all():
            index = "".join(f"[{int(i)}]" for i in np.argwhere(~np.isfinite(arr))[0])
            raise ConfigError(f"{where}{index}: expected a finite number, got {arr[~np.isfinite(arr)][0].item()!r}")


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """`value` checked (and lists turned into tuples) against the type hint `hint`; every float
    leaf finite (`check_finite`), element paths indexed (`cameras[1].pos[2]`)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        check_finite(value, where)
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping of {hint.__name__} settings, got {value!r}")
        return from_dict(hint, value, where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)} ({value!r})")
        return tuple(_coerce(v, a, f"{where}[{i}]")
                     for i, (v, a) in enumerate(zip(value, args or [Any] * len(value), strict=False)))
    if origin in (dict, Mapping) or hint is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        check_finite(value, where)
        return dict(value)
    if hint in _SCALARS:
        accepted, name = _SCALARS[hint]
        if not isinstance(value, accepted) or (hint is not bool and isinstance(value, bool)):
            raise ConfigError(f"{where}: expected {name}, got {value!r}")
        if hint is float:
            check_finite(value, where)
            return float(value)
        return value
    check_finite(value, where)
    return value


_SCALARS = {bool: (bool, "true or false"), int: (int, "an integer"), float: ((int, float), "a number"),
            str: (str, "a string")}


def from_dict(cls: type[T], data: Mapping, where: str | None = None) -> T:
    """`cls(**data)` with every key known and every value of its field's type (nested dataclasses
    from nested mappings); otherwise a one-line ConfigError naming the key."""
    where = where or cls.__name__
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping, got {data!r}")
    hints, names = typing.get_type_hints(cls), [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(names)})")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except FieldError as exc:
        raise ConfigError(exc.at(where)) from exc
    except TypeError as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def override(cfg: T, overrides: Mapping[str, Any], where: str | None = None) -> T:
    """A copy of `cfg` with dotted-key overrides applied (`"train.steps"` into a nested config)."""
    where = where or type(cfg).__name__
    nested: dict[str, dict] = {}
    flat: dict[str, Any] = {}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            flat[head] = value
    data = to_dict(cfg)
    names = {f.name for f in dataclasses.fields(cfg)}
    for head, sub in nested.items():
        inner = getattr(cfg, head, None) if head in names else None
        if not dataclasses.is_dataclass(inner):
            raise ConfigError(f"{where}: unknown key {head}.{next(iter(sub))} ({head!r} is not a nested config)")
        data[head] = to_dict(override(inner, sub, f"{where}.{head}"))
    data.update(flat)
    return from_dict(type(cfg), data, where)


def parse_sets(items: list[str] | None) -> dict[str, Any]:
    """`["a.b=3", "name=sna", "channels=[8,16]"]` -> {"a.b": 3, "name": "sna", "channels": [8, 16]}."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r} is not key=value")
        try:
            value = yaml.safe_load(text) if text.strip() else ""
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {item!r}: cannot read the value ({str(exc).splitlines()[0]})") from exc
        out[key.strip()] = _numbers(value)
    return out


def _numbers(value: Any) -> Any:
    """Strings YAML 1.1 leaves unread (1e-3, nan, inf) as numbers, at any depth of lists and mappings."""
    if isinstance(value, list):
        return [_numbers(v) for v in value]
    if isinstance(value, dict):
        return {k: _numbers(v) for k, v in value.items()}
    if isinstance(value, str):
        try:
            return float(value) if any(ch in value for ch in ".eE") or value.lower().lstrip("+-") in ("inf", "nan") \
                else int(value)
        except ValueError:
            pass
    return value


class Presets:
    """Named override dicts for one config class: `presets.make("cpu", {"train.steps": 10})`."""

    def __init__(self, default: Any, presets: Mapping[str, Mapping[str, Any]]):
        self.default, self.presets = default, dict(presets)

    @property
    def names(self) -> list[str]:
        return list(self.presets)

    def make(self, name: str | None = None, overrides: Mapping[str, Any] | None = None) -> Any:
        """The default config, then preset `name`'s overrides, then `overrides` (dotted keys)."""
        cfg = self.default
        if name is not None:
            if name not in self.presets:
                raise ConfigError(f"unknown preset {name!r}: choose one of {', '.join(self.presets)}")
            cfg = override(cfg, self.presets[name], f"preset {name}")
        return override(cfg, overrides or {}) if overrides else cfg
