"""Strict configuration loading: typed, frozen dataclass schemas filled from TOML files.

A schema is a frozen dataclass whose fields carry their valid range or choices through `spec(...)`.
`load_config(path, Schema)` reads TOML, rejects unknown keys (naming the file, the key and the known
keys), wrong types, non-finite numbers (NaN always; ±inf unless the field's `spec(allow_inf=True)`),
out-of-range values and values outside `choices`, then runs each dataclass's
optional `validate()` method for cross-field checks. A file may start with `extends = "other.toml"`
(relative to itself): the other file is loaded first and this one's tables are merged over it.

Supported field types: bool, int, float (ints accepted), str, Literal[...], nested dataclasses,
tuple[T, ...] of scalars or dataclasses (TOML arrays / arrays of tables), and `T | None`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from aerial_common.errors import ConfigError

T = TypeVar("T")

_MISSING = dataclasses.MISSING


def spec(
    default: Any = _MISSING,
    *,
    lo: float | None = None,
    hi: float | None = None,
    choices: tuple[Any, ...] | None = None,
    doc: str = "",
    default_factory: Any = _MISSING,
    allow_inf: bool = False,
) -> Any:
    """A dataclass field with validation metadata: inclusive range [lo, hi] and/or allowed choices.
    A float field rejects NaN always and ±inf unless `allow_inf`."""
    meta = {"lo": lo, "hi": hi, "choices": choices, "doc": doc, "allow_inf": allow_inf}
    if default_factory is not _MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    if default is _MISSING:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def read_toml(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Read a TOML file, resolving `extends` chains. Errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: configuration file not found")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ConfigError(f"{path}: 'extends' must be a file name string")
    parent_path = (path.parent / parent).resolve()
    if parent_path in _seen:
        raise ConfigError(f"{path}: 'extends' forms a cycle through {parent_path.name}")
    return _merge(read_toml(parent_path, (*_seen, path.resolve())), data)


def load_config(path: str | Path, schema: type[T], overrides: dict[str, Any] | None = None) -> T:
    """Load `path` into the frozen dataclass `schema`, strictly. `overrides` (nested dict) wins."""
    data = read_toml(path)
    if overrides:
        data = _merge(data, overrides)
    return from_dict(data, schema, source=str(path))


def from_dict(data: dict[str, Any], schema: type[T], *, source: str = "<config>", prefix: str = "") -> T:
    """Build `schema` from a plain dict with the same strict checks as `load_config`."""
    return _build(data, schema, source, prefix)


def _where(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _build(data: Any, schema: type, source: str, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: '{prefix}' must be a table, got {type(data).__name__}")
    hints = typing.get_type_hints(schema)
    known = {f.name: f for f in dataclasses.fields(schema) if f.init}
    unknown = sorted(set(data) - set(known))
    if unknown:
        where = _where(prefix, unknown[0])
        raise ConfigError(
            f"{source}: unknown key '{where}' (known keys{' in ' + prefix if prefix else ''}: "
            f"{', '.join(sorted(known))})"
        )
    kwargs: dict[str, Any] = {}
    for name, fld in known.items():
        where = _where(prefix, name)
        if name not in data:
            if fld.default is _MISSING and fld.default_factory is _MISSING:
                raise ConfigError(f"{source}: missing required key '{where}'")
            continue
        kwargs[name] = _convert(data[name], hints[name], fld.metadata, source, where)
    obj = schema(**kwargs)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except ConfigError:
            raise
        except ValueError as exc:
            raise ConfigError(f"{source}: {prefix + ': ' if prefix else ''}{exc}") from None
    return obj


def _convert(value: Any, tp: Any, meta: Any, source: str, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        if len(non_none) == 1:
            return _convert(value, non_none[0], meta, source, where)
        raise ConfigError(f"{source}: '{where}': unsupported union type in schema")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(
                f"{source}: '{where}' = {value!r} is not one of: {', '.join(repr(a) for a in args)}"
            )
        return value
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _build(value, tp, source, where)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{source}: '{where}' must be an array, got {type(value).__name__}")
        elem = {"allow_inf": (meta or {}).get("allow_inf", False)}  # ranges are checked below, per element
        if len(args) == 2 and args[1] is Ellipsis:
            items = [_convert(v, args[0], elem, source, f"{where}[{i}]") for i, v in enumerate(value)]
        else:
            if len(value) != len(args):
                raise ConfigError(f"{source}: '{where}' must have {len(args)} elements, got {len(value)}")
            pairs = enumerate(zip(value, args))
            items = [_convert(v, a, elem, source, f"{where}[{i}]") for i, (v, a) in pairs]
        out = tuple(items)
        _check_range_seq(out, meta, source, where)
        return out
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: '{where}' must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: '{where}' must be an integer, got {value!r}")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{source}: '{where}' must be a number, got {value!r}")
        value = float(value)
        # NaN compares false with every bound, so the range check below would let it through.
        if math.isnan(value) or (math.isinf(value) and not (meta or {}).get("allow_inf", False)):
            raise ConfigError(f"{source}: '{where}' = {value!r} is not a finite number")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{where}' must be a string, got {value!r}")
    else:
        raise ConfigError(f"{source}: '{where}': unsupported type {tp!r} in schema")
    _check_scalar(value, meta, source, where)
    return value


def _check_scalar(value: Any, meta: Any, source: str, where: str) -> None:
    if not meta:
        return
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(
            f"{source}: '{where}' = {value!r} is not one of: {', '.join(repr(c) for c in choices)}"
        )
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and value < lo or hi is not None and value > hi:
        raise ConfigError(f"{source}: '{where}' = {value!r} is out of range [{_fmt(lo)}, {_fmt(hi)}]")


def _check_range_seq(values: tuple[Any, ...], meta: Any, source: str, where: str) -> None:
    for i, v in enumerate(values):
        if isinstance(v, int | float) and not isinstance(v, bool):
            _check_scalar(v, meta, source, f"{where}[{i}]")


def _fmt(bound: float | None) -> str:
    return "-inf" if bound is None else f"{bound:g}"


def to_dict(cfg: Any) -> Any:
    """Plain, JSON-serialisable form of a config (for writing the resolved config into a run)."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, tuple | list):
        return [to_dict(v) for v in cfg]
    return cfg


def dump_json(cfg: Any) -> str:
    return json.dumps(to_dict(cfg), indent=2, sort_keys=False)
