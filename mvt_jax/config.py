"""Config plumbing shared by every stage: frozen dataclasses, dotted overrides, JSON round trips.

Each stage keeps its own frozen dataclass with defaults next to its code (the environment's in
envs/, the collector's in mvt_jax/data, ...). Frozen dataclasses are hashable, so a whole config
can be a static argument of `jax.jit`. This module only knows how to edit, check and serialise
them; it knows nothing about any stage.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar

C = TypeVar("C")


def require(condition: bool, message: str) -> None:
    """Raises ValueError(message) unless condition holds (config checks before any jit)."""
    if not condition:
        raise ValueError(message)


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _parse_scalar(text: str, kind: Any, key: str) -> Any:
    if kind is bool:
        lowered = text.strip().lower()
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{key}: expected a boolean (true/false), got {text!r}")
    if kind is int:
        try:
            return int(text)
        except ValueError:
            raise ValueError(f"{key}: expected an integer, got {text!r}") from None
    if kind is float:
        try:
            return float(text)
        except ValueError:
            raise ValueError(f"{key}: expected a number, got {text!r}") from None
    if kind is str:
        return text
    raise ValueError(f"{key}: cannot parse a value of type {kind} from the command line")


def _parse_value(text: str, kind: Any, key: str) -> Any:
    origin = typing.get_origin(kind)
    if origin in (typing.Union, types.UnionType):
        # Optional[X]: 'none' means None, anything else is parsed as X.
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        if text.strip().lower() == "none":
            return None
        return _parse_value(text, args[0], key)
    if origin is tuple:
        args = typing.get_args(kind)
        item = args[0]
        parts = [p for p in text.strip("()[] ").split(",") if p.strip()]
        return tuple(_parse_scalar(p.strip(), item, key) for p in parts)
    if typing.get_origin(kind) is typing.Literal:
        choices = typing.get_args(kind)
        if text not in choices:
            raise ValueError(f"{key}: expected one of {list(choices)}, got {text!r}")
        return text
    return _parse_scalar(text, kind, key)


def field_names(cfg: Any, prefix: str = "") -> list[str]:
    """All dotted leaf names of a (nested) config dataclass, for error messages and --help."""
    names = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            names += field_names(value, prefix + f.name + ".")
        else:
            names.append(prefix + f.name)
    return names


def override(cfg: C, key: str, text: str) -> C:
    """Returns cfg with the dotted field `key` set to `text` parsed as that field's type; an
    unknown key is refused with the fields it most likely meant."""
    message = _unknown_field_message(cfg, key)
    if message:
        raise ValueError(message)
    return _set_field(cfg, key, text)


def _set_field(cfg: C, key: str, text: str) -> C:
    head, _, rest = key.partition(".")  # head is a field of cfg: override() checked the key
    current = getattr(cfg, head)
    if rest:
        if not dataclasses.is_dataclass(current):
            raise ValueError(f"config field {head!r} has no sub-field {rest!r}")
        return dataclasses.replace(cfg, **{head: _set_field(current, rest, text)})
    if dataclasses.is_dataclass(current):
        raise ValueError(f"config field {key!r} is a group; set one of its fields instead")
    kind = _field_types(type(cfg))[head]
    return dataclasses.replace(cfg, **{head: _parse_value(text, kind, key)})


def _unknown_field_message(cfg: Any, key: str) -> str | None:
    """None if `key` names a field or group of cfg (or a leaf's would-be sub-field, which
    _set_field refuses), else an error naming the likeliest fields meant: those ending in the
    same name (`peg_shape` -> `env.peg_shape`), then close spellings, else the fields of the
    group it names, else all."""
    names = field_names(cfg)
    parts = key.split(".")
    if any(".".join(parts[:i]) in names for i in range(1, len(parts) + 1)):
        return None
    if any(name.startswith(key + ".") for name in names):
        return None
    leaf = parts[-1]
    likely = [n for n in names if n.split(".")[-1] == leaf]
    likely += [
        n for n in difflib.get_close_matches(key, names, n=3, cutoff=0.75) if n not in likely
    ]
    if likely:
        return f"unknown config field {key!r}; did you mean {' or '.join(likely)}?"
    group = ".".join(parts[:-1])
    in_group = [n for n in names if n.startswith(group + ".")] if group else []
    listed = in_group or names
    where = f"fields of {group!r}" if in_group else "valid fields"
    return f"unknown config field {key!r}; {where}: {', '.join(listed)}"


def apply_overrides(cfg: C, overrides: Iterable[str]) -> C:
    """Applies 'a.b.c=value' strings in order (later ones win)."""
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"override {item!r} is not of the form key=value")
        cfg = override(cfg, key.strip(), text)
    return cfg


def to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-ready nested dict of a config dataclass (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def from_dict(cls: type[C], data: Mapping[str, Any]) -> C:
    """Rebuilds a config dataclass from `to_dict` output; unknown keys are an error."""
    hints = _field_types(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown fields {sorted(unknown)}")
    kwargs = {}
    for name, value in data.items():
        kind = hints[name]
        if dataclasses.is_dataclass(kind):
            kwargs[name] = from_dict(kind, value)
        elif typing.get_origin(kind) is tuple:
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def as_current(cls: type, data: Any) -> dict[str, Any] | None:
    """A saved `to_dict` of a `cls` config as `to_dict` would write it today, for comparing a
    saved config with the one in use: fields added since it was saved take their defaults (a new
    field's default keeps the old behaviour), so an upgrade does not orphan saved work; a field
    since removed, or data that is no such config, gives None (a different config)."""
    try:
        return to_dict(from_dict(cls, data))
    except (ValueError, TypeError, AttributeError):
        return None
