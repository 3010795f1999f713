"""Configs: frozen dataclasses, one strict (de)serialiser, one preset mechanism, `--set` overrides.

- `to_dict(cfg)` / `from_dict(cls, d)`: JSON-ready dicts; an unknown or mistyped key is a one-line
  ConfigError naming it (checkpoint configs and `--set` go through the same code).
- `override(cfg, {"train.steps": 100, "channels": [8, 16]})`: dotted keys into nested dataclasses.
- `parse_sets(["train.steps=100", "model=dna"])`: `--set key=value` pairs, values read as YAML
  scalars/lists (`safe_load`: no code runs).
- `Presets`: named override dicts applied to a default config; the one way sizes are named.
"""

from __future__ import annotations

import dataclasses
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


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """`value` checked (and lists turned into tuples) against the type hint `hint`."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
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
            return tuple(_coerce(v, args[0], where) for v in value)
        if args and len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)} ({value!r})")
        return tuple(_coerce(v, a, where) for v, a in zip(value, args or [Any] * len(value), strict=False))
    if origin in (dict, Mapping) or hint is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return dict(value)
    if hint in _SCALARS:
        accepted, name = _SCALARS[hint]
        if not isinstance(value, accepted) or (hint is not bool and isinstance(value, bool)):
            raise ConfigError(f"{where}: expected {name}, got {value!r}")
        return float(value) if hint is float else value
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
        if isinstance(value, str):  # YAML 1.1 reads 1e-3 as a string
            try:
                value = float(value) if any(ch in value for ch in ".eE") or value.lower() in ("inf", "nan") \
                    else int(value)
            except ValueError:
                pass
        out[key.strip()] = value
    return out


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
