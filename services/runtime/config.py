"""Service configuration: one TOML file per service, validated with pydantic.

Unknown keys stop start-up with the key named; the resolved config (defaults filled in) can
be written next to a run's outputs with `write_resolved`.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError

__all__ = ["ConfigError", "StrictModel", "ZenohSettings", "ServiceConfig", "load_config", "parse_config",
           "write_resolved", "dump_toml"]

C = TypeVar("C", bound=BaseModel)


class ConfigError(ValueError):
    """A config file that cannot be read or does not validate; the message names the key."""


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class ZenohSettings(StrictModel):
    """How a service joins the bus. `config_file` (JSON5, see deploy/zenoh/) wins over the
    inline fields, which give a loopback default with multicast scouting off."""

    config_file: str | None = None
    mode: Literal["client", "peer", "router"] = "client"
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    listen: list[str] = Field(default_factory=list)
    # A peer that stops answering is declared gone after lease_ms (keep-alives every
    # lease_ms / keep_alive); a killed process closes its socket and is noticed at once.
    lease_ms: int = Field(1000, ge=100, le=60_000)
    keep_alive: int = Field(4, ge=1, le=20)
    # Zenoh 1.x's shared-memory transport (on by default in Zenoh: every message over 3 KB goes
    # through a 16 MB pool per publishing process, mapped by the receivers on the host). Off here:
    # our decoders keep arrays on the received buffers, and pools grew by 16 MB segments mid-run
    # (the vision service's ~28 MB step in every soak; mapping +17 MB; a soak without it stayed
    # flat, BENCHMARKS session 12). Across the two onboard hosts it does nothing
    shared_memory: bool = False


class ServiceConfig(StrictModel):
    """Keys every service shares; each service's config class extends this."""

    vehicle_id: str = Field("uav1", pattern=r"^[A-Za-z0-9_-]{1,64}$")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    health_period_s: float = Field(1.0, gt=0, le=60)
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)


def _format_errors(err: ValidationError, source: str) -> str:
    lines = []
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"]) or "<root>"
        if e["type"] == "extra_forbidden":
            lines.append(f"unknown key '{key}'")
        else:
            lines.append(f"key '{key}': {e['msg']}")
    return f"{source}: " + "; ".join(lines)


def parse_config(data: dict[str, Any], cls: type[C], source: str = "<config>") -> C:
    try:
        return cls.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_format_errors(e, source)) from e


def load_config(path: str | Path | None, cls: type[C], overrides: dict[str, Any] | None = None) -> C:
    """Read and validate a TOML config; None gives the defaults. Raises ConfigError."""
    data: dict[str, Any] = {}
    source = "<defaults>"
    if path is not None:
        source = str(path)
        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError as e:
            raise ConfigError(f"{source}: no such config file") from e
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise ConfigError(f"{source}: not valid TOML: {e}") from e
    if overrides:
        data = _merge(data, overrides)
    return parse_config(data, cls, source)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_toml(data: dict[str, Any], _prefix: str = "") -> str:
    """Minimal TOML writer for nested tables of scalars and lists (None values are omitted)."""
    scalars = [f"{k} = {_toml_value(v)}" for k, v in data.items() if v is not None and not isinstance(v, dict)]
    out = "\n".join(scalars) + ("\n" if scalars else "")
    for k, v in data.items():
        if isinstance(v, dict):
            name = f"{_prefix}{k}"
            out += f"\n[{name}]\n" + dump_toml(v, name + ".")
    return out


def write_resolved(cfg: BaseModel, path: str | Path) -> Path:
    """Write the config with every default filled in, as TOML that loads back to the same."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dump_toml(cfg.model_dump(mode="json")))
    return path
