"""Each tuning constant says what it does: every field of the policies' and the runner's config
dataclasses has a `#:` line in its class and a row in docs/policies.md."""

from __future__ import annotations

import ast
import dataclasses
import importlib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CONFIGS = [
    ("flightapp/policies/baseline/config.py", "flightapp.policies.baseline.config", "BaselineConfig"),
    ("flightapp/policies/assisted/config.py", "flightapp.policies.assisted.config", "AssistedConfig"),
    ("flightapp/policies/landing/config.py", "flightapp.policies.landing.config", "LandingCheckConfig"),
    ("mission/leads.py", "mission.leads", "LeadsConfig"),
    ("flightapp/flight/runner.py", "flightapp.flight.runner", "FlightConfig"),
]


@pytest.mark.parametrize("path, module, name", CONFIGS)
def test_every_field_is_documented_in_its_class_and_in_the_docs(path: str, module: str, name: str) -> None:
    cls = getattr(importlib.import_module(module), name)
    assert dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen  # type: ignore[attr-defined]
    lines = (REPO / path).read_text().splitlines()
    node = next(n for n in ast.walk(ast.parse("\n".join(lines)))
                if isinstance(n, ast.ClassDef) and n.name == name)
    documented = {st.target.id for st in node.body
                  if isinstance(st, ast.AnnAssign) and isinstance(st.target, ast.Name)
                  and lines[st.lineno - 2].strip().startswith("#:")}
    docs = (REPO / "docs" / "policies.md").read_text()
    for field in dataclasses.fields(cls):
        assert field.name in documented, f"{name}.{field.name} has no #: line"
        assert f"| `{field.name}` |" in docs, f"{name}.{field.name} is not in docs/policies.md"
