"""Service configuration: defaults < file < environment < command line, then validated.

- file: ``--config PATH`` (TOML, YAML or JSON);
- environment: ``BRIS__RIG=rig2``, ``BRIS__ZENOH__CONNECT='["tcp/10.0.0.2:7447"]'``
  (``__`` separates nesting levels);
- command line: ``--set rig=rig2 --set zenoh.mode=client``.

A value from the environment or command line is read as JSON when it parses, else as a
string. Validation errors name the field and where its value came from.
"""

from __future__ import annotations

import json
import os
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from bris.shared.bus.zenoh_transport import ZenohSettings

ENV_PREFIX = "BRIS__"

C = TypeVar("C", bound="ServiceConfig")


class ServiceConfig(BaseModel):
    """What every service is configured with; services subclass it with their own fields."""

    # A value from env or --set that parses as a JSON number is still text for a text field:
    # BRIS__RIG=7 names the rig "7".
    model_config = ConfigDict(frozen=True, extra="forbid", coerce_numbers_to_str=True)

    rig: str = Field(default="rig1", pattern=r"^[a-z0-9_-]+$", description="key prefix")
    instance: str | None = Field(
        default=None,
        pattern=r"^[a-z0-9_-]+$",
        description="this process' name on the bus (liveliness, health) when one service "
        "runs twice, e.g. camera-fob and camera-mouthpiece; default: the service's name",
    )
    zenoh: ZenohSettings = ZenohSettings()
    health_period_s: float = Field(default=1.0, gt=0.0, le=60.0)
    log_level: str = Field(default="INFO", pattern=r"^(DEBUG|INFO|WARNING|ERROR)$")
    realtime_priority: int = Field(
        default=0,
        ge=0,
        le=98,
        description="SCHED_FIFO priority of the whole process (0: the normal scheduler); "
        "for the control chain on a busy host; needs CAP_SYS_NICE (else a warning)",
    )


class ConfigError(ValueError):
    """Bad configuration; the message says which field and what to do."""


def read_config_file(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    text = path.read_text(encoding="utf-8")
    try:
        if path.suffix == ".toml":
            data: Any = tomllib.loads(text)
        elif path.suffix in {".yaml", ".yml"}:
            data = yaml.safe_load(text) or {}
        elif path.suffix == ".json":
            data = json.loads(text)
        else:
            raise ConfigError(f"config file {path}: use .toml, .yaml or .json")
    except (tomllib.TOMLDecodeError, yaml.YAMLError, json.JSONDecodeError) as exc:
        raise ConfigError(f"config file {path} does not parse: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping at the top")
    return data


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _set_path(target: dict[str, Any], path: list[str], value: Any) -> None:
    for part in path[:-1]:
        child = target.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{'.'.join(path)}: {part} is not a section")
        target = child
    target[path[-1]] = value


def env_overrides(environ: Mapping[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, value in environ.items():
        if name.startswith(ENV_PREFIX):
            path = [p.lower() for p in name[len(ENV_PREFIX) :].split("__") if p]
            if path:
                _set_path(out, path, _parse_value(value))
    return out


def cli_overrides(assignments: Iterable[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in assignments:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ConfigError(f"--set {item!r}: write --set FIELD=VALUE, e.g. --set rig=rig2")
        _set_path(out, name.strip().split("."), _parse_value(value))
    return out


def merge(base: dict[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), dict):
            merged[key] = merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def load_config(
    model: type[C],
    *,
    file: Path | None = None,
    environ: Mapping[str, str] | None = None,
    assignments: Iterable[str] = (),
) -> C:
    data: dict[str, Any] = {}
    if file is not None:
        data = merge(data, read_config_file(file))
    data = merge(data, env_overrides(os.environ if environ is None else environ))
    data = merge(data, cli_overrides(assignments))
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        lines = []
        for error in exc.errors():
            where = ".".join(str(p) for p in error["loc"]) or "(top level)"
            lines.append(f"  {where}: {error['msg']} (got {error.get('input')!r})")
        sources = "defaults" + (f", {file}" if file else "") + f", {ENV_PREFIX}* env, --set"
        raise ConfigError(
            f"invalid {model.__name__} (from {sources}):\n" + "\n".join(lines)
        ) from None
