"""Named presets of every stage's pydantic settings (STYLE.md: presets, not flag soup).

Each settings model keeps its own table of presets; `preset_values` is the one lookup
they share, so an unknown name is the same clear `InputError` everywhere.
"""

from __future__ import annotations

from typing import Any, Mapping

from .errors import InputError


def preset_values(table: Mapping[str, Mapping[str, Any]], name: str, what: str) -> dict[str, Any]:
    """A copy of preset `name` from `table`; `what` names the stage in the error message."""
    try:
        return dict(table[name])
    except KeyError:
        raise InputError(f"unknown {what} preset {name!r}; choose one of {sorted(table)}") from None
