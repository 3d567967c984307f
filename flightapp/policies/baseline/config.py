"""The colour baseline's tuning (flightapp/policies/baseline/policy.py): mission TOML ``[config.baseline]``.

Generic, not per scenario. Angles are given in degrees and converted where they are used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class BaselineConfig:
    # -- flying -----------------------------------------------------------------------------------
    #: Search and transit altitude (m AGL): above the clutter (at most 18 m high).
    cruise_alt_m: float = 25.0
    #: Altitude (m AGL) to descend toward over a confirmed target.
    final_alt_m: float = 12.0
    #: Start descending when a confirmed target is this close horizontally (m).
    descent_radius_m: float = 15.0
    #: Stop when the confirmed target is centred this well below (m, horizontally) ...
    stop_radius_m: float = 2.5
    #: ... and the vehicle is at most this high (m AGL).
    stop_max_alt_m: float = 16.0
    #: The stop probability answered when both hold (0 otherwise).
    stop_prob: float = 0.95
    #: Down-view fixes within this distance (m) of the tracked candidate are used for the final centring.
    down_match_m: float = 5.0
    #: Forward distance per step at cruise (m; 5 m/s at the 1 s period is the envelope's speed limit).
    cruise_step_m: float = 5.0
    #: Forward speed ramps down inside this distance (m) of an accepted target.
    slow_radius_m: float = 15.0
    #: ... of a candidate flown over to inspect it at cruise altitude.
    inspect_slow_radius_m: float = 8.0
    #: ... of a search point (m; the search flies through its points).
    search_slow_radius_m: float = 1.0
    #: At the slowest, a step covers this fraction of cruise_step_m.
    min_speed_fraction: float = 0.2
    #: Turn on the spot when the heading error left after this step's turn exceeds this (deg).
    max_turn_while_moving_deg: float = 60.0
    #: A goal within this distance (m) is reached: hold position.
    arrive_radius_m: float = 0.75
    #: A goal this close (m) ...
    backup_radius_m: float = 2.0
    #: ... and more than this far off the heading (deg) is backed up to rather than turned to.
    backup_angle_deg: float = 100.0
    #: Forward speed may drop by this much per second (m/s^2): a hard stop pitches the nadir view off.
    brake_m_s2: float = 1.5
    #: Forward speed may rise by this much per second (m/s^2).
    accel_m_s2: float = 1.5
    #: Braking aims to be at rest this far (m) short of the goal.
    brake_margin_m: float = 0.5
    #: More than this far (m) below the wanted altitude the vehicle climbs first ...
    climb_first_below_m: float = 8.0
    #: ... moving at most this far forward per step (m).
    climb_first_step_m: float = 1.0

    # -- searching ----------------------------------------------------------------------------------
    #: Lane spacing (m) of the baseline's own expanding square: the front camera's colour swath at about
    #: 100 m range (the runner's pattern for a policy needing a prior is mission/search.py's).
    search_square_lane_m: float = 150.0
    #: Legs of that square.
    search_square_legs: int = 12
    #: Lane spacing (m) of the square flown around the rough target once it is reached.
    prior_square_lane_m: float = 60.0
    #: Legs of that square.
    prior_square_legs: int = 10
    #: A search point (or the rough target) this close (m) is reached.
    waypoint_reached_m: float = 20.0
    #: With no hint at all, turn on the spot for this many steps before searching (the front camera
    #: sees about 200 m around).
    scan_steps: int = 8

    # -- colour segmentation ----------------------------------------------------------------------------
    #: The named colour is its RGB in the general colour lexicon (CSS names, flightapp/lexicon); a pixel
    #: of a chromatic colour matches when its hue is within this (deg) of the colour's ...
    hue_tol_deg: float = 20.0
    #: ... its saturation at least this share of the colour's ...
    saturation_ratio: float = 0.5
    #: ... and its brightness (HSV value, 0-1) at least this: darker, hue is noise.
    min_value: float = 0.15
    #: Where only lit faces count (the down view's roofs, not their shaded sides), a pixel's brightness
    #: must be at least this share of the colour's.
    lit_value_ratio: float = 0.6
    #: A colour less saturated than this is a grey (white, silver, black): it matches pixels less
    #: saturated than this ...
    grey_saturation: float = 0.15
    #: ... whose brightness (0-1) is within this of the colour's.
    grey_value_tol: float = 0.12
    #: Blobs smaller than this (pixels) are ignored.
    min_blob_px: int = 3
    #: Added to a blob's minimum-area rectangle of pixel centres to get its extent (pixels).
    px_pad: float = -0.5

    # -- down-view size check -------------------------------------------------------------------------
    #: Log-size tolerance of a footprint fit ...
    size_tol: float = 0.30
    #: ... plus this many pixels of quantisation on each side (divided by the side's length in pixels).
    size_tol_px: float = 1.5
    #: Blobs filling less of their rectangle than this are irregular (occluded or merged): no vote.
    min_fill: float = 0.55
    #: The named category must fit within this (log size) of the best-fitting one to be accepted:
    #: a van is not a car.
    accept_margin: float = 0.03
    #: A blob is rejected when another category fits better by more than this (log size).
    reject_margin: float = 0.15
    #: Kinds of the size lexicon whose footprint differs from the named one's by less than this (log
    #: length plus log width) cannot be told from it by size (a lorry, a grader for a truck): they do
    #: not compete with it.
    distinct_kind_margin: float = 0.15
    #: A blob cut by the image border is rejected only when longer than this times the category's
    #: length ...
    too_big_length_factor: float = 1.25
    #: ... plus this (m) ...
    too_big_length_margin_m: float = 1.0
    #: ... and wider than this times its width.
    too_big_width_factor: float = 1.6
    #: Size votes only from a steady vehicle: not above this ground speed (m/s).
    vote_max_speed_m_s: float = 2.0
    #: The airframe's steady lean per m/s of airspeed (deg), taken out of both cameras' rays.
    tilt_per_m_s_deg: float = 1.1

    # -- front-view plausibility --------------------------------------------------------------------------
    #: Front-view ground fixes farther than this (m) are ignored.
    front_max_range_m: float = 260.0
    #: Slack of the front view's width and height checks (pixels at the blob's range).
    front_slack_px: float = 2.0
    #: A blob wider than this times the category's footprint diagonal is implausible (buildings, a bus) ...
    front_max_width_factor: float = 1.4
    #: ... its plausibility falls with the square of the excess, to no less than this.
    front_min_plausibility: float = 0.05
    #: A blob narrower than this times the category's width ...
    front_min_width_factor: float = 0.5
    #: ... has its plausibility multiplied by this.
    front_narrow_factor: float = 0.3
    #: A blob taller than this times (height + length) of the category ...
    front_max_height_factor: float = 1.6
    #: ... has its plausibility multiplied by this.
    front_tall_factor: float = 0.2
    #: A blob cut by the left or right border is at most this plausible.
    front_border_plausibility: float = 0.8

    # -- candidate map ------------------------------------------------------------------------------
    #: Accept votes that make a candidate accepted ...
    accept_votes: int = 2
    #: ... when they also number at least this times its reject votes.
    accept_over_reject: int = 2
    #: Reject votes (more than its accept votes) that make a candidate rejected.
    reject_votes: int = 2
    #: Steps over a candidate without seeing it in the down view before it is dropped.
    miss_steps: int = 4
    #: A candidate counts as under the vehicle inside this fraction of the nadir footprint's half-width.
    miss_footprint_fraction: float = 0.6
    #: Down-view fixes of one object fall within this distance (m) of each other.
    down_gate_m: float = 10.0
    #: Front-view ranges of one object agree within this factor.
    front_range_gate_factor: float = 1.6
    #: Front-view bearings of one object agree within this angle (deg) ...
    front_gate_min_deg: float = 2.5
    #: ... or within the angle this lateral offset (m) makes at the range.
    front_gate_lateral_m: float = 6.0
    #: Position uncertainty (m) of a down-view fix.
    down_sigma_m: float = 1.5
    #: Position uncertainty (m) of a front-view fix: this ...
    front_sigma_m: float = 2.0
    #: ... plus this fraction of its range.
    front_sigma_per_m: float = 0.15
    #: Fraction of the way a new down-view fix moves its candidate toward it.
    down_fix_weight: float = 0.4
    #: Candidates not seen for more than this many steps are ignored unless accepted (one-off false
    #: positives).
    stale_steps: int = 60
    #: Candidates whose hint penalty exceeds this (m) are visited only once the hint is exhausted.
    hint_max_penalty_m: float = 120.0
    #: A rough target's area: candidates farther than this (m) from it are penalised ...
    hint_area_radius_m: float = 100.0
    #: ... by this many metres per metre beyond.
    hint_penalty_per_m: float = 2.0
    #: A bearing hint's sector: candidates more than this (deg) off the bearing from the start are
    #: penalised ...
    hint_sector_half_deg: float = 30.0
    #: ... by this many metres per degree beyond.
    hint_penalty_per_deg: float = 4.0
    #: An accepted candidate's cost is multiplied by this when choosing where to fly.
    accepted_cost_factor: float = 0.1
    #: The tracked candidate's cost is multiplied by this (hysteresis: do not flip between two).
    tracking_cost_factor: float = 0.7

    @property
    def max_turn_while_moving_rad(self) -> float:
        return math.radians(self.max_turn_while_moving_deg)

    @property
    def tilt_per_m_s_rad(self) -> float:
        return math.radians(self.tilt_per_m_s_deg)

    @property
    def front_range_gate(self) -> float:
        """front_range_gate_factor as a bound on |log(range ratio)|."""
        return math.log(self.front_range_gate_factor)
