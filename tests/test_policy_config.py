"""Tuning from the mission file: [config.<component>] reaches the component, is logged on /config, and a
mistake in it is one line and exit 2."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import pytest

from flightapp.cli import mission as mission_cli
from flightapp.common.errors import UserError
from flightapp.logs.reader import read_messages
from flightapp.policies.baseline.config import BaselineConfig
from flightapp.policies.landing.checks import make_landing_check
from flightapp.policies.overrides import apply_overrides
from flightapp.policies.registry import make_policy
from mission.spec import MissionSpec, MissionSpecError
from tests.test_mission_cli import assert_one_line_error, flightapp

DEFAULT_CRUISE_M = BaselineConfig().cruise_alt_m


def _mission_file(tmp_path: Path, tables: str) -> Path:
    path = tmp_path / "mission.toml"
    path.write_text('instruction = "land on the red truck"\n[timeouts]\nmax_steps = 30\n' + tables)
    return path


def test_a_mission_file_sets_the_baselines_cruise_altitude_it_flies_at_and_logs(tmp_path: Path) -> None:
    cruise_m = DEFAULT_CRUISE_M + 10.0
    spec = _mission_file(tmp_path, f"[config.baseline]\ncruise_alt_m = {cruise_m}\n"
                                   "[config.flight]\nrefusals_before_handover = 4\n")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        mission_cli.main(["land on the red truck", "--lockstep", "--policy", "baseline", "--mission", str(spec),
                          "--log-dir", str(tmp_path), "--json"])
    log = Path(json.loads(out.getvalue().strip().splitlines()[-1])["log_path"])
    # Climbed from the 10 m takeoff to the new cruise altitude and held it while searching.
    late = [m.data["altitude_m"] for m in read_messages(log, ["/observation"]) if m.data["step"] >= 25]
    assert late and all(abs(alt - cruise_m) < 1.5 for alt in late), late
    [config] = [m.data for m in read_messages(log, ["/config"])]
    assert config["policy"]["baseline"]["cruise_alt_m"] == cruise_m
    assert config["landing_check"]["baseline"]["cruise_alt_m"] == cruise_m  # the colour check's own baseline
    assert config["landing_check"]["landing"]["confirm_radius_m"] == 8.0
    assert config["runner"]["flight"]["refusals_before_handover"] == 4
    assert config["runner"]["leads"]["confirm_sightings"] == 2


@pytest.mark.parametrize(("tables", "needles"), [
    ("[config.baseline]\ncruise_altitude_m = 30.0\n", ("config.baseline.cruise_altitude_m", "unknown field")),
    ("[config.baseline]\ncruise_alt_m = nan\n", ("config.baseline.cruise_alt_m", "finite")),
    ("[config.assisted]\nstuck_stops = 2.5\n", ("config.assisted.stuck_stops", "integer")),
    ("[config.cruise]\nalt_m = 30.0\n", ("config.cruise", "unknown component")),
])
def test_a_bad_config_table_is_one_line_and_exit_2(tmp_path: Path, tables: str, needles: tuple[str, ...]) -> None:
    spec = _mission_file(tmp_path, tables)
    proc = flightapp("mission", "land on the red truck", "--lockstep", "--policy", "baseline", "--mission", str(spec),
                     "--log-dir", str(tmp_path))
    assert_one_line_error(proc, *needles)


def test_overrides_are_checked_against_the_dataclass() -> None:
    tuned = apply_overrides(BaselineConfig(), {"cruise_alt_m": 30, "search_square_legs": 6}, "baseline")
    assert tuned.cruise_alt_m == 30.0 and isinstance(tuned.cruise_alt_m, float) and tuned.search_square_legs == 6
    assert tuned.final_alt_m == BaselineConfig().final_alt_m
    for table, needle in (({"cruise_alt_m": True}, "must be a number"), ({"cruise_alt_m": float("inf")}, "finite"),
                          ({"scan_steps": "8"}, "must be an integer"), ({"cruse_alt_m": 1.0}, "cruise_alt_m?")):
        with pytest.raises(UserError, match=needle) as err:
            apply_overrides(BaselineConfig(), table, "baseline")
        assert "\n" not in str(err.value)


def test_the_registry_and_the_landing_check_pass_the_tables_on() -> None:
    tables = {"baseline": {"final_alt_m": 9.0}, "landing": {"confirm_radius_m": 5.0}}
    policy = make_policy("baseline", config_overrides=tables)
    assert policy.configs()["baseline"].final_alt_m == 9.0  # type: ignore[attr-defined]
    check = make_landing_check("colour", tables)
    assert check is not None and check.config.confirm_radius_m == 5.0
    assert check.configs()["baseline"].final_alt_m == 9.0  # type: ignore[attr-defined]
    assert check.explain(0.0, 0.0) and not check.confirms(0.0, 0.0)
    with pytest.raises(UserError, match="unknown component"):
        make_policy("baseline", config_overrides={"baselin": {"final_alt_m": 9.0}})


def test_the_mission_spec_keeps_the_tables_as_written() -> None:
    text = 'instruction = "land on the red truck"\n[config.baseline]\ncruise_alt_m = 30.0\nscan_steps = 4\n'
    spec = MissionSpec.from_toml(text)
    assert spec.config == {"baseline": {"cruise_alt_m": 30.0, "scan_steps": 4}}
    assert MissionSpec.from_toml(spec.to_toml()) == spec
    assert "config" not in MissionSpec("land on the red truck").to_dict()
    with pytest.raises(MissionSpecError, match="config.baseline must be a table"):
        MissionSpec.from_dict({"instruction": "land on the red truck", "config": {"baseline": 30.0}})
    with pytest.raises(MissionSpecError, match="config.baseline.cruise_alt_m"):
        MissionSpec.from_dict({"instruction": "land on the red truck",
                               "config": {"baseline": {"cruise_alt_m": [30.0]}}})
