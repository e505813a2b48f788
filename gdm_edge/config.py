"""Frozen-dataclass configs from TOML files and command-line overrides.

One frozen dataclass per entry point; nested dataclasses become TOML tables.
``build(cls, data)`` rejects unknown fields with a one-line ConfigError, and
``to_toml`` writes the resolved config next to the artefacts it produced.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import typing
from pathlib import Path
from typing import Any

from gdm_edge.errors import ConfigError, InputFileError

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10 (Ubuntu 22.04, JetPack 6 companion computers): the same parser, as a package
    import tomli as tomllib


def load_toml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise InputFileError(p, "config file not found")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise InputFileError(p, f"not valid TOML ({e})") from e


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_dataclass_type(t: Any) -> bool:
    return isinstance(t, type) and dataclasses.is_dataclass(t)


def _coerce(name: str, hint: Any, value: Any) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if _is_dataclass_type(hint):
        if not isinstance(value, dict):
            raise ConfigError(name, value, f"a table of {hint.__name__} fields")
        return build(hint, value, prefix=name + ".")
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if value is None:
            raise ConfigError(name, value, "a value")
        return _coerce(name, inner[0], value)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(name, value, "a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(name, args[0], v) for v in value)
        if len(args) != len(value):
            raise ConfigError(name, value, f"a list of {len(args)} values")
        return tuple(_coerce(name, a, v) for a, v in zip(args, value))
    if hint is dict or origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(name, value, "a table")
        return value
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(name, value, "true or false")
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (
                isinstance(value, float) and not math.isfinite(value)) or int(value) != value:
            raise ConfigError(name, value, "an integer")
        return int(value)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(name, value, "a number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(name, value, "a string")
        return value
    return value


def build(cls: type, data: dict[str, Any] | None = None, prefix: str = "") -> Any:
    """Instantiate dataclass ``cls`` from a (nested) dict, rejecting unknown fields."""
    if data is not None and not isinstance(data, dict):
        raise ConfigError(prefix.rstrip(".") or "config", data, f"a table of {cls.__name__} fields")
    data = dict(data or {})
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError("config field", prefix + unknown[0], f"one of {', '.join(sorted(names))}")
    kwargs = {k: _coerce(prefix + k, hints[k], v) for k, v in data.items()}
    return cls(**kwargs)


def override(cfg: Any, updates: dict[str, Any]) -> Any:
    """Apply dotted-path overrides (``{"gp.length_scale": 3}``) to a frozen config."""
    data = asdict(cfg)
    for path, value in updates.items():
        if value is None:
            continue
        node = data
        keys = path.split(".")
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return build(type(cfg), data)


def merge_tables(base: dict[str, Any], upd: dict[str, Any]) -> dict[str, Any]:
    """``upd`` laid over ``base``, recursing into nested tables (TOML sections)."""
    out = dict(base)
    for k, v in upd.items():
        out[k] = merge_tables(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested table as one level of dotted keys (``{"env": {"gp": {"beta": 1}}}`` → ``{"env.gp.beta": 1}``)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def asdict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(data: dict[str, Any] | Any) -> str:
    """Serialise a (nested) dict or dataclass; ``None`` fields are omitted (TOML has no null)."""
    if dataclasses.is_dataclass(data):
        data = asdict(data)
    lines: list[str] = []
    tables: list[tuple[str, dict]] = []

    def emit(prefix: str, d: dict) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                tables.append((f"{prefix}{k}", v))
            elif v is not None:
                lines.append(f"{k} = {_toml_value(v)}")

    emit("", data)
    while tables:
        name, d = tables.pop(0)
        lines.append("")
        lines.append(f"[{name}]")
        sub: list[tuple[str, dict]] = []
        for k, v in d.items():
            if isinstance(v, dict):
                sub.append((f"{name}.{k}", v))
            elif v is not None:
                lines.append(f"{k} = {_toml_value(v)}")
        tables[:0] = sub
    return "\n".join(lines) + "\n"
