"""Scenario files and their schema (``dmpc.scenarios``)."""

from .schema import (
    SCENARIO_DIR,
    Scenario,
    ScenarioError,
    load_scenario,
    scenario_from_dict,
    scenario_json_schema,
)

__all__ = ["SCENARIO_DIR", "Scenario", "ScenarioError", "load_scenario", "scenario_from_dict", "scenario_json_schema"]
