"""The landing checks' tuning (flightapp/policies/landing/checks.py): mission TOML ``[config.landing]``."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class LandingCheckConfig:
    #: A stop farther than this (m) from the object the colour check confirmed is refused (a success is
    #: within 20 m). freqnav-assisted counts its FreqNav's stops this far from the baseline's confirmed
    #: object as stops elsewhere, and the runner takes a check's confirmed spot this close to the one it
    #: already sent the policy to for the same object.
    confirm_radius_m: float = 8.0
    #: Learned check: the down views taken within this distance (m) of a stop speak for it.
    view_radius_m: float = 4.0
    #: Learned check: views are read only from this altitude (m AGL) up ...
    min_altitude_m: float = 6.0
    #: ... to this one: the range the verifier was taught (flightapp/training/verifier_train.py).
    max_altitude_m: float = 30.0
    #: Learned check: views are read only at up to this ground speed (m/s); the airframe leans about
    #: 1 deg per m/s, the verifier was taught up to 4 deg, and a few more move the view about 1 m.
    max_speed_m_s: float = 6.0
    #: Learned check: a place to send the policy to needs this many views matching around it ...
    spot_min_views: int = 2
    #: ... within this distance (m): views of one fly-over lie about 5 m apart (5 m/s, one a second),
    #: so a spot's neighbours are sought wider than view_radius_m.
    spot_radius_m: float = 8.0
    #: Learned check: a named word read with a lower probability than this is refused (bus and
    #: container stay about 0.5 each); 0.3 rather than 0.2, as with the runner sending FreqNav to what
    #: the check confirmed, the wrong landings 0.2 let through (0.20-0.28) are refused at the cost of no
    #: right one.
    verifier_threshold: float = 0.3
