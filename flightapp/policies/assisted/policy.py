"""FreqNav with the colour baseline beside it ("freqnav-assisted"): the `flightapp mission` default.

FreqNav was trained to find its target inside the area the direction prior points at, and it sees a
target only at short range. Given no area (an operator who types only "land on the red truck"), it
flies mission/search.py's pattern and finds the target in about 6 of 10 flights (`flightapp eval
--policy freqnav --prior scenario`). The colour baseline (flightapp/policies/baseline/policy.py)
searches better: its front-view colour detection reaches ~200 m, and its nadir size check verifies each
candidate it flies over. So the baseline runs on every observation, and who flies is decided per
answer:

- the operator gave a rough area: FreqNav, its prior on that area;
- no area (or only a bearing): the baseline searches, flying its own pattern and inspecting its own
  candidates, until it has *accepted* one (confirmed in the nadir view);
- once the baseline has accepted a candidate, FreqNav flies with its prior on it (a handover_radius_m
  area, in place of the operator's: the confirmed object is nearer the truth), and approaches,
  descends and decides when to stop; but where the vehicle is already within the baseline's
  descent_radius_m of the confirmed object and above the handover height (descent_handover_margin_m
  over the baseline's final_alt_m; the baseline usually confirms from overhead
  at the search height), the baseline's own descent brings it down first ("descent", its stop
  withheld), and FreqNav decides from there;
- when FreqNav has asked stuck_stops times to stop while the baseline had confirmed nothing (the
  landing check refuses those stops; in a traced flight they were 17-26 m off the target, outside the
  baseline's nadir view), the baseline searches again until it has accepted a candidate, and FreqNav
  then flies to that one;
- the fallback: once FreqNav has asked stuck_stops times to stop away from the object the baseline
  has confirmed (farther than the landing check's confirm_radius_m), or has flown handover_patience
  answers since the baseline first confirmed a target
  (on held-out categories and colours it often does not take the object for the target), the
  baseline flies the rest of the mission, its own stop included.

Each answer's `info["flying"]` says which flew it: "search", "descent", "freqnav" or "baseline" (the
fallback). The names in lower case are AssistedConfig fields (flightapp/policies/assisted/config.py) unless
said otherwise.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import replace

from flightapp.policies.assisted.config import AssistedConfig
from flightapp.policies.baseline.policy import ColourBaselinePolicy, accepted_goal
from flightapp.policies.landing.checks import is_confirmed_at
from flightapp.policies.landing.config import LandingCheckConfig
from flightapp.policies.protocol import Observation, Policy, PolicyResult
from mission.spec import RoughTarget, Thresholds, direction_prior


class SearchAssistedPolicy:
    """FreqNav for the approach and landing, the colour baseline for the search and as the fallback."""

    name = "freqnav-assisted"
    needs_prior = False  # the runner passes the operator's own prior; there is no search pattern to follow

    def __init__(self, freqnav: Policy, search: ColourBaselinePolicy | None = None,
                 stop_threshold: float = Thresholds.stop_threshold, config: AssistedConfig | None = None,
                 landing: LandingCheckConfig | None = None) -> None:
        self.freqnav = freqnav
        self.search = search or ColourBaselinePolicy()
        self.config = AssistedConfig() if config is None else config
        # whose confirm_radius_m tells a FreqNav stop on the confirmed object from one elsewhere
        self.landing = LandingCheckConfig() if landing is None else landing
        self.stop_threshold = stop_threshold  # what counts as FreqNav asking to stop (the mission's default)
        self._since_confirmed = 0  # answers FreqNav has flown since the baseline first confirmed a target
        self._stops_unseen = 0  # FreqNav's stop requests while the baseline had confirmed nothing
        self._stops_elsewhere = 0  # ... away from the object the baseline had confirmed
        self.flown: Counter[str] = Counter()  # answers this episode, by who flew them (for evaluation)

    @property
    def descent_handover_alt_m(self) -> float:
        """Above this altitude (m) over a confirmed object the baseline's own descent flies."""
        return self.search.config.final_alt_m + self.config.descent_handover_margin_m

    def configs(self) -> dict[str, object]:
        """This policy's tuning and its parts', by mission TOML component name (for the flight log)."""
        parts = {**getattr(self.freqnav, "configs", dict)(), **getattr(self.search, "configs", dict)()}
        return {**parts, "assisted": self.config, "landing": self.landing}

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
        cfg = self.config
        found = self.search.predict(obs)
        confirmed = accepted_goal(found.info)
        # Both only grow while FreqNav flies: once the baseline has taken over, it keeps it.
        if self._since_confirmed >= cfg.handover_patience or self._stops_elsewhere >= cfg.stuck_stops:
            return replace(found, info={**found.info, "flying": "baseline"})
        if confirmed is not None:
            if self._stops_unseen >= cfg.stuck_stops:
                self._stops_unseen = 0  # the search FreqNav's refused stops started has found something
            north, east = float(obs.position_ned[0]), float(obs.position_ned[1])
            off_m = math.hypot(confirmed[0] - north, confirmed[1] - east)
            descending = obs.altitude_m > self.descent_handover_alt_m
            if off_m <= self.search.config.descent_radius_m and descending:
                return replace(found, stop_prob=0.0, info={**found.info, "flying": "descent"})
            area = RoughTarget(north_m=confirmed[0], east_m=confirmed[1], radius_m=cfg.handover_radius_m)
            prior = direction_prior(north, east, obs.yaw_rad, area)
            return self._freqnav(replace(obs, prior=prior), confirmed)
        given_area = obs.prior is not None and obs.prior.distance_m is not None
        if given_area and self._stops_unseen < cfg.stuck_stops:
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
            elif not is_confirmed_at(confirmed, float(obs.position_ned[0]), float(obs.position_ned[1]),
                                     self.landing.confirm_radius_m):
                self._stops_elsewhere += 1
        return replace(result, info={**result.info, "flying": "freqnav"})
