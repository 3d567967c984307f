"""The mission TOML's ``[config.<component>]`` tables, applied to the tuning dataclasses.

mission/spec.py keeps the tables as they were written (mission/ cannot import the dataclasses); here
each is checked against its dataclass's fields and types and applied with ``dataclasses.replace``.
Every mistake is a one-line UserError naming the field.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import reprlib
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from flightapp.common.errors import UserError

ConfigTables = Mapping[str, Mapping[str, Any]]
T = TypeVar("T")

# The component names a mission file may configure, and the dataclass each one is.
COMPONENTS = {
    "baseline": "flightapp/policies/baseline/config.py BaselineConfig",
    "assisted": "flightapp/policies/assisted/config.py AssistedConfig",
    "landing": "flightapp/policies/landing/config.py LandingCheckConfig",
    "leads": "mission/leads.py LeadsConfig",
    "flight": "flightapp/flight/runner.py FlightConfig",
}


def check_components(tables: ConfigTables | None) -> None:
    """Raise UserError for a ``[config.<name>]`` table whose name is no component."""
    for name in tables or {}:
        if name not in COMPONENTS:
            raise UserError(f"[config.{name}]: unknown component (choose from {', '.join(COMPONENTS)})")


def configured(default: T, tables: ConfigTables | None, component: str) -> T:
    """`default` with the mission's ``[config.<component>]`` table applied (as it is without one)."""
    table = None if tables is None else tables.get(component)
    return default if not table else apply_overrides(default, table, component)


def apply_overrides(config: T, table: Mapping[str, Any], component: str) -> T:
    """A copy of the frozen dataclass `config` with the table's fields replaced, each checked: a known
    field, of its type (an integer is taken for a float, a bool never for a number), and finite."""
    if not isinstance(table, Mapping):
        raise UserError(f"[config.{component}] must be a table, got {type(table).__name__}")
    cls = type(config)
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    changes = {}
    for key, value in table.items():
        where = f"config.{component}.{key}"
        if key not in names:
            close = difflib.get_close_matches(str(key), names, n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise UserError(f"{where}: unknown field of {cls.__name__}{hint}")
        changes[key] = _checked(value, hints[key], where)
    return dataclasses.replace(config, **changes)  # type: ignore[type-var]


def _checked(value: Any, kind: Any, where: str) -> Any:
    got = f"got {type(value).__name__} {reprlib.repr(value)}"
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise UserError(f"{where} must be a number, {got}")
        if not math.isfinite(value):
            raise UserError(f"{where} must be finite, {got}")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise UserError(f"{where} must be an integer, {got}")
        return value
    if kind in (bool, str):
        if not isinstance(value, kind):
            raise UserError(f"{where} must be a {kind.__name__}, {got}")
        return value
    raise UserError(f"{where} cannot be set from a mission file")


def config_dicts(owner: object) -> dict[str, dict[str, Any]]:
    """The configs an object lists in its ``configs()`` (a policy, a landing check), by component name
    and as plain dicts for the flight log; none for an object without ``configs()``."""
    configs = getattr(owner, "configs", None)
    if configs is None:
        return {}
    return {name: dataclasses.asdict(cfg) for name, cfg in configs().items()}
