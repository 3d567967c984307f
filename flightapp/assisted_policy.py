"""FreqNav with the colour baseline's search ("freqnav-assisted"): the `flightapp mission` default.

FreqNav was trained to find its target inside the area the direction prior points at, and it sees
a target only at short range. Given no area (an operator who types only "land on the red truck"), it
flies mission/search.py's pattern and finds the target in about 6 of 10 flights (README, "Session
19"). The colour baseline (flightapp/baseline_policy.py) searches better: its front-view colour
detection reaches ~200 m, and its nadir size check verifies each candidate it flies over. So:

- the operator gave a rough area: FreqNav alone, its prior on that area (the baseline is not run);
- no area (or only a bearing): the baseline searches, flying its own pattern and inspecting its own
  candidates, until it has *accepted* one (confirmed in the nadir view); from then on FreqNav flies,
  its prior on that candidate (a HANDOVER_RADIUS_M area), and approaches, descends and decides when
  to stop, as it does with an operator's area;
- FreqNav has flown HANDOVER_PATIENCE answers since then without stopping (on held-out categories
  and colours it often does not take the confirmed object for the target): the baseline lands on it.

Each answer's `info["flying"]` says which flew it: "search", "freqnav" or "baseline" (the fallback).
"""

from __future__ import annotations

from dataclasses import replace

from flightapp.baseline_policy import ColourBaselinePolicy
from flightapp.policy import Observation, Policy, PolicyResult
from mission.spec import RoughTarget, direction_prior

# A small area: the candidate is confirmed, so FreqNav should land on it, not look around it for
# another (with 40 m, the training prior's radius, it wandered off: 37 of 48 no-area flights landed
# on seen 0..47 against 41 of 48 with 10 m; README "Session 20").
HANDOVER_RADIUS_M = 10.0
HANDOVER_PATIENCE = 40  # FreqNav answers after the handover (the red-truck mission stops after ~30)


class SearchAssistedPolicy:
    """FreqNav for the approach and landing, the colour baseline for a search without an area."""

    name = "freqnav-assisted"
    needs_prior = False  # the runner passes the operator's own prior; there is no search pattern to follow

    def __init__(self, freqnav: Policy, search: ColourBaselinePolicy | None = None) -> None:
        self.freqnav = freqnav
        self.search = search or ColourBaselinePolicy()
        self._handed_over = 0  # answers FreqNav has flown since the baseline confirmed the target

    def reset(self, instruction: str) -> None:
        self.freqnav.reset(instruction)
        self.search.reset(instruction)
        self._handed_over = 0

    def predict(self, obs: Observation) -> PolicyResult:
        if obs.prior is not None and obs.prior.distance_m is not None:
            return self._freqnav(obs)
        found = self.search.predict(obs)
        goal = found.info.get("goal_ne")
        if goal is not None and found.info.get("goal_status") == "accepted":
            if self._handed_over >= HANDOVER_PATIENCE:
                return replace(found, info={**found.info, "flying": "baseline"})
            self._handed_over += 1
            area = RoughTarget(north_m=float(goal[0]), east_m=float(goal[1]), radius_m=HANDOVER_RADIUS_M)
            prior = direction_prior(float(obs.position_ned[0]), float(obs.position_ned[1]), obs.yaw_rad, area)
            return self._freqnav(replace(obs, prior=prior))
        # The baseline never stops before it has accepted a candidate; said here, not relied on.
        return replace(found, stop_prob=0.0, info={**found.info, "flying": "search"})

    def _freqnav(self, obs: Observation) -> PolicyResult:
        result = self.freqnav.predict(obs)
        return replace(result, info={**result.info, "flying": "freqnav"})
