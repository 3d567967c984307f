"""Landing checks: a policy's stop lands only on what a detector beside it has confirmed below.

FreqNav's remaining failures are landings on a same-colour object of another category (a red car
taken for the red truck): its features do not bind size to the category word. The colour baseline
(flightapp/policies/baseline/policy.py) measures each blob in the nadir view in metres and rejects the wrong
footprint. The colour check runs that perception on every observation the policy sees and keeps its
candidate map; when the policy asks to stop, the runner lands only if the check has confirmed the
named object within confirm_radius_m of the vehicle, and otherwise flies on (the policy is asked
again, and during a search the lead it was following is dropped once it has hovered there long
enough). The learned check decides the same question with a trained network (flightapp/policies/landing/verifier.py)
instead of hand-written rules. A check vetoes; the learned one can also say where it has confirmed the
target, and after refused stops the runner moves the prior's area there (flightapp/flight/runner.py). When
to stop stays the policy's.

It reads only the observation (images, instruction, own state), never the world.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, Protocol

import numpy as np

from flightapp.common.paths import CHECKPOINT_DIR
from flightapp.lexicon.target import target_words
from flightapp.policies.baseline.config import BaselineConfig
from flightapp.policies.baseline.policy import ColourBaselinePolicy, accepted_goal
from flightapp.policies.landing.config import LandingCheckConfig
from flightapp.policies.overrides import ConfigTables, check_components, configured
from flightapp.policies.protocol import Observation

if TYPE_CHECKING:  # the verifier needs torch; the colour check and the baseline do not
    from flightapp.policies.landing.verifier import Reading, Verdict

LANDING_CHECKS = ("colour", "learned", "none")
DEFAULT_VERIFIER = str(CHECKPOINT_DIR / "verifier")


class LandingCheck(Protocol):
    name: str
    # Whether the runner may move the policy's prior after refused stops: to confirmed_spot(), or while
    # there is none, to where the policy also sees the target away from the refused spots.
    redirects: bool
    config: LandingCheckConfig

    def reset(self, instruction: str) -> str | None:
        """Start a mission; a line for the flight log if the check will not judge this instruction."""
        ...

    def observe(self, obs: Observation) -> None:
        """Take one observation (every one the policy is shown, so the evidence builds up on the approach)."""
        ...

    def confirms(self, north_m: float, east_m: float) -> bool:
        """Whether the named object is confirmed at this ground point (local north/east, m)."""
        ...

    def confirmed_spot(self) -> tuple[float, float] | None:
        """A ground point (north, east) where a stop would be confirmed, for the runner to send the policy
        to after refused stops; None: nowhere yet, or the check leaves where to fly to the policy."""
        ...

    def explain(self, north_m: float, east_m: float) -> str:
        """What the check has seen at this ground point, in a few words for the flight log's refusal event."""
        ...


class ColourLandingCheck:
    """The colour baseline's detector and candidate map (not its flying) as a landing check."""

    name = "colour"
    # freqnav-assisted hands FreqNav the baseline's confirmed object itself (flightapp/policies/assisted/policy.py);
    # this check leaves where to fly to the policy, so its rows stay as they were measured
    redirects = False

    def __init__(self, config: LandingCheckConfig | None = None,
                 baseline: BaselineConfig | None = None) -> None:
        self.config = LandingCheckConfig() if config is None else config
        self._baseline = ColourBaselinePolicy(config=baseline)
        self._confirmed: tuple[float, float] | None = None

    def configs(self) -> dict[str, object]:
        """This check's tuning, by mission TOML component name (written to the flight log)."""
        return {"landing": self.config, **self._baseline.configs()}

    def reset(self, instruction: str) -> str | None:
        self._baseline.reset(instruction)
        self._confirmed = None
        return None

    def observe(self, obs: Observation) -> None:
        # The baseline would pull its choice of candidate toward the prior's area; during a search that
        # area is only the pattern's next point, so it is shown no prior (a compass word in the
        # instruction it reads itself).
        self._confirmed = accepted_goal(self._baseline.predict(replace(obs, prior=None)).info)

    def confirms(self, north_m: float, east_m: float) -> bool:
        return is_confirmed_at(self._confirmed, north_m, east_m, self.config.confirm_radius_m)

    def explain(self, north_m: float, east_m: float) -> str:
        if self._confirmed is None:
            return "no object of the named colour and size confirmed yet"
        d = math.hypot(self._confirmed[0] - north_m, self._confirmed[1] - east_m)
        return f"the confirmed one is {d:.0f} m away (within {self.config.confirm_radius_m:.0f} m lands)"

    def confirmed_spot(self) -> tuple[float, float] | None:
        return None  # not redirects


class LearnedLandingCheck:
    """The learned verifier (flightapp/policies/landing/verifier.py) on every down view from a nearly level vehicle: a stop
    lands where the views taken within view_radius_m of it, their reads averaged, show an object of the
    named colour and category. A word the verifier never learnt is judged by its attribute head (the read
    colour and size against the colour and size lexicons); an instruction naming a word it can judge
    neither way is not judged: every stop lands, as with no check."""

    name = "learned"
    redirects = True

    def __init__(self, path: str | None = None, config: LandingCheckConfig | None = None) -> None:
        # deferred (here and below): the verifier needs torch ([policy]); the colour check does not
        from flightapp.policies.landing.verifier import load_verifier

        self.config = LandingCheckConfig() if config is None else config
        self._model = load_verifier(path or DEFAULT_VERIFIER)
        self._threshold = self.config.verifier_threshold
        self._words: tuple[str, str] = ("", "")
        self._judged = True
        self._records: list[tuple[float, float, Reading]] = []  # (north, east) of each view, what it read

    def configs(self) -> dict[str, object]:
        """This check's tuning, by mission TOML component name (written to the flight log)."""
        return {"landing": self.config}

    def reset(self, instruction: str) -> str | None:
        from flightapp.policies.landing.verifier import judges_words  # deferred: torch

        colour, category = target_words(instruction)
        self._words = (colour or "", category or "")
        self._judged = judges_words(self._model.config, *self._words)
        self._records = []
        if self._judged:
            return None
        return (f"the learned landing check does not judge {' '.join(w for w in self._words if w)!r}: "
                "the verifier neither learnt a word of it nor can read it against a lexicon, "
                "so the policy's stops land unchecked")

    def observe(self, obs: Observation) -> None:
        from flightapp.policies.landing.verifier import read_views  # deferred: torch

        cfg = self.config
        lo, hi = cfg.min_altitude_m, cfg.max_altitude_m
        speed = math.hypot(float(obs.velocity_ned[0]), float(obs.velocity_ned[1]))
        if not (self._judged and lo <= obs.altitude_m <= hi and speed <= cfg.max_speed_m_s):
            return
        r = read_views(self._model, obs.down[None], np.array([obs.altitude_m]), *self._words)[0]
        self._records.append((float(obs.position_ned[0]), float(obs.position_ned[1]), r))

    def _mean_verdict(self, indices: Sequence[int]) -> Verdict:
        """The verdict of these views' reads averaged (flightapp/policies/landing/verifier.py mean_reading)."""
        from flightapp.policies.landing.verifier import judge, mean_reading  # deferred: torch

        return judge(self._model.config, mean_reading([self._records[j][2] for j in indices]), *self._words)

    def confirms(self, north_m: float, east_m: float) -> bool:
        if not self._judged:
            return True
        near = self._near(north_m, east_m)
        return bool(near) and self._mean_verdict(near).matches(self._threshold)

    def explain(self, north_m: float, east_m: float) -> str:
        near = self._near(north_m, east_m)
        cfg = self.config
        if not near:
            lo, hi = cfg.min_altitude_m, cfg.max_altitude_m
            return (f"no down view within {cfg.view_radius_m:.0f} m read from {lo:.0f}-{hi:.0f} m up "
                    f"at <= {cfg.max_speed_m_s:.0f} m/s")
        v = self._mean_verdict(near)
        words = [("an object", v.something), (self._words[1], v.category), (self._words[0], v.colour)]
        read = ", ".join(f"{w} {p:.2f}" for w, p in words if p is not None)
        return f"{len(near)} views within {cfg.view_radius_m:.0f} m read {read}; bar {self._threshold:.2f}"

    def _near(self, north_m: float, east_m: float) -> list[int]:
        """The records of the views taken within view_radius_m of this ground point."""
        radius = self.config.view_radius_m
        return [j for j, (n, e, _) in enumerate(self._records)
                if math.hypot(n - north_m, e - east_m) <= radius]

    def confirmed_spot(self) -> tuple[float, float] | None:
        """Of the views that match on their own, the ground point of the one whose neighbours (within
        spot_radius_m, spot_min_views at least) match most surely: their least probable judged word is
        highest there."""
        from flightapp.policies.landing.verifier import judge  # deferred: torch

        if not self._judged or not self._records:
            return None
        points = np.array([(n, e) for n, e, _ in self._records])
        best, best_p = None, 0.0
        for n, e, r in self._records:
            if not judge(self._model.config, r, *self._words).matches(self._threshold):
                continue
            near = np.flatnonzero(np.hypot(points[:, 0] - n, points[:, 1] - e) <= self.config.spot_radius_m)
            if len(near) < self.config.spot_min_views:
                continue
            mean = self._mean_verdict(near.tolist())
            p = min(q for q in (mean.something, mean.category, mean.colour) if q is not None)
            if mean.matches(self._threshold) and p > best_p:
                best, best_p = (n, e), p
        return best


def is_confirmed_at(confirmed: tuple[float, float] | None, north_m: float, east_m: float,
                    radius_m: float) -> bool:
    """Whether a confirmed object (north, east; None: none yet) lies within radius_m (a
    LandingCheckConfig's confirm_radius_m) of this point."""
    if confirmed is None:
        return False
    return math.hypot(confirmed[0] - north_m, confirmed[1] - east_m) <= radius_m


def make_landing_check(name: str, config_overrides: ConfigTables | None = None) -> LandingCheck | None:
    """A landing check by name ("none": the policy's stop lands as it is), its tuning overridden by the
    mission's ``[config.landing]`` (and the colour check's baseline by ``[config.baseline]``)."""
    check_components(config_overrides)
    config = configured(LandingCheckConfig(), config_overrides, "landing")
    if name == "colour":
        return ColourLandingCheck(config, configured(BaselineConfig(), config_overrides, "baseline"))
    if name == "learned":
        return LearnedLandingCheck(config=config)
    if name == "none":
        return None
    raise ValueError(f"unknown landing check {name!r} (choose from {', '.join(LANDING_CHECKS)})")
