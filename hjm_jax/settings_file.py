"""Settings from a TOML file (`hjm track --config FILE.toml`, `hjm.load_settings`), and back.

Any field of `Settings` by name, at the file's top level:

    preset = "paper"            # optional: start from Settings.paper() instead of Settings()
    layers = 3
    sigma = [40.0, 40.0, 40.0]
    terms = ["upper_arm", "forearm", "hand_disc"]   # names from hjm.settings.TERMS, or tables
    [recovery]
    after = 5

Unknown keys and values of the wrong type are refused by name (`InputError`), before any
value reaches the filter; values in the wrong range are refused by `Settings.validate`.
No JAX: the command line reads it before JAX is imported.
"""

from __future__ import annotations

import os
from typing import Any

from hjm_jax.data.files import read_toml
from hjm_jax.errors import InputError
from hjm_jax.settings import TERMS, Recovery, Settings, Term

PRESETS = {"default": Settings, "paper": Settings.paper}
_TERM_FIELDS = Term._fields


def load_settings(path: str | os.PathLike) -> Settings:
    """Read a settings TOML file; InputError naming the file and the key for bad content."""
    return settings_from_dict(read_toml(path), str(path))


def settings_from_dict(data: dict, where: str = "settings") -> Settings:
    """Settings from a mapping of field names to values, type-checked by name, validated."""
    data = dict(data)
    preset = data.pop("preset", "default")
    if preset not in PRESETS:
        raise InputError(f"{where}: preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    base = PRESETS[preset]()
    changes = {}
    for key, value in data.items():
        if key not in Settings._fields:
            raise InputError(f"{where}: unknown setting {key!r} (see hjm.Settings)")
        changes[key] = _coerce(key, value, getattr(base, key), where)
    try:
        return base._replace(**changes).validate()
    except InputError as e:
        raise InputError(f"{where}: {e}") from None


def _coerce(key: str, value: Any, default: Any, where: str) -> Any:
    def bad(want: str) -> InputError:
        return InputError(f"{where}: {key} must be {want}, got {value!r}")

    if key == "terms":
        if not isinstance(value, list) or not value:
            raise bad("a list of term names or tables")
        return tuple(_term(v, where) for v in value)
    if key == "recovery":
        if not isinstance(value, dict):
            raise bad("a table of " + ", ".join(Recovery._fields))
        unknown = set(value) - set(Recovery._fields)
        if unknown:
            raise InputError(f"{where}: unknown setting recovery.{sorted(unknown)[0]}")
        fields = {
            k: _coerce(f"recovery.{k}", v, getattr(default, k), where) for k, v in value.items()
        }
        return default._replace(**fields)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("a whole number")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad("a number")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise bad("a string")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, list) or len(value) != len(default):
            raise bad(f"a list of {len(default)} numbers")
        return tuple(_coerce(key, v, d, where) for v, d in zip(value, default, strict=True))
    raise bad(type(default).__name__)  # pragma: no cover - every field's type is handled


def _term(value: Any, where: str) -> Term:
    if isinstance(value, str):
        if value not in TERMS:
            raise InputError(
                f"{where}: terms: unknown term {value!r} (built-in: {', '.join(TERMS)})"
            )
        return TERMS[value]
    if not isinstance(value, dict):
        raise InputError(f"{where}: terms: each is a term name or a table, got {value!r}")
    unknown = set(value) - set(_TERM_FIELDS)
    if unknown:
        raise InputError(f"{where}: terms: unknown term field {sorted(unknown)[0]!r}")
    missing = [f for f in ("name", "region", "joints", "factors") if f not in value]
    if missing:
        raise InputError(f"{where}: terms: a term table needs {missing[0]!r}")
    for f in ("joints", "factors"):
        if not isinstance(value[f], list) or not all(
            isinstance(j, int) and not isinstance(j, bool) for j in value[f]
        ):
            raise InputError(f"{where}: terms: {f} must be a list of joint numbers 0, 1, 2")
    for f in ("name", "region", "kind", "reference"):
        if f in value and not isinstance(value[f], str):
            raise InputError(f"{where}: terms: {f} must be a string")
    if "weight" in value and (
        isinstance(value["weight"], bool) or not isinstance(value["weight"], (int, float))
    ):
        raise InputError(f"{where}: terms: weight must be a number")
    return Term(**{**value, "joints": tuple(value["joints"]), "factors": tuple(value["factors"])})


def settings_to_toml(settings: Settings) -> str:
    """TOML text of every field: what `--dry-run` prints, loadable again by `load_settings`."""
    lines, tables = [], []
    for key, value in settings._asdict().items():
        if key == "recovery":
            tables.append("[recovery]")
            tables += [f"{k} = {_toml_value(v)}" for k, v in value._asdict().items()]
        elif key == "terms":
            for t in value:
                tables.append("[[terms]]")
                tables += [f"{k} = {_toml_value(v)}" for k, v in t._asdict().items()]
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    return "\n".join(lines + [""] + tables) + "\n"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")  # pragma: no cover
