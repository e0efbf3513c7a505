"""Typed configs: frozen dataclasses, command-line overrides, JSON, and config files.

A config is a frozen dataclass whose fields are ``int``, ``float``, ``bool``, ``str``, tuples of
those, ``X | None`` of any of them, or nested config dataclasses. Config *files* live in
``configs/`` and define a module-level ``CONFIG`` (or a function ``config()`` returning one)::

    cfg = load_config("configs/world_model_tiny.py")  # or load_config("world_model_tiny")
    cfg = apply_overrides(cfg, ["train.steps=10", "model.denoiser.levels=8,8"])
    save_json(cfg, run_dir / "config.json")
    assert from_dict(type(cfg), to_dict(cfg)) == cfg

Every problem raises :class:`ConfigError` naming the key (with close matches for a typo), the
expected type and the value found.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.util
import json
import os
import sys
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from wpjax.fileio import atomic_path

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
_NONE = ("none", "null")
_TRUE = ("true", "1", "yes", "on")
_FALSE = ("false", "0", "no", "off")


class ConfigError(ValueError):
    """A bad config key, value, dict or config file."""


def _field_types(cls: type) -> dict[str, Any]:
    """Resolved type hints of a dataclass's fields (they are strings under PEP 563)."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _is_config(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _optional(tp: Any) -> tuple[Any, bool]:
    """``(X, True)`` for ``X | None`` / ``Optional[X]``, else ``(tp, False)``."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def _type_name(tp: Any) -> str:
    return tp.__name__ if isinstance(tp, type) else str(tp).replace("typing.", "")


def all_keys(config_or_cls: Any, prefix: str = "") -> list[str]:
    """Every dotted leaf key of a config class or instance, e.g. ``"optim.lr"``."""
    cls = config_or_cls if isinstance(config_or_cls, type) else type(config_or_cls)
    keys = []
    for name, tp in _field_types(cls).items():
        inner, _ = _optional(tp)
        if _is_config(inner):
            keys += all_keys(inner, f"{prefix}{name}.")
        else:
            keys.append(prefix + name)
    return keys


def _unknown(key: str, config: Any, where: str) -> ConfigError:
    keys = all_keys(config)
    close = difflib.get_close_matches(key, keys, n=3, cutoff=0.6)
    if not close:  # a typo in the last part only, e.g. "train.step" for "train.steps"
        tail = key.rsplit(".", 1)[-1]
        close = [k for k in keys if difflib.get_close_matches(tail, [k.rsplit(".", 1)[-1]])][:3]
    hint = f"; did you mean {' or '.join(close)}?" if close else ""
    cls = config if isinstance(config, type) else type(config)
    return ConfigError(f"{where}: unknown config key {key!r} in {cls.__name__}{hint}")


def parse_value(text: str, tp: Any, key: str = "value") -> Any:
    """Converts the command-line string ``text`` to a value of type ``tp``.

    ``bool`` accepts true/false/1/0/yes/no/on/off; tuples accept ``8,8``, ``(8, 8)`` or
    ``[8, 8]`` (``()`` for empty); ``X | None`` accepts ``none``/``null``.

    Raises:
        ConfigError: naming ``key``, the expected type and ``text``.
    """
    inner, optional = _optional(tp)
    s = text.strip()
    if optional and s.lower() in _NONE:
        return None
    want = f"{key}: expected {_type_name(tp)}, got {text!r}"
    if inner is bool:
        if s.lower() in _TRUE:
            return True
        if s.lower() in _FALSE:
            return False
        raise ConfigError(f"{want} (use true or false)")
    if inner in (int, float):
        try:
            return inner(s)
        except ValueError:
            raise ConfigError(want) from None
    if inner is str:
        return s
    if typing.get_origin(inner) is tuple:
        args = typing.get_args(inner)
        body = s[1:-1] if s[:1] + s[-1:] in ("()", "[]") else s
        parts = [p for p in (x.strip() for x in body.split(",")) if p] if body.strip() else []
        if len(args) == 2 and args[1] is Ellipsis:
            elem_types = [args[0]] * len(parts)
        else:
            elem_types = list(args)
            if len(parts) != len(elem_types):
                raise ConfigError(f"{want} ({len(elem_types)} comma-separated values)")
        return tuple(parse_value(p, t, key) for p, t in zip(parts, elem_types, strict=True))
    if _is_config(inner):
        raise ConfigError(f"{key} is a section of {len(all_keys(inner))} keys; set {key}.<field>")
    raise ConfigError(f"{key}: fields of type {_type_name(tp)} cannot be set from the command line")


def _set(config: Any, path: list[str], text: str, full_key: str) -> Any:
    types_ = _field_types(type(config))
    name = path[0]
    if name not in types_:
        raise KeyError(name)
    tp = types_[name]
    if len(path) == 1:
        value = parse_value(text, tp, full_key)
    else:
        inner, _ = _optional(tp)
        current = getattr(config, name)
        if not _is_config(inner):
            raise KeyError(name)
        if current is None:
            current = inner()
        value = _set(current, path[1:], text, full_key)
    try:
        return dataclasses.replace(config, **{name: value})
    except (ValueError, TypeError) as e:  # the dataclass's own validation
        raise ConfigError(f"{full_key}={text}: {e}") from e


def apply_overrides(config: Any, overrides: Sequence[str]) -> Any:
    """Returns ``config`` with each ``key=value`` / ``section.key=value`` applied in order.

    Args:
        config: a config dataclass instance.
        overrides: strings such as ``"train.steps=100"``, ``"model.denoiser.dtype=bfloat16"``.

    Raises:
        ConfigError: malformed override, unknown key (with close matches) or bad value.
    """
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"override {item!r} is not of the form key=value")
        try:
            config = _set(config, key.split("."), text, key)
        except KeyError:
            raise _unknown(key, config, f"override {item!r}") from None
    return config


def to_dict(config: Any) -> dict[str, Any]:
    """A plain JSON-ready dict of a config (tuples become lists)."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        return v

    return plain(config)


def _convert(value: Any, tp: Any, key: str) -> Any:
    inner, optional = _optional(tp)
    if value is None:
        if optional:
            return None
        raise ConfigError(f"{key}: expected {_type_name(tp)}, got null")
    if _is_config(inner):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a dict for {inner.__name__}, got {value!r}")
        return from_dict(inner, value, prefix=f"{key}.")
    if typing.get_origin(inner) is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list for {_type_name(tp)}, got {value!r}")
        args = typing.get_args(inner)
        elems = [args[0]] * len(value) if args[1:] == (Ellipsis,) else list(args)
        if len(elems) != len(value):
            raise ConfigError(f"{key}: expected {len(elems)} values, got {value!r}")
        return tuple(_convert(v, t, key) for v, t in zip(value, elems, strict=True))
    if inner is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if inner in (int, float, bool, str) and type(value) is not inner:
        raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}")
    return value


def from_dict(cls: type, data: Mapping[str, Any], prefix: str = "") -> Any:
    """Builds config class ``cls`` from a dict of :func:`to_dict` (missing keys: defaults).

    Raises:
        ConfigError: an unknown key or a value of the wrong type, naming the dotted key.
    """
    types_ = _field_types(cls)
    kwargs = {}
    for name, value in data.items():
        if name not in types_:
            raise _unknown(name, cls, f"from_dict{' at ' + prefix[:-1] if prefix else ''}")
        kwargs[name] = _convert(value, types_[name], prefix + name)
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{prefix or cls.__name__}: {e}") from e


def save_json(config: Any, path: str | os.PathLike) -> Path:
    """Writes ``to_dict(config)`` to ``path`` atomically (temporary file, then rename)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(to_dict(config), indent=2) + "\n")
    return path


def load_json(cls: type, path: str | os.PathLike) -> Any:
    """Reads a config of class ``cls`` written by :func:`save_json`."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: cannot read config JSON ({e})") from e
    try:
        return from_dict(cls, data)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from e


def load_config(name_or_path: str | os.PathLike) -> Any:
    """Loads the config defined by a file in ``configs/``.

    Args:
        name_or_path: a path to a ``.py`` file, or a name such as ``world_model_tiny`` looked up
            as ``configs/<name>.py`` of this checkout.

    Returns:
        The file's ``CONFIG`` (or the result of its ``config()``), a config dataclass.

    Raises:
        ConfigError: no such file, or it defines no config dataclass.
    """
    path = Path(name_or_path)
    if path.suffix != ".py" and not path.exists():
        path = CONFIG_DIR / f"{name_or_path}.py"
    if not path.is_file():
        known = sorted(p.stem for p in CONFIG_DIR.glob("*.py") if p.stem != "__init__")
        raise ConfigError(f"config file {path} not found; configs in {CONFIG_DIR}: {known}")
    module_name = f"_wpjax_config_{path.stem}"
    spec = importlib.util.spec_from_file_location(module_name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module  # dataclasses defined in the file need their module
    spec.loader.exec_module(module)
    if hasattr(module, "CONFIG"):
        config = module.CONFIG
    elif callable(getattr(module, "config", None)):
        config = module.config()
    else:
        raise ConfigError(f"{path}: defines neither CONFIG nor config()")
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise ConfigError(f"{path}: CONFIG must be a config dataclass instance, got {config!r}")
    return config


def diff(a: Any, b: Any) -> list[str]:
    """Dotted keys whose values differ between two configs of the same class."""
    da, db = _flatten(to_dict(a)), _flatten(to_dict(b))
    return sorted(k for k in da.keys() | db.keys() if da.get(k) != db.get(k))


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out
