"""Settings from a TOML file (`hjm track --config FILE.toml`, `hjm.load_settings`), and back.

One table per component of `Settings`, each with that component's fields:

    preset = "paper"            # optional: start from Settings.paper() instead of Settings()
    [search]
    layers = 3
    [dynamics]
    step_variance = [40.0, 40.0, 40.0]
    [likelihood]
    terms = ["upper_arm", "forearm", "hand_disc"]   # names from hjm.settings.TERMS, or tables
    [recovery]
    after = 5

The flat names of earlier versions' files (`layers = 3`, `sigma = [...]`, `terms = [...]` at
the top level: `hjm.settings.FLAT`) still load; a field set both ways is refused.

Unknown keys and values of the wrong type are refused by name (`InputError`), before any
value reaches the filter; values in the wrong range are refused by `Settings.validate`.
No JAX: the command line reads it before JAX is imported.
"""

from __future__ import annotations

import os
from typing import Any

from hjm_jax.data.files import read_toml
from hjm_jax.errors import InputError
from hjm_jax.settings import COMPONENTS, FLAT, TERMS, Settings, Term

PRESETS = {"default": Settings, "paper": Settings.paper}
_TERM_FIELDS = Term._fields


def load_settings(path: str | os.PathLike) -> Settings:
    """Read a settings TOML file; InputError naming the file and the key for bad content."""
    return settings_from_dict(read_toml(path), str(path))


def settings_from_dict(data: dict, where: str = "settings") -> Settings:
    """Settings from a mapping of component tables (or flat field names) to values,
    type-checked by name, validated."""
    data = dict(data)
    preset = data.pop("preset", "default")
    if preset not in PRESETS:
        raise InputError(f"{where}: preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    base = PRESETS[preset]()
    changes: dict[str, dict[str, Any]] = {}

    def put(component: str, field: str, value: Any, name: str) -> None:
        fields = changes.setdefault(component, {})
        if field in fields:
            raise InputError(f"{where}: {component}.{field} is set twice ({name})")
        default = getattr(getattr(base, component), field)
        fields[field] = _coerce(name, value, default, where)

    block_size = base.block_size
    for key, value in data.items():
        if key in COMPONENTS and isinstance(value, dict):
            component = getattr(base, key)
            for field, v in value.items():
                if field not in component._fields:
                    raise InputError(f"{where}: unknown setting {key}.{field} (see hjm.Settings)")
                put(key, field, v, f"{key}.{field}")
        elif key in COMPONENTS and key not in FLAT:
            fields = ", ".join(getattr(base, key)._fields)
            raise InputError(f"{where}: {key} must be a table of {fields}")
        elif key == "block_size":
            block_size = _coerce(key, value, base.block_size, where)
        elif key in FLAT:
            put(*FLAT[key], value, key)
        else:
            raise InputError(f"{where}: unknown setting {key!r} (see hjm.Settings)")
    parts = {name: getattr(base, name)._replace(**fields) for name, fields in changes.items()}
    try:
        return base._replace(**parts, block_size=block_size).validate()
    except InputError as e:
        raise InputError(f"{where}: {e}") from None


def _coerce(key: str, value: Any, default: Any, where: str) -> Any:
    def bad(want: str) -> InputError:
        return InputError(f"{where}: {key} must be {want}, got {value!r}")

    if key.split(".")[-1] == "terms":
        if not isinstance(value, list) or not value:
            raise bad("a list of term names or tables")
        return tuple(_term(v, where) for v in value)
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
    if "max_views" in value and (
        isinstance(value["max_views"], bool) or not isinstance(value["max_views"], int)
    ):
        raise InputError(f"{where}: terms: max_views must be a whole number")
    return Term(**{**value, "joints": tuple(value["joints"]), "factors": tuple(value["factors"])})


def settings_to_toml(settings: Settings) -> str:
    """TOML text of every component's fields: what `--dry-run` prints, loadable again by
    `load_settings`."""
    lines = [f"block_size = {_toml_value(settings.block_size)}"]
    for name in COMPONENTS:
        lines += ["", f"[{name}]"]
        terms = []
        for key, value in getattr(settings, name)._asdict().items():
            if key == "terms":
                for t in value:
                    terms += ["", f"[[{name}.terms]]"]
                    terms += [f"{k} = {_toml_value(v)}" for k, v in t._asdict().items()]
            else:
                lines.append(f"{key} = {_toml_value(value)}")
        lines += terms
    return "\n".join(lines) + "\n"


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
