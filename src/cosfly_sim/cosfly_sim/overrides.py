"""``FIELD=VALUE`` strings (command lines, run configs) applied to a frozen config
dataclass: one parser for the pursuit prior's and the correction teacher's fields."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from typing import TypeVar

C = TypeVar("C")


def apply_overrides(config: C, items: Iterable[str]) -> C:
    """A copy of ``config`` with the items applied; ValueError names a field that does not
    exist, a value that does not parse, or a field that is not a number, a flag or a tuple
    of numbers (written comma-separated: ``step_weights=1,0.8,0.6``)."""
    name = type(config).__name__
    fields = {f.name for f in dataclasses.fields(config)}
    changes = {}
    for item in items:
        key, sep, value = item.strip().partition("=")
        if key not in fields or not sep:
            raise ValueError(f"{item!r}: expected FIELD=VALUE with a {name} field")
        kind = type(getattr(config, key))
        if kind is bool:
            if value.lower() not in ("1", "true", "yes", "0", "false", "no"):
                raise ValueError(f"{item!r}: {key} takes true or false")
            changes[key] = value.lower() in ("1", "true", "yes")
        elif kind is tuple:
            try:
                changes[key] = tuple(float(v) for v in value.split(","))
            except ValueError:
                raise ValueError(f"{item!r}: {key} takes comma-separated numbers") from None
        elif kind in (int, float, str):
            try:
                changes[key] = kind(value)
            except ValueError:
                raise ValueError(f"{item!r}: {key} takes a {kind.__name__}") from None
        else:
            raise ValueError(f"{item!r}: {key} ({kind.__name__}) cannot be set from a string")
    return dataclasses.replace(config, **changes)
