"""The navigation config file: any of the navigator's models and choices (NavOptions) by name.

    # car.nav.yaml
    gps_uere_m: 3.0              # a noisier receiver's slow error, per unit DOP
    gps_tau_s: 600
    gyro_bias_instability_dps: 0.02
    nonholonomic: false

`labkit navigate SESSION --nav-config car.nav.yaml` reads it; command-line flags win over it.
Every key is validated (a number where a number belongs, names the navigator knows); a mistake
is one line, `file:line: key: what is wrong`. The defaults and where they come from are in
docs/navigation.md ("Models and their defaults").
"""
from __future__ import annotations

import dataclasses
from typing import Optional

from pydantic import BaseModel, ConfigDict, create_model, field_validator

from labkit.core.errors import ConfigError
from labkit.core.yamlsrc import load_mapping, validate
from labkit.nav.loose import NavOptions

# set on the command line or by the session, not in a config file
_NOT_IN_FILE = ("calibration",)
_TYPES = {"float": float, "bool": bool, "int": int, "tuple | None": Optional[tuple[float, ...]],
          "tuple": tuple[float, ...], "list | None": Optional[list[tuple[float, float]]]}


class _Base(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=True, frozen=True)

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_numbers(cls, v, info):
        field = cls.model_fields[info.field_name]
        if field.annotation in (float, int) and isinstance(v, bool):
            raise ValueError(f"expected a number, got {v!r}")
        return v


def _model() -> type[BaseModel]:
    fields = {}
    for f in dataclasses.fields(NavOptions):
        if f.name in _NOT_IN_FILE:
            continue
        tp = _TYPES[f.type] if isinstance(f.type, str) else f.type
        default = f.default if f.default is not dataclasses.MISSING else None
        fields[f.name] = (tp, default)
    return create_model("NavConfig", __base__=_Base, **fields)


NavConfig = _model()
OPTION_NAMES = tuple(NavConfig.model_fields)


def load_nav_config(path) -> dict:
    """The keys a config file sets (only those), validated; ConfigError on a mistake."""
    loaded = load_mapping(str(path), "navigation config")
    cfg = validate(NavConfig, loaded)
    return {k: getattr(cfg, k) for k in loaded.data}


def parse_setting(text: str) -> tuple[str, object]:
    """'name=value' from the command line (--set) -> (name, typed value)."""
    name, sep, value = str(text).partition("=")
    name = name.strip().replace("-", "_")
    if not sep or name not in OPTION_NAMES:
        raise ConfigError("--set", None, name or text, "expected NAME=VALUE with NAME one of the "
                          "navigation options (docs/navigation.md)")
    from labkit.core.yamlsrc import load_yaml_text

    loaded = load_yaml_text(f"{name}: {value.strip() or 'null'}\n", "--set")
    try:
        cfg = validate(NavConfig, loaded)
    except ConfigError as e:
        raise ConfigError("--set", None, name, str(e).split(": ", 2)[-1]) from None
    return name, getattr(cfg, name)


def nav_options(file_settings: dict | None = None, **overrides) -> NavOptions:
    """NavOptions from the defaults, then a config file's settings, then the flags given (None:
    not given). Tuples from YAML lists; the result validated."""
    values = dict(file_settings or {})
    values.update({k: v for k, v in overrides.items() if v is not None})
    for k, v in list(values.items()):
        if isinstance(v, list) and k != "segments_s":
            values[k] = tuple(v)
    opts = NavOptions(**values)
    opts.validate()
    return opts


__all__ = ["NavConfig", "OPTION_NAMES", "load_nav_config", "nav_options", "parse_setting"]
