"""Named presets of every stage's pydantic settings (STYLE.md: presets, not flag soup).

Each settings model keeps its own table of presets; `preset_values` is the one lookup
they share, so an unknown name is the same clear `InputError` everywhere.
`apply_overrides` is the one way to change settings of a preset ({"section.key": value},
validated); `parse_assignments` reads the CLI's `--set section.key=value` options.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence, TypeVar, get_args

from pydantic import BaseModel, ValidationError

from .errors import InputError

M = TypeVar("M", bound=BaseModel)


def preset_values(table: Mapping[str, Mapping[str, Any]], name: str, what: str) -> dict[str, Any]:
    """A copy of preset `name` from `table`; `what` names the stage in the error message."""
    try:
        return dict(table[name])
    except KeyError:
        raise InputError(f"unknown {what} preset {name!r}; choose one of {sorted(table)}") from None


def _flatten(overrides: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def apply_overrides(config: M, overrides: Mapping[str, Any] | None) -> M:
    """A validated copy of a settings model with `overrides` applied: {"section.key": value}
    (dotted paths into nested models; nested mappings are accepted too). Values may be
    strings as typed on a command line ("1", "true"; "none" unsets a setting that may be
    None). An unknown key or a bad value is one InputError naming the key and the choices."""
    if not overrides:
        return config
    data = config.model_dump()
    for key, value in _flatten(overrides).items():
        node, model = data, type(config)
        parts = key.split(".")
        for i, part in enumerate(parts):
            fields = model.model_fields
            if part not in fields:
                where = ".".join(parts[:i]) or type(config).__name__
                raise InputError(f"unknown setting {key!r}: {where} has {', '.join(sorted(fields))}")
            if i == len(parts) - 1:
                optional = type(None) in get_args(fields[part].annotation)
                node[part] = None if optional and isinstance(value, str) and value.lower() == "none" else value
                break
            sub = fields[part].annotation
            if not (isinstance(sub, type) and issubclass(sub, BaseModel)):
                raise InputError(f"unknown setting {key!r}: {'.'.join(parts[:i + 1])} is a value, not a section")
            node, model = node[part], sub
    try:
        return type(config).model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"])
        raise InputError(f"invalid setting {loc}: {err['msg']}") from None


def parse_assignments(items: Sequence[str] | None, option: str = "--set") -> dict[str, str]:
    """`KEY=VALUE` strings (as given to `--set`) → {KEY: VALUE} for `apply_overrides`."""
    out: dict[str, str] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InputError(f"{option} {item!r}: expected SECTION.KEY=VALUE, e.g. {option} cues.pixel_cue=l1_dssim")
        out[key.strip()] = value.strip()
    return out
