"""``dmpc identify`` end to end: the fits of every room, the scenario file that ``extends`` the original
with them, and the report (JSON and a printed table)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from ..scenarios.schema import SCENARIO_DIR, Scenario, ScenarioError, load_scenario
from .data import read_identification_data
from .fit import COLLOCATION_DEGREE, IDENTIFIABLE_STD, MEASUREMENT_STD_K, PRIOR_STD, SENSOR_FLOOR_K, RoomFit, fit_room
from .model import scenario_with_factors


def _finite_or_none(value):
    """``value`` with every non-finite float (a fit's NaN or infinite error) as None, JSON's null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v) for v in value]
    return value


@dataclass
class Identification:
    scenario: str
    data: str
    rooms: list[RoomFit]
    fitted_scenario: str | None
    wall_s: float
    validation_fraction: float
    intervals: int
    step_s: float

    def to_json(self) -> dict:
        """The report as JSON data; a non-finite figure is null."""
        return _finite_or_none(
            {
                "code_version": code_version(),
                "scenario": self.scenario,
                "data": self.data,
                "fitted_scenario": self.fitted_scenario,
                "intervals": self.intervals,
                "step_s": self.step_s,
                "validation_fraction": self.validation_fraction,
                "wall_s": self.wall_s,
                "settings": {
                    "measurement_std_K": MEASUREMENT_STD_K,
                    "prior_std": PRIOR_STD,
                    "identifiable_std": IDENTIFIABLE_STD,
                    "sensor_floor_K": SENSOR_FLOOR_K,
                    "collocation_degree": COLLOCATION_DEGREE,
                },
                "rooms": {r.room: {k: v for k, v in asdict(r).items() if k != "room"} for r in self.rooms},
                "not_identifiable": {r.room: [name for name in r.parameters if not r.identifiable[name]] for r in self.rooms},
            }
        )

    def table(self) -> str:
        """The report as text: per room its errors, then every parameter before and after."""
        lines = [
            f"identify: {self.scenario} on {self.data} ({self.intervals} intervals of {self.step_s:g} s, "
            f"last {self.validation_fraction:.0%} held out), {self.wall_s:.1f} s"
        ]
        for r in self.rooms:
            before, after = r.prediction_24h_rmse_K.get("before"), r.prediction_24h_rmse_K.get("after")
            lines.append(
                f"{r.room}: fit RMSE {r.fit_rmse_K:.3f} K, validation RMSE {_k(r.validation_rmse_K)}, "
                f"24 h-ahead RMSE {_k(before)} before, {_k(after)} after ({r.solver_status}, {r.iterations} iterations, {r.wall_s:.1f} s)"
            )
            lines.append(f"  {'parameter':28s} {'before':>7s} {'after':>7s} {'std err':>8s}  identifiable")
            for name in r.parameters:
                note = (
                    "yes"
                    if r.identifiable[name]
                    else "no" + (f" (correlation {r.confounded_with[name][1]:+.2f} with {r.confounded_with[name][0]})" if name in r.confounded_with else "")
                )
                lines.append(f"  {name:28s} {1.0:7.3f} {r.factors[name]:7.3f} {r.standard_error[name]:8.3f}  {note}")
        if self.fitted_scenario:
            lines.append(f"fitted scenario: {self.fitted_scenario}")
        return "\n".join(lines)


def _k(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f} K"


def code_version() -> str:
    """``git describe`` of the checkout this runs from, or 'unknown'."""
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def scenario_file(path: str | os.PathLike) -> Path:
    """The TOML file a scenario argument names (a path, or a packaged name such as ``six_rooms``)."""
    p = Path(path)
    if not p.exists() and not p.suffix and (SCENARIO_DIR / f"{p}.toml").exists():
        p = SCENARIO_DIR / f"{p}.toml"
    if p.suffix != ".toml":
        raise ScenarioError(str(path), ["identify writes a scenario that extends this one: give the scenario's TOML file"])
    return p.resolve()


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML for {value!r}")


def _toml_table(prefix: str, table: dict, array: bool = False) -> list[str]:
    lines = [f"[[{prefix}]]" if array else f"[{prefix}]"]
    nested = []
    for key, value in table.items():
        if value is None:
            continue
        if isinstance(value, dict):
            nested.append((key, value))
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    for key, value in nested:
        lines += _toml_table(f"{prefix}.{key}", value)
    return lines


def fitted_scenario_text(original: Scenario, original_path: Path, out: Path, fitted: Scenario, header: list[str], plant_building: str | None = None) -> str:
    """The TOML that ``extends`` the original with the fitted values: the constructions it adds, and the
    rooms, couplings and CCA circuits in full (``extends`` replaces lists)."""
    data = fitted.model_dump(mode="json")
    lines = [f"# {line}" for line in header]
    lines.append(f"extends = {_toml_value(os.path.relpath(original_path, out.resolve().parent))}")
    lines.append(f"name = {_toml_value(original.name + '_identified')}")
    lines.append(f"description = {_toml_value('Identified from data: ' + (original.description or original.name))}")
    if original.weather.format == "measurements" or not Path(original.weather.file).is_absolute():
        weather_file = original.resolve_weather_file()
        if original.source_dir and weather_file.is_relative_to(Path(original.source_dir)):
            lines += ["", "[weather]", f"file = {_toml_value(os.path.relpath(weather_file, out.resolve().parent))}  # the original's, from here"]
    added = {name: c for name, c in data["constructions"].items() if name not in original.constructions}
    for name, construction in added.items():
        lines += [""] + _toml_table(f"constructions.{json.dumps(name)}", construction)
    for room in data["rooms"]:
        lines += [""] + _toml_table("rooms", room, array=True)
    for coupling in data["couplings"]:
        lines += [""] + _toml_table("couplings", coupling, array=True)
    for circuit in data["cca_circuits"]:
        lines += [""] + _toml_table("cca_circuits", circuit, array=True)
    if plant_building is not None:
        lines += ["", "[plant]", f"building = {_toml_value(plant_building)}"]
    return "\n".join(lines) + "\n"


def identify(
    scenario_path: str | os.PathLike,
    data_path: str | os.PathLike,
    out: str | os.PathLike | None = None,
    report: str | os.PathLike | None = None,
    validation_fraction: float = 0.25,
    rooms: list[str] | None = None,
) -> Identification:
    """Fit ``rooms`` (default all) of the scenario to the data; write the fitted scenario to ``out`` and the JSON report to ``report`` when given."""
    started = time.perf_counter()
    if not 0.0 <= validation_fraction < 0.9:
        raise ValueError(f"--validation-fraction {validation_fraction:g}: give a share of the data from 0 to 0.9")
    original_path = scenario_file(scenario_path)
    scenario = load_scenario(original_path)
    data = read_identification_data(data_path, scenario)
    rooms = list(rooms or scenario.room_ids)
    for rid in rooms:
        scenario.room(rid)  # an unknown room raises, naming the scenario's
    fits = [fit_room(scenario, rid, data, validation_fraction) for rid in rooms]
    fitted_path = None
    if out is not None:
        out = Path(out)
        fitted = scenario_with_factors(scenario, {f.room: f.factors for f in fits})
        header = [
            f"Scenario {scenario.name!r} with each room's parameters identified by dmpc identify ({code_version()}) from {Path(data_path).name}:",
            "room factors on the original's values: " + "; ".join(f"{f.room} " + ", ".join(f"{k} {v:.3f}" for k, v in f.factors.items()) for f in fits),
        ]
        plant_building = None
        if scenario.plant.kind == "model" and (not scenario.plant.multipliers.nominal or scenario.plant.building):
            # the data came from a plant that is not the original's model: the fitted file keeps simulating that plant
            plant_building = os.path.relpath(original_path, out.resolve().parent)
            header.append("the plant simulates the original's building ([plant] building), the controllers the fitted model")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(fitted_scenario_text(scenario, original_path, out, fitted, header, plant_building), encoding="utf-8")
        load_scenario(out)  # the file must load as written
        fitted_path = str(out)
    result = Identification(
        scenario=str(original_path),
        data=str(data_path),
        rooms=fits,
        fitted_scenario=fitted_path,
        wall_s=time.perf_counter() - started,
        validation_fraction=validation_fraction,
        intervals=data.intervals,
        step_s=data.step_s,
    )
    if report is not None:
        Path(report).parent.mkdir(parents=True, exist_ok=True)
        Path(report).write_text(json.dumps(result.to_json(), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return result
