"""YAML data to a frozen dataclass, by its type hints, with navd's error messages.

Handled: nested dataclasses, ``Literal[...]``, ``int`` accepted where ``float`` is asked,
``list``/``tuple``, ``dict[str, X]``, ``Optional``/unions, ``Path`` (resolved against the file's
directory). Unknown keys are refused with the closest known one; each numeric field is checked
against its range (navd.ranges); then the class's ``validate()`` runs, which raises ConfigError
(``key`` relative to the class) or returns its problems as ``[(key, reason)]``.
A field with ``{"include": True}`` in its metadata may be given as the path of a YAML file
holding it (``car: cars/rav4.yaml``); its errors name that file.

Written out here rather than with cattrs or pydantic (issue 25 measured both): cattrs kept every
message but took more code than it removed (hooks for navd's messages plus a walk of its
exception groups) and ~50 ms more at start; pydantic validates a stdlib dataclass from a dict
only in lax mode, which takes "1e3" for a number and 1 for true, and costs ~140 ms at start.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from pathlib import Path
from typing import Any, Literal, Optional, Union

from navd.config.reasons import show, unknown, yaml_name
from navd.config.yamlsafe import MAX_YAML_BYTES, parse_yaml, read_limited
from navd.errors import ConfigError
from navd.ranges import out_of_range
from navd.textsafe import printable


class Ctx:
    """Where we are: the file (for messages) and the directory relative paths resolve against."""

    def __init__(self, file: Optional[Path], base: Path, read: Optional[dict] = None):
        self.file = file
        self.base = base
        #: path -> the bytes read from it (shared with the contexts of included files)
        self.read: dict[Path, bytes] = {} if read is None else read
        #: field name -> the file it was included from
        self.included: dict[str, Path] = {}

    def error(self, key: str, reason: str) -> ConfigError:
        return ConfigError(reason, file=printable(str(self.file)) if self.file else None,
                           key=printable(key) if key else None)

    def read_yaml(self, path: Path, key: str) -> Any:
        """The YAML document at ``path``, its bytes kept in ``read``; a read error names ``key``."""
        try:
            text = read_limited(path, MAX_YAML_BYTES)
        except OSError as exc:
            raise self.error(key, f"cannot read {printable(str(path))}: {exc.strerror}") from None
        self.read[path] = text
        return parse_yaml(text, str(path))


def _tname(tp: Any) -> str:
    """A type as a message names it: number, list of string, 'km/h' | 'mph', ..."""
    if tp is type(None):
        return "null"
    if isinstance(tp, type):
        return {"str": "string", "int": "integer", "float": "number", "bool": "boolean",
                "Path": "path"}.get(tp.__name__, tp.__name__)
    origin = typing.get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in typing.get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_tname(a) for a in typing.get_args(tp))
    if origin in (list, tuple):
        return f"list of {_tname(typing.get_args(tp)[0])}"
    if origin is dict:
        return f"mapping of {_tname(typing.get_args(tp)[1])}"
    return str(tp)


def build(tp: Any, value: Any, key: str, ctx: Ctx) -> Any:
    """Turn YAML data ``value`` into an instance of type ``tp``, or raise ConfigError at ``key``."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return build_dataclass(tp, value, key, ctx)
    if origin in (Union, types.UnionType):
        return _build_union(tp, value, key, ctx)
    if origin is Literal:
        allowed = typing.get_args(tp)
        # bool is an int in Python: never let True stand for 1
        if isinstance(value, bool) or value not in allowed:
            raise ctx.error(key, f"must be one of {', '.join(repr(a) for a in allowed)}, got {show(value)}")
        return value
    if origin in (list, tuple):
        return _build_list(tp, value, key, ctx)
    if origin is dict:
        return _build_mapping(tp, value, key, ctx)
    return _build_scalar(tp, value, key, ctx)


def _build_union(tp: Any, value: Any, key: str, ctx: Ctx) -> Any:
    args = typing.get_args(tp)
    if value is None:
        if type(None) in args:
            return None
        raise ctx.error(key, f"must be {_tname(tp)}, got null")
    errors = []
    for arm in args:
        if arm is type(None):
            continue
        try:
            return build(arm, value, key, ctx)
        except ConfigError as exc:
            errors.append(exc)
    if len(errors) == 1:
        raise errors[0]
    raise ctx.error(key, f"must be {_tname(tp)}, got {yaml_name(value)} {show(value)}")


def _build_list(tp: Any, value: Any, key: str, ctx: Ctx) -> Any:
    args = typing.get_args(tp)
    if typing.get_origin(tp) is tuple and len(args) == 2 and args[1] is not Ellipsis:
        raise TypeError(f"unsupported config type {tp} at {key}")  # only tuple[X, ...]
    if not isinstance(value, list):
        raise ctx.error(key, f"must be a list, got {yaml_name(value)} {show(value)}")
    items = [build(args[0], v, f"{key}[{i}]", ctx) for i, v in enumerate(value)]
    return tuple(items) if typing.get_origin(tp) is tuple else items


def _build_mapping(tp: Any, value: Any, key: str, ctx: Ctx) -> dict:
    vt = typing.get_args(tp)[1]
    if not isinstance(value, dict):
        raise ctx.error(key, f"must be a mapping, got {yaml_name(value)} {show(value)}")
    out = {}
    for k, v in value.items():
        if not isinstance(k, str):
            raise ctx.error(f"{key}.{k}", "keys must be strings")
        out[k] = build(vt, v, f"{key}.{k}", ctx)
    return out


def _build_scalar(tp: Any, value: Any, key: str, ctx: Ctx) -> Any:
    """bool, int, float (an int taken, NaN refused), str, or Path (resolved against ctx.base)."""
    got = f"got {yaml_name(value)} {show(value)}"
    if tp is bool:
        if not isinstance(value, bool):
            raise ctx.error(key, f"must be a boolean, {got}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ctx.error(key, f"must be an integer, {got}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ctx.error(key, f"must be a number, {got}")
        try:
            v = float(value)
        except OverflowError:  # an integer beyond a float's range: 10**400
            raise ctx.error(key, f"must be a number, got an integer too large for one: {show(value)}") from None
        if math.isnan(v):
            raise ctx.error(key, "must be a number, got NaN")
        return v
    if tp is str:
        if not isinstance(value, str):
            raise ctx.error(key, f"must be a string, {got}")
        return value
    if tp is Path:
        if not isinstance(value, str) or not value:
            raise ctx.error(key, f"must be a path (string), {got}")
        p = Path(value).expanduser()
        return p if p.is_absolute() else (ctx.base / p).resolve()
    raise TypeError(f"unsupported config type {tp!r} at {key}")


def build_dataclass(cls: type, value: Any, key: str, ctx: Ctx) -> Any:
    """An instance of dataclass ``cls`` from the mapping ``value`` (None = every default)."""
    if value is None:
        value = {}
    if not isinstance(value, dict):
        raise ctx.error(key, f"must be a mapping, got {yaml_name(value)} {show(value)}")
    hints, fields = _fields(cls)
    prefix = f"{key}." if key else ""
    for k in value:
        if k not in fields:
            raise ctx.error(f"{prefix}{k}", unknown("key", k, fields))
    kwargs = {}
    for name, f in fields.items():
        sub = f"{prefix}{name}"
        if name in value:
            if f.metadata.get("include") and isinstance(value[name], str):
                kwargs[name] = _include(hints[name], value[name], sub, ctx)
            else:
                kwargs[name] = build(hints[name], value[name], sub, ctx)
            _check_range(f, kwargs[name], sub, ctx)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ctx.error(sub, "required key missing")
    obj = cls(**kwargs)
    _validate(obj, key, ctx)
    return obj


@functools.cache
def _fields(cls: type) -> tuple[dict[str, Any], dict[str, dataclasses.Field]]:
    """The type hints of ``cls`` and its fields read from YAML (once per class)."""
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and f.metadata.get("yaml", True)}
    return typing.get_type_hints(cls), fields


def _include(tp: Any, name: str, key: str, ctx: Ctx) -> Any:
    """Field ``key`` from the YAML file ``name``, whose one top-level key is ``key``."""
    path = Path(name).expanduser()
    path = path if path.is_absolute() else (ctx.base / path).resolve()
    raw = ctx.read_yaml(path, key)
    inner = Ctx(path, path.parent, ctx.read)
    if not isinstance(raw, dict) or key not in raw:
        raise inner.error(key, f"a {key} file must have a top-level '{key}:' mapping")
    for k in raw:
        if k != key:
            raise inner.error(k, unknown(f"top-level key in a {key} file", k, [key]))
    ctx.included[key] = path
    return build_dataclass(tp, raw[key], key, inner)


def _check_range(f: dataclasses.Field, value: Any, key: str, ctx: Ctx) -> None:
    """``value`` of field ``f`` inside the field's range (navd.ranges), each value of a mapping
    (``output.ids``) too."""
    if isinstance(value, dict):
        for k, v in value.items():
            _check_range(f, v, f"{key}.{k}", ctx)
        return
    reason = out_of_range(f, value)
    if reason is not None:
        raise ctx.error(key, reason)


def _validate(obj: Any, key: str, ctx: Ctx) -> None:
    """``obj.validate()``: a ConfigError (key relative to obj) or problems as [(key, reason)]."""
    check = getattr(obj, "validate", None)
    if check is None:
        return
    prefix = f"{key}." if key else ""
    try:
        problems = check()
    except ConfigError as exc:
        if exc.file:  # already complete (e.g. raised inside a car file)
            raise
        raise ctx.error(f"{prefix}{exc.key}" if exc.key else key, exc.reason) from None
    # FilterConfig and AlertConfig return their problems as [(key, reason), ...] instead of raising
    if problems:
        sub, reason = problems[0]
        raise ctx.error(f"{prefix}{sub}" if sub else key, reason)
