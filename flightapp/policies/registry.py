"""Policies by name, for the CLI and evaluation."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flightapp.common.errors import UserError
from flightapp.common.paths import CHECKPOINT_DIR
from flightapp.policies.overrides import ConfigTables, check_components, configured
from flightapp.policies.protocol import Observation, Policy, PolicyResult
from mission.action import DEFAULT_ACTION_SPEC, Waypoint


class RandomPolicy:
    """Uniformly random waypoints in the command range, never stops: the floor of the table."""

    name = "random"

    def __init__(self, seed: int = 0) -> None:
        self._rng = np.random.default_rng(seed)

    def reset(self, instruction: str) -> None:
        pass

    def predict(self, obs: Observation) -> PolicyResult:
        s = DEFAULT_ACTION_SPEC
        r = self._rng.uniform
        return PolicyResult(Waypoint(r(s.dx_min, s.dx_max), r(s.dz_min, s.dz_max), r(-s.dyaw_max, s.dyaw_max)),
                            float(r(0, 0.2)), False)


class FixedPolicy:
    """Always straight ahead at cruise speed: what flying blind along the heading achieves."""

    name = "fixed"

    def reset(self, instruction: str) -> None:
        pass

    def predict(self, obs: Observation) -> PolicyResult:
        return PolicyResult(Waypoint(4.0, 0.0, 0.0), 0.0, False)


SHIPPED_CHECKPOINTS = {"freqnav": CHECKPOINT_DIR / "freqnav-tiny", "freqnav-unrouted": CHECKPOINT_DIR / "freqnav-tiny-unrouted"}


def policy_names() -> tuple[str, ...]:
    """The policies a vehicle can fly (the simulator's ground-truth oracle is not one: flightapp.sitl)."""
    return ("freqnav-assisted", "freqnav", "freqnav-unrouted", "baseline", "random", "fixed")


def make_policy(name: str, checkpoint: str | Path | None = None,
                config_overrides: ConfigTables | None = None) -> Policy:
    """Build a policy by name; its code is imported only when it is built.

    freqnav / freqnav-unrouted / freqnav-assisted load the checkpoint shipped in the package unless
    `checkpoint` is given (freqnav-assisted: FreqNav with the baseline's search, flightapp/policies/assisted/).
    `config_overrides`: the mission's ``[config.<component>]`` tables (flightapp/policies/overrides.py),
    applied to the tuning of the parts the policy has."""
    check_components(config_overrides)
    if name == "freqnav-assisted":
        # deferred (each factory): a policy's code loads only when it is built; FreqNav's needs torch
        from flightapp.policies.assisted.config import AssistedConfig
        from flightapp.policies.assisted.policy import SearchAssistedPolicy
        from flightapp.policies.baseline.config import BaselineConfig
        from flightapp.policies.baseline.policy import ColourBaselinePolicy
        from flightapp.policies.landing.config import LandingCheckConfig

        return SearchAssistedPolicy(
            make_policy("freqnav", checkpoint, config_overrides),
            ColourBaselinePolicy(config=configured(BaselineConfig(), config_overrides, "baseline")),
            config=configured(AssistedConfig(), config_overrides, "assisted"),
            landing=configured(LandingCheckConfig(), config_overrides, "landing"))
    if name in SHIPPED_CHECKPOINTS:
        # deferred: torch
        from flightapp.freqnav.checkpoint import CheckpointError
        from flightapp.freqnav.policy import load_policy
        from mission.leads import LeadsConfig

        path = Path(checkpoint) if checkpoint is not None else SHIPPED_CHECKPOINTS[name]
        leads = configured(LeadsConfig(), config_overrides, "leads")
        try:
            return load_policy(path, name=name, leads=leads)
        except CheckpointError as e:
            raise UserError(str(e)) from None
    if name == "baseline":
        # deferred: loaded only when built
        from flightapp.policies.baseline.config import BaselineConfig
        from flightapp.policies.baseline.policy import ColourBaselinePolicy

        return ColourBaselinePolicy(config=configured(BaselineConfig(), config_overrides, "baseline"))
    if name == "random":
        return RandomPolicy()
    if name == "fixed":
        return FixedPolicy()
    raise UserError(f"unknown policy {name!r} (choose from {', '.join(policy_names())})")
