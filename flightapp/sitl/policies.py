"""Policies on the simulator: every flight policy, plus the ground-truth oracle, which reads the
scenario's true target and so exists only where there is a simulated world."""

from __future__ import annotations

from pathlib import Path

from flightapp.common.errors import UserError
from flightapp.policies.overrides import ConfigTables
from flightapp.policies.protocol import Policy
from flightapp.policies.registry import make_policy, policy_names
from flightapp.sitl.oracle import OraclePolicy
from sim.scenario import Scenario


def sim_policy_names() -> tuple[str, ...]:
    """The policy names a simulated flight accepts: the registry's and "oracle"."""
    return (*policy_names(), "oracle")


def make_sim_policy(name: str, scenario: Scenario | None, checkpoint: str | Path | None = None,
                    config_overrides: ConfigTables | None = None) -> Policy:
    """The registry's policy (its tuning overridden by the mission's ``[config.<component>]`` tables),
    or the oracle flying the scenario's expert path."""
    if name == "oracle":
        if scenario is None:
            raise UserError("the oracle policy needs a simulated scenario (it reads the ground truth)")
        return OraclePolicy(scenario)
    if name not in policy_names():
        raise UserError(f"unknown policy {name!r} (choose from {', '.join(sim_policy_names())})")
    return make_policy(name, checkpoint, config_overrides)
