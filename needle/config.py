"""TOML configuration files validated on load.

Every config schema is a pydantic model deriving from `StrictModel` (unknown keys are errors).
`load_toml` turns any problem into a `ConfigError` that names the file, the key and what is allowed.
"""
from __future__ import annotations

import copy

import tomllib
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError, ValidationInfo, field_validator

from needle.errors import ConfigError

M = TypeVar("M", bound=BaseModel)


class StrictModel(BaseModel):
    """Base for every configuration section: frozen, no unknown keys, validated defaults."""

    # NaN and infinity are never a setting: NaN passes every bound check (all comparisons are false)
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _booleans_are_booleans(cls, value: Any, info: ValidationInfo) -> Any:
        # pydantic's lax mode would read "no", "off" or 0 as False; a switch in a safety-relevant config
        # must be written as true or false
        field = cls.model_fields.get(info.field_name or "")
        if field is not None and field.annotation is bool and not isinstance(value, bool):
            raise ValueError(f"expected true or false, got {value!r}")
        return value


def _describe(error: dict[str, Any]) -> str:
    key = ".".join(str(part) for part in error["loc"]) or "(top level)"
    kind = error["type"]
    ctx = error.get("ctx") or {}
    if kind == "extra_forbidden":
        return f"unknown key '{key}'"
    if kind == "missing":
        return f"missing key '{key}'"
    if kind in ("literal_error", "enum"):
        return f"key '{key}': got {error.get('input')!r}, allowed: {ctx.get('expected', '?')}"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        bound = {"greater_than": "> ", "greater_than_equal": ">= ",
                 "less_than": "< ", "less_than_equal": "<= "}[kind]
        limit = next(iter(ctx.values()), "?")
        return f"key '{key}': got {error.get('input')!r}, allowed: {bound}{limit}"
    if kind == "value_error":
        # a validator's own message says what is wrong; the input may be a whole table
        return f"key '{key}': {error['msg'].removeprefix('Value error, ')}"
    return f"key '{key}': {error['msg']} (got {error.get('input')!r})"


def validation_message(source: str, exc: ValidationError) -> str:
    """One line naming the source file and each bad key with what is allowed."""
    details = "; ".join(_describe(e) for e in exc.errors())
    return f"{source}: {details}"


def validate(model: type[M], data: dict[str, Any], source: str = "<config>") -> M:
    """Validate a plain dict (already parsed) against `model`, raising ConfigError on failure."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(validation_message(source, exc)) from None


def deep_merge(base: dict, extra: dict) -> dict:
    """`base` with `extra` laid over it: tables merge key by key, every other value is replaced."""
    merged = copy.deepcopy(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing file or a syntax error becomes a ConfigError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: file not found (give the path to an existing .toml file)")
    try:
        with path.open("rb") as handle:
            return tomllib.load(handle)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (expected UTF-8 TOML)") from None


def load_toml(path: str | Path, model: type[M]) -> M:
    """Read and validate a TOML file against `model`."""
    return validate(model, read_toml(path), source=str(path))


def loads_toml(text: str, model: type[M], source: str = "<embedded>") -> M:
    """Validate TOML text (e.g. an embedded default scenario)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    return validate(model, data, source=source)
