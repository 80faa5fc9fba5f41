"""Configuration: TOML files loaded once, at the edge, into frozen dataclasses.

Every parameter dataclass in the project declares its keys as dataclass fields;
bounds travel in the field metadata (see :func:`bounded`). :func:`from_table`
turns one TOML table into such a dataclass and refuses, naming the key and the
file, any unknown key, missing key, wrong type or value out of range. Nested
dataclass fields are read from sub-tables. Nothing here keeps global state.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import tomllib
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import roller_rig.config
from roller_rig.rig.errors import ConfigError

T = TypeVar("T")

CONFIG_DIR = Path(str(importlib.resources.files(roller_rig.config)))
"""The folder of the default configuration files and the DBC (package data of
``roller_rig.config``, the repository's config/ folder)."""


def config_file(value: str | Path, source: str | Path, key: str) -> Path:
    """The file that key ``key`` of configuration file ``source`` names.

    An absolute ``value`` is taken as it is; a relative one (``~`` expanded first) is
    relative to the folder of ``source``, so a configuration folder can be copied
    anywhere (e.g. /etc/roller-rig) and its files keep naming each other. ``key`` is how
    the error names the key, e.g. ``"[files] loop"``. A file that does not exist is a
    :class:`ConfigError` naming ``source``, the key and the resolved path.
    """
    p = Path(value).expanduser()
    if not p.is_absolute():
        p = Path(source).parent / p
    if not p.is_file():
        raise ConfigError(f"{source}: {key} = {str(value)!r}: {p}: file not found")
    return p


def bounded(
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    choices: Sequence[object] | None = None,
    unit: str = "",
    default: Any = dataclasses.MISSING,
) -> Any:
    """A dataclass field with range metadata checked by :func:`from_table`.

    ``gt``/``ge``/``lt``/``le`` bound a number, ``choices`` lists the allowed values,
    ``unit`` documents the SI unit. ``default`` makes the key optional in the file.
    """
    meta = {"gt": gt, "ge": ge, "lt": lt, "le": le, "choices": choices, "unit": unit}
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a missing or malformed file is a :class:`ConfigError`."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{p}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from exc
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc}") from exc


def _within(key: str, v: float, bound: float) -> bool:
    if key == "gt":
        return v > bound
    if key == "ge":
        return v >= bound
    if key == "lt":
        return v < bound
    return v <= bound


def _check_value(name: str, value: Any, hint: Any, meta: Mapping[str, Any], where: str) -> Any:
    origin = typing.get_origin(hint)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: key '{name}' must be a number, got {value!r}")
        value = float(value)
        if math.isnan(value):
            raise ConfigError(f"{where}: key '{name}' is NaN")
    elif hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: key '{name}' must be an integer, got {value!r}")
    elif hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: key '{name}' must be true or false, got {value!r}")
    elif hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: key '{name}' must be a string, got {value!r}")
    elif origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, list):
            raise ConfigError(f"{where}: key '{name}' must be an array, got {value!r}")
        elem = args[0]
        value = tuple(
            _check_value(f"{name}[{i}]", v, elem, {}, where) for i, v in enumerate(value)
        )
        return value
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        for key, text in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
            bound = meta.get(key)
            if bound is not None and not _within(key, float(value), float(bound)):
                unit = f" {meta['unit']}" if meta.get("unit") else ""
                raise ConfigError(
                    f"{where}: key '{name}' = {value!r}{unit} is out of range "
                    f"(must be {text} {bound!r})"
                )
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(
            f"{where}: key '{name}' = {value!r} is not one of {', '.join(map(repr, choices))}"
        )
    return value


def from_table(cls: type[T], table: Mapping[str, Any], where: str) -> T:
    """Build dataclass ``cls`` from a TOML table, validating every key.

    ``where`` names the file and table for error messages, e.g. ``"config/plant.toml [rig]"``.
    """
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: expected a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {', '.join(repr(u) for u in unknown)}; "
            f"known keys are {', '.join(sorted(fields))}"
        )
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        hint = hints[name]
        if name not in table:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{where}: missing key '{name}'")
            continue
        value = table[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = from_table(hint, value, f"{where}.{name}")  # type: ignore[arg-type]
        else:
            kwargs[name] = _check_value(name, value, hint, f.metadata, where)
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def apply_overrides(doc: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Apply ``section.key=value`` overrides (values parsed as TOML) to a loaded document.

    Returns a new document; ``doc`` is not changed.
    """
    out: dict[str, Any] = {k: (dict(v) if isinstance(v, dict) else v) for k, v in doc.items()}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected section.key=value")
        path, raw = item.split("=", 1)
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        keys = path.strip().split(".")
        node: dict[str, Any] = out
        for k in keys[:-1]:
            child = node.get(k)
            child = dict(child) if isinstance(child, dict) else {}
            node[k] = child
            node = child
        node[keys[-1]] = value
    return out


def as_dict(obj: Any) -> dict[str, Any]:
    """A frozen parameter dataclass as a plain dict (for JSON, logs and metadata)."""
    return dataclasses.asdict(obj)
