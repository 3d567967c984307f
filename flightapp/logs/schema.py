"""What a flight log holds: its topic names and the kinds of event written on it.

Every event goes to the log twice: as a foxglove.Log line on ``/events`` for a person (Foxglove's Log
panel) and as a JSON message on ``/event`` for a program, ``{"kind", "level", "text", **fields}``. Tools
that count or judge events read the kind and the fields, so a message's wording can change freely.

The flight runtime sits below the log tools (pyproject.toml, import-linter), so it cannot import this
module: it names kinds by their string values, and tests/test_event_kinds.py checks that each one it
uses is a member here.
"""

from __future__ import annotations

from enum import StrEnum

__all__ = ["EventKind", "Topics"]


class Topics:
    """Topic names used by the flight app (one place, so writers and readers agree)."""

    MISSION_SPEC = "/mission/spec"
    MISSION_CONFIG = "/mission/config"
    CONFIG = "/config"
    """Every component's tuning as flown, once before takeoff: runner, policy and landing check."""
    MISSION_TRANSITION = "/mission/transition"
    MISSION_OUTCOME = "/mission/outcome"
    VEHICLE_STATE = "/vehicle/state"
    VEHICLE_POSE = "/vehicle/pose"
    VEHICLE_GPS = "/vehicle/gps"
    TF = "/tf"
    OBSERVATION = "/observation"
    POLICY_OUTPUT = "/policy/output"
    SETPOINT = "/setpoint"
    OPERATOR_EVENT = "/operator/event"
    EVENTS = "/events"
    """foxglove.Log lines, for people."""
    EVENT = "/event"
    """The same events as JSON with their kind and fields, for programs."""


class EventKind(StrEnum):
    """What an event on ``/event`` reports; the comment lists the fields beside kind, level and text."""

    # the mission's course
    TRANSITION = "transition"  # from, to, reason, step: the state machine changed phase
    # pattern ("expanding_square", "sector_sweep"), bearing_deg: no area given, the prior follows a search
    SEARCH_STARTED = "search_started"
    SEARCH_POINT_REACHED = "search_point_reached"  # visited, next_north_m, next_east_m
    LEAD_STARTED = "lead_started"  # north_m, east_m, view, prob: the prior follows a sighting
    # north_m, east_m, reason ("unseen", "no_stop"), answers: back to the search pattern
    LEAD_DROPPED = "lead_dropped"
    # the landing check
    CHECK_INACTIVE = "check_inactive"  # check: it cannot judge this instruction, stops land unchecked
    STOP_REFUSED = "stop_refused"  # check, stop_prob, north_m, east_m, refusals, detail
    HANDOVER = "handover"  # check, north_m, east_m, refusals: the prior's area moves to its confirmed spot
    # the policy
    POLICY_UNAVAILABLE = "policy_unavailable"  # error
    POLICY_ERROR = "policy_error"  # error_type, error: the policy raised; the vehicle hovers
    ANSWER_REJECTED = "answer_rejected"  # step, why: an answer that is never executed
    DEADLINE_MISSED = "deadline_missed"  # step, deadline_s
    # sensors, vehicle and operator
    CAMERA_FAULT = "camera_fault"  # fault: the images are not shown to the policy
    CAMERA_FAULT_CLEARED = "camera_fault_cleared"
    VEHICLE_STATUS = "vehicle_status"  # status_text: what the autopilot announced (STATUSTEXT)
    COMMAND_FAILED = "command_failed"  # command, error
    OFFBOARD_STARTED = "offboard_started"
    OFFBOARD_FAILED = "offboard_failed"  # error
    OPERATOR_CONTROL = "operator_control"  # reason: the app stopped commanding, the pilot has the vehicle
    WALL_TIME_CAP = "wall_time_cap"  # elapsed_s: the run ended with the vehicle left in its mode
    # test harnesses
    FAULT_START = "fault_start"  # case, description: the fault matrix injected a fault
