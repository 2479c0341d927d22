"""Inputs that must not get through (issue 26, item 6): numbers that are not finite or not numbers,
sizes that would not fit in memory, names that collide, measured data with gaps. Each is refused by
`dmpc check` (and `dmpc run`) in one line that names the file and the field."""

from __future__ import annotations

from pathlib import Path

import pytest

from dmpc.cli import main
from dmpc.scenarios.schema import SCENARIO_DIR, load_scenario

SIX_ROOMS = SCENARIO_DIR / "six_rooms.toml"


def scenario_file(tmp_path: Path, text: str, name: str = "probe.toml") -> Path:
    """six_rooms with ``text`` on top (its tables merged, its values replacing six_rooms')."""
    path = tmp_path / name
    path.write_text(f'extends = "{SIX_ROOMS}"\n{text}\n')
    return path


def refusal(capsys, argv: list[str]) -> str:
    """The one line a refused command prints; it exits 2 without a traceback."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize(
    "text, field, says",
    [
        ("[constructions.slab]\nu_value_W_m2K = inf\nheat_capacity_J_m2K = 500000.0\nnodes = 3", "constructions.slab.u_value_W_m2K", "got inf"),
        ("sampling_s = nan", "sampling_s", "got nan"),
        ("[comfort]\noccupied_upper_K = inf", "comfort.occupied_upper_K", "got inf"),
        ("[plant.multipliers.construction_u_value]\nslab = -inf", "plant.multipliers.construction_u_value.slab", "got -inf"),
        ("[schedule]\noffice_hours = [[8.0, nan]]", "schedule.office_hours[0][1]", "got nan"),
    ],
)
def test_numbers_that_are_not_finite_are_refused(tmp_path, capsys, text, field, says):
    path = scenario_file(tmp_path, text)
    line = refusal(capsys, ["check", str(path)])
    assert f"{path}: {field}: " in line and "finite" in line and says in line, line


@pytest.mark.parametrize(
    "text, field, says",
    [
        ("duration_days = true", "duration_days", "got true (a boolean is not a number)"),
        ("horizon_steps = true", "horizon_steps", "got true (a boolean is not a number)"),
        ("[admm]\nrho = false", "admm.rho", "got false (a boolean is not a number)"),
        ("[schedule]\nworking_days = [0, true]", "schedule.working_days[1]", "got true"),
        ('horizon_steps = "96"', "horizon_steps", 'got "96"'),
        ("[constructions.external_wall]\nu_value_W_m2K = 0.8\nheat_capacity_J_m2K = 250000.0\nnodes = 3.5", "constructions.external_wall.nodes", "got 3.5"),
    ],
)
def test_a_boolean_or_a_string_is_not_taken_for_a_number(tmp_path, capsys, text, field, says):
    path = scenario_file(tmp_path, text)
    line = refusal(capsys, ["check", str(path)])
    assert f"{path}: {field}: " in line and says in line, line


def test_strict_numbers_still_take_an_integer_for_a_float_and_every_packaged_file(tmp_path):
    scenario = load_scenario(scenario_file(tmp_path, "duration_days = 2\n[admm]\nrho = 3"))
    assert scenario.duration_days == 2.0 and isinstance(scenario.duration_days, float) and scenario.admm.rho == 3.0
    for path in [*SCENARIO_DIR.glob("*.toml"), *SCENARIO_DIR.glob("examples/*.toml")]:
        load_scenario(path)


@pytest.mark.parametrize(
    "text, field",
    [
        ("horizon_steps = 100000000", "horizon_steps: a 1.00e+8-interval horizon"),
        ("horizon_steps = 123456789012345678901", "horizon_steps: a 1.23e+20-interval horizon"),
        ("duration_days = 1e12", "duration_days: 9.60e+13 steps of 900 s"),
    ],
)
def test_a_scenario_that_would_not_fit_in_memory_is_refused_with_the_estimate(tmp_path, capsys, text, field):
    path = scenario_file(tmp_path, text)
    line = refusal(capsys, ["check", str(path)])
    assert f"{path}: {field} would take about " in line and "more than this machine's" in line and "steps of weather and schedules" in line, line


def test_dmpc_run_refuses_a_horizon_too_large_before_it_allocates(tmp_path, capsys):
    path = scenario_file(tmp_path, "horizon_steps = 100000000")
    out = tmp_path / "run"
    runs = (["run", str(path), "--in-process", "--out", str(out)], ["run", str(path), "--strategy", "rule-based", "--out", str(out)])
    for argv in (*runs, ["coordinator", str(path), "--out", str(out)]):  # the coordinator, without the zones' NLPs: the horizon's series alone
        line = refusal(capsys, argv)
        assert f"{path}: horizon_steps: " in line and "would take about" in line, line
    line = refusal(capsys, ["run", str(SIX_ROOMS), "--strategy", "rule-based", "--days", "1e9", "--out", str(out)])
    assert f"{SIX_ROOMS}: --days: 9.60e+10 steps of 900 s would take about" in line and "decision variables" not in line, line
    assert not out.exists()


@pytest.mark.parametrize("days", ["inf", "nan"])
def test_days_that_are_not_a_finite_number_are_refused(tmp_path, capsys, days):
    line = refusal(capsys, ["run", str(SIX_ROOMS), "--strategy", "rule-based", "--days", days, "--out", str(tmp_path / "run")])
    assert f"--days {days}: not a finite number of days" in line, line


def test_a_duration_of_more_steps_than_can_be_counted_is_refused(tmp_path, capsys):
    path = scenario_file(tmp_path, "duration_days = 1e305")
    line = refusal(capsys, ["check", str(path)])
    assert f"{path}: duration_days: " in line and "more steps than can be counted" in line, line


def test_the_memory_estimate_counts_at_least_the_real_problems_decision_variables():
    """The estimate's decision variables against the NLPs really built (six_rooms at an 8-interval
    horizon): no fewer than either layout's, and no more than a tenth above the larger."""
    from dmpc.agents.ocp import ZoneProblem
    from dmpc.coordinator.centralized import CentralizedProblem
    from dmpc.model.memory import estimate
    from dmpc.model.physics import BuildingPhysics

    scenario = load_scenario("six_rooms")
    scenario.horizon_steps = 8
    physics = BuildingPhysics(scenario)
    zones = sum(ZoneProblem(physics, room).n_w for room in scenario.room_ids)
    centralized = CentralizedProblem(physics).n_w
    estimated = estimate(scenario, 1).decision_variables
    assert max(zones, centralized) <= estimated <= 1.1 * max(zones, centralized), (zones, centralized, estimated)


DOORS_WITH_ONE_NAME = """\
name = "two doors, one name"
start = 1999-01-04T08:00:00

[weather]
format = "tmy3"
file = "723170TYA.CSV"

{rooms}

[[couplings]]
rooms = ["{a}", "{b}"]
wall_area_m2 = 10.0
door = {{}}

[[couplings]]
rooms = ["{c}", "{d}"]
wall_area_m2 = 10.0
door = {{}}

[[cca_circuits]]
id = "c1"
rooms = [{all_rooms}]
"""


def doors_scenario(tmp_path: Path, first: tuple[str, str], second: tuple[str, str]) -> Path:
    ids = list(dict.fromkeys([*first, *second]))
    rooms = "\n".join(
        f'[[rooms]]\nid = "{rid}"\nfloor_area_m2 = 20.0\nfacade_azimuth_deg = 180.0\nexternal_wall_area_m2 = 9.0\noccupants = 1\nwindow = {{ area_m2 = 4.0 }}\n'
        for rid in ids
    )
    path = tmp_path / "doors.toml"
    text = DOORS_WITH_ONE_NAME.format(rooms=rooms, a=first[0], b=first[1], c=second[0], d=second[1], all_rooms=", ".join(f'"{r}"' for r in ids))
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "first, second, name",
    [
        (("a-b", "c"), ("a", "b-c"), "a-b-c"),  # same order
        (("x", "y-z"), ("z", "x-y"), "x-y-z"),  # one of them read in the other order
    ],
)
def test_room_ids_that_give_two_doors_one_name_are_refused(tmp_path, capsys, first, second, name):
    path = doors_scenario(tmp_path, first, second)
    line = refusal(capsys, ["check", str(path)])
    assert f"{path}: couplings[1].rooms: " in line and f"'door_open:{name}'" in line and "couplings[0]" in line, line


def test_room_ids_with_a_dash_whose_door_names_differ_are_valid(tmp_path):
    scenario = load_scenario(doors_scenario(tmp_path, ("north-1", "north-2"), ("north-2", "south-1")))
    assert [c.rooms for c in scenario.couplings] == [("north-1", "north-2"), ("north-2", "south-1")]


MEASURED = SCENARIO_DIR / "examples" / "six_rooms_measured.toml"


def measured_with_a_gap(tmp_path: Path, settings: str = "") -> tuple[Path, Path, list[int]]:
    """six_rooms_measured with 25 hours of its CSV's rows deleted (1999-01-05 10:00 to 1999-01-06 10:59):
    the scenario, the CSV and the file lines of the rows either side of the gap."""
    lines = (SCENARIO_DIR / "examples" / "measured_week.csv").read_text().splitlines()
    cut = [i for i, line in enumerate(lines) if line.startswith(("1999-01-05T1", "1999-01-05T2", "1999-01-06T0", "1999-01-06T10"))]
    assert len(cut) == 2 * 4 * 25  # two rows per 15 min interval
    kept = [line for i, line in enumerate(lines) if i not in cut]
    csv = tmp_path / "gap.csv"
    csv.write_text("\n".join(kept) + "\n")
    scenario = tmp_path / "gap.toml"
    scenario.write_text(f'extends = "{MEASURED}"\n[weather]\nformat = "measurements"\nfile = "{csv}"\n{settings}\n')
    before = cut[0]  # 0-based index of the first row cut = 1-based line number of the row above it
    return scenario, csv, [before, before + 1]


def test_a_measured_csv_with_a_gap_longer_than_the_limit_is_refused_naming_its_rows(tmp_path, capsys):
    scenario, csv, (above, below) = measured_with_a_gap(tmp_path)
    line = refusal(capsys, ["check", str(scenario)])
    assert line.startswith(f"dmpc: error: {csv}: timestamp: 1 gap between rows longer than 1 h ("), line
    assert f"1999-01-05T09:59:59 (line {above}) to 1999-01-06T11:00:00 (line {below}), 25 h" in line and "weather.max_gap_s" in line, line


def test_the_gap_limit_is_a_setting_and_only_for_measurements(tmp_path, capsys):
    scenario, _, _ = measured_with_a_gap(tmp_path, "max_gap_s = 90001.0")
    assert main(["check", str(scenario)]) == 0
    assert main(["check", str(MEASURED)]) == 0  # the example, unevenly spaced (899 s and 1 s), passes the default
    capsys.readouterr()
    line = refusal(capsys, ["check", str(scenario_file(tmp_path, '[weather]\nformat = "tmy3"\nfile = "723170TYA.CSV"\nmax_gap_s = 3600.0'))])
    assert 'probe.toml: weather.max_gap_s: only for format = "measurements"' in line, line


def test_files_that_are_not_what_they_should_be_are_refused_naming_them(tmp_path, capsys):
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00name")
    assert refusal(capsys, ["check", str(binary)]) == f"dmpc: error: {binary}: not UTF-8 text, so not a TOML file: invalid start byte at byte 0"
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2]")
    assert "list.json: (top level): a JSON scenario is an object of its tables, not a list" in refusal(capsys, ["check", str(listed)])
    junk = tmp_path / "junk.csv"
    junk.write_text("garbage,1,2\nx,y\n")
    for kind in ("tmy3", "epw"):
        path = scenario_file(tmp_path, f'[weather]\nformat = "{kind}"\nfile = "{junk}"')
        line = refusal(capsys, ["check", str(path)])
        assert f"{path}: weather.file: {junk}: not a readable {kind.upper()} file (" in line, line
    path = scenario_file(tmp_path, '[weather]\nformat = "tmy3"\nfile = "nowhere.csv"')
    assert f"{path}: weather.file: 'nowhere.csv' not found" in refusal(capsys, ["check", str(path)])  # the file, not the scenario's name
    path = scenario_file(tmp_path, f'[plant]\nbuilding = "{tmp_path / "fitted.toml"}"')
    line = refusal(capsys, ["check", str(path)])
    assert f"{path}: [plant] building: {tmp_path / 'fitted.toml'}: no such scenario file" in line, line


def test_a_weather_file_with_a_value_that_is_not_a_number_is_refused_naming_the_record(tmp_path, capsys):
    import pvlib

    lines = (Path(pvlib.__file__).parent / "data" / "723170TYA.CSV").read_text().splitlines()
    column = lines[1].split(",").index("Dry-bulb (C)")
    cells = lines[2 + 100].split(",")  # two header lines, then record 101
    cells[column] = "nan"
    lines[2 + 100] = ",".join(cells)
    weather = tmp_path / "spoilt.csv"
    weather.write_text("\n".join(lines) + "\n")
    path = scenario_file(tmp_path, f'[weather]\nformat = "tmy3"\nfile = "{weather}"')
    line = refusal(capsys, ["check", str(path)])
    assert f"{path}: weather.file: {weather}: temp_air: 1 value(s) not a finite number: record 101 (01-05 hour 5)" in line, line


@pytest.mark.parametrize("signum, after_s, times", [("SIGTERM", 5.0, 1), ("SIGINT", 12.0, 1), ("SIGINT", 12.0, 3)])
def test_an_in_process_run_stops_within_seconds_of_sigterm_or_ctrl_c_while_casadi_works(tmp_path, signum, after_s, times):
    """The centralized problem's solvers take seconds to build and its solves are long: a signal
    5 s in lands in the build, 12 s in in the build or a solve (where CasADi turns the interrupt
    into a failed solve the run would carry on from; it is raised again after the solve). Either
    way the process ends interrupted (its exit status says so; a run that carried on would end 0
    and print its KPIs), with one line, without a run directory; Ctrl-C pressed three times ends
    it the same way. How soon is a timing, not asserted here."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    argv = [sys.executable, "-m", "dmpc.cli", "run", "six_rooms", "--in-process", "--strategy", "centralized", "--days", "0.25", "--no-plots"]
    argv += ["--out", str(out)]
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(after_s)
        assert process.poll() is None, "the run ended before the signal"
        for _ in range(times):
            process.send_signal(getattr(signal, signum))
            time.sleep(0.5)
        stdout, err = process.communicate(timeout=300.0)
    finally:
        process.kill()
        process.wait()
    assert process.returncode == 128 + getattr(signal, signum), (process.returncode, err[-500:])
    assert [line for line in err.splitlines() if line.startswith("dmpc:")] == [line for line in err.splitlines() if line.startswith("dmpc: interrupted")]
    assert err.count("dmpc: interrupted") == 1 and "Traceback" not in err, err[-500:]
    assert "results:" not in stdout, stdout[-500:]
    assert not out.exists()


@pytest.mark.parametrize(
    "text, source, field",
    [
        ("[constructions.slab]\nu_value_W_m2K = 1e300\nheat_capacity_J_m2K = 500000.0\nnodes = 3", "", "constructions.slab"),
        ("[constructions.inner_wall]\nu_value_W_m2K = 2.5\nheat_capacity_J_m2K = 1e-300\nnodes = 2", "", "constructions.inner_wall"),
        ("[plant.multipliers.construction_u_value]\nslab = 1e300", " (the plant's building, [plant.multipliers] applied)", "constructions.slab"),
    ],
)
def test_finite_values_that_no_integrator_can_follow_are_refused_naming_the_field(tmp_path, capsys, text, source, field):
    """u_value 1e300 or a heat capacity of 1e-300 pass as finite numbers, and the plant's CVODES
    then fails mid-run with a traceback; the node's time constant, far below a second, is refused
    by dmpc check and dmpc run in one line naming the construction."""
    path = scenario_file(tmp_path, text)
    line = refusal(capsys, ["check", str(path)])
    assert f"{path}{source}: {field}: node " in line and "faster than any building's (1 s)" in line, line
    line = refusal(capsys, ["run", str(path), "--in-process", "--strategy", "rule-based", "--days", "0.01", "--out", str(tmp_path / "run")])
    assert f"{path}{source}: {field}: node " in line, line


def test_gains_no_building_has_are_refused_naming_the_room(tmp_path, capsys):
    """10^30 occupants are a finite count; the plant's CVODES failed on them mid-run."""
    room = "[[rooms]]\nid = 'room1'\nfloor_area_m2 = 20.0\nfacade_azimuth_deg = 270.0\nexternal_wall_area_m2 = 9.0\noccupants = " + "1" + "0" * 30 + "\n"
    path = scenario_file(tmp_path, f"couplings = []\n{room}window = {{ area_m2 = 6.0 }}\n[[cca_circuits]]\nid = 'c1'\nrooms = ['room1']")
    line = refusal(capsys, ["check", str(path)])
    assert f"{path}: rooms[0]: node room1.air would warm at 2.21e+26 K/s with every input and gain at its largest" in line, line


def test_a_presence_share_no_building_has_is_refused_naming_the_room(tmp_path, capsys):
    """A share of 1e28 of each room's occupants is finite; the check counts the largest share."""
    path = scenario_file(tmp_path, "[schedule]\npresence = [[8.0, 12.0, 1e28]]")
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: 6 problems" in err and "Traceback" not in err, err
    assert "rooms[0]: node room1.air would warm at" in err and "the schedule's presence shares" in err, err


@pytest.mark.parametrize(
    "text, says",
    [
        ("presence = [[8.0, 12.0, 1.0], [11.0, 13.0, 0.5]]", "schedule.presence[1]: overlaps schedule.presence[0]; each hour has one share"),
        ("presence = [[12.0, 8.0, 1.0]]", "schedule.presence[0]: need 0 <= start < end <= 24, got [12.0, 8.0, 1.0]"),
        ("presence_other_days = [[8.0, 12.0, -0.5]]", "schedule.presence_other_days[0]: a share of the occupants cannot be negative, got -0.5"),
        ("presence = [[8.0, 12.0]]", "schedule.presence[0]"),
    ],
)
def test_a_presence_profile_that_is_not_one_is_refused_naming_the_period(tmp_path, capsys, text, says):
    path = scenario_file(tmp_path, f"[schedule]\n{text}")
    line = refusal(capsys, ["check", str(path)])
    assert says in line, line


def test_every_packaged_building_is_well_inside_the_limits():
    from dmpc.model.plausible import MAX_RATE_K_S, MIN_TIME_CONSTANT_S, peak_rates_K_s, time_constants_s

    for path in [*SCENARIO_DIR.glob("*.toml"), *SCENARIO_DIR.glob("examples/*.toml")]:
        names, tau = time_constants_s(load_scenario(path))
        assert len(names) > 10 and (tau > 100 * MIN_TIME_CONSTANT_S).all(), (path.name, names[int(tau.argmin())], tau.min())
        names, rates = peak_rates_K_s(load_scenario(path))
        assert (abs(rates) < MAX_RATE_K_S / 100).all() and rates.max() > 0, (path.name, names[int(abs(rates).argmax())], rates)


@pytest.mark.parametrize("argv", [["run", "--iteration-timeout", "inf"], ["run", "--iteration-timeout", "nan"], ["coordinator", "--startup-timeout", "0"]])
def test_a_timeout_that_is_not_a_finite_number_of_seconds_is_refused(capsys, argv):
    with pytest.raises(SystemExit) as exited:
        main(argv)
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {argv[1]}: expected a finite number of seconds above 0, got '{argv[2]}'" in err and "Traceback" not in err, err
