"""FreqNav with the colour baseline beside it ("freqnav-assisted"): the `flightapp mission` default.

FreqNav was trained to find its target inside the area the direction prior points at, and it sees a
target only at short range. Given no area (an operator who types only "land on the red truck"), it
flies mission/search.py's pattern and finds the target in about 6 of 10 flights
(docs/experiments.md, "Session 19"). The colour baseline (flightapp/policies/baseline/policy.py) searches
better: its front-view colour detection reaches ~200 m, and its nadir size check verifies each
candidate it flies over. So the baseline runs on every observation, and who flies is decided per
answer:

- the operator gave a rough area: FreqNav, its prior on that area;
- no area (or only a bearing): the baseline searches, flying its own pattern and inspecting its own
  candidates, until it has *accepted* one (confirmed in the nadir view);
- once the baseline has accepted a candidate, FreqNav flies with its prior on it (a HANDOVER_RADIUS_M
  area, in place of the operator's: the confirmed object is nearer the truth), and approaches,
  descends and decides when to stop; but where the vehicle is already within DESCENT_RADIUS_M of
  the confirmed object and above DESCENT_HANDOVER_ALT_M (the baseline usually confirms from overhead
  at the search height), the baseline's own descent brings it down first ("descent", its stop
  withheld), and FreqNav decides from there;
- when FreqNav has asked STUCK_STOPS times to stop while the baseline had confirmed nothing (the
  landing check refuses those stops; in a traced flight they were 17-26 m off the target, outside the
  baseline's nadir view), the baseline searches again until it has accepted a candidate, and FreqNav
  then flies to that one;
- the fallback: once FreqNav has asked STUCK_STOPS times to stop away from the object the baseline
  has confirmed, or has flown HANDOVER_PATIENCE answers since the baseline first confirmed a target
  (on held-out categories and colours it often does not take the object for the target), the
  baseline flies the rest of the mission, its own stop included.

Each answer's `info["flying"]` says which flew it: "search", "descent", "freqnav" or "baseline" (the
fallback).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import replace

from flightapp.policies.baseline.policy import (
    DESCENT_RADIUS_M,
    FINAL_ALT_M,
    ColourBaselinePolicy,
    accepted_goal,
)
from flightapp.policies.landing.checks import is_confirmed_at
from flightapp.policies.protocol import Observation, Policy, PolicyResult
from mission.spec import RoughTarget, Thresholds, direction_prior

# A small area: the candidate is confirmed, so FreqNav should land on it, not look around it for
# another (with 40 m, the training prior's radius, it wandered off: before the fallback below, 37 of 48
# no-area flights landed on seen 0..47 against 41 of 48 with 10 m; docs/experiments.md, "Session 20").
HANDOVER_RADIUS_M = 10.0
HANDOVER_PATIENCE = 40  # FreqNav answers after a confirmation (the red-truck mission stops after ~30)
# Handed the flight 25 m over a confirmed object, FreqNav flew off and came back (a traced
# unseen-object flight: 38 m out, 20 answers to its stop), a state its demonstrations, always
# descending on the approach, hardly show; from a few metres over the baseline's final height it
# mostly stops within 1-3 answers (docs/experiments.md, "Session 22").
DESCENT_HANDOVER_ALT_M = FINAL_ALT_M + 2.0
STUCK_STOPS = 5  # FreqNav stops on what the baseline has not confirmed before it searches or takes over


class SearchAssistedPolicy:
    """FreqNav for the approach and landing, the colour baseline for the search and as the fallback."""

    name = "freqnav-assisted"
    needs_prior = False  # the runner passes the operator's own prior; there is no search pattern to follow

    def __init__(self, freqnav: Policy, search: ColourBaselinePolicy | None = None,
                 stop_threshold: float = Thresholds.stop_threshold) -> None:
        self.freqnav = freqnav
        self.search = search or ColourBaselinePolicy()
        self.stop_threshold = stop_threshold  # what counts as FreqNav asking to stop (the mission's default)
        self._since_confirmed = 0  # answers FreqNav has flown since the baseline first confirmed a target
        self._stops_unseen = 0  # FreqNav's stop requests while the baseline had confirmed nothing
        self._stops_elsewhere = 0  # ... away from the object the baseline had confirmed
        self.flown: Counter[str] = Counter()  # answers this episode, by who flew them (for evaluation)

    def reset(self, instruction: str) -> None:
        self.freqnav.reset(instruction)
        self.search.reset(instruction)
        self._since_confirmed = self._stops_unseen = self._stops_elsewhere = 0
        self.flown = Counter()

    def predict(self, obs: Observation) -> PolicyResult:
        result = self._predict(obs)
        self.flown[result.info["flying"]] += 1
        return result

    def _predict(self, obs: Observation) -> PolicyResult:
        found = self.search.predict(obs)
        confirmed = accepted_goal(found.info)
        # Both only grow while FreqNav flies: once the baseline has taken over, it keeps it.
        if self._since_confirmed >= HANDOVER_PATIENCE or self._stops_elsewhere >= STUCK_STOPS:
            return replace(found, info={**found.info, "flying": "baseline"})
        if confirmed is not None:
            if self._stops_unseen >= STUCK_STOPS:
                self._stops_unseen = 0  # the search FreqNav's refused stops started has found something
            north, east = float(obs.position_ned[0]), float(obs.position_ned[1])
            off_m = math.hypot(confirmed[0] - north, confirmed[1] - east)
            if off_m <= DESCENT_RADIUS_M and obs.altitude_m > DESCENT_HANDOVER_ALT_M:
                return replace(found, stop_prob=0.0, info={**found.info, "flying": "descent"})
            area = RoughTarget(north_m=confirmed[0], east_m=confirmed[1], radius_m=HANDOVER_RADIUS_M)
            prior = direction_prior(north, east, obs.yaw_rad, area)
            return self._freqnav(replace(obs, prior=prior), confirmed)
        if obs.prior is not None and obs.prior.distance_m is not None and self._stops_unseen < STUCK_STOPS:
            return self._freqnav(obs, None)
        # The baseline searches; it never stops before it has accepted a candidate (said here, not relied on).
        return replace(found, stop_prob=0.0, info={**found.info, "flying": "search"})

    def _freqnav(self, obs: Observation, confirmed: tuple[float, float] | None) -> PolicyResult:
        result = self.freqnav.predict(obs)
        # From the first confirmation on every answer counts: the baseline's acceptance can lapse while
        # FreqNav flies low beside the object, and FreqNav then hovered there to the horizon.
        if confirmed is not None or self._since_confirmed:
            self._since_confirmed += 1
        if result.stop_prob > self.stop_threshold:
            if confirmed is None:
                self._stops_unseen += 1
            elif not is_confirmed_at(confirmed, float(obs.position_ned[0]), float(obs.position_ned[1])):
                self._stops_elsewhere += 1
        return replace(result, info={**result.info, "flying": "freqnav"})
