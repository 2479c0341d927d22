"""dmpc: distributed nonlinear MPC for multi-zone buildings, as agents over Eclipse Zenoh.

The Python API lives in ``dmpc.api`` (the command line is a thin layer over it)::

    import dmpc.api as dmpc
    scenario = dmpc.load_scenario("six_rooms")      # or a path to a TOML file
    run = dmpc.run(scenario, "distributed", days=1, out="runs/day1")
    run.kpis["energy_kJ"], run.timeseries

This package itself stays light (no pandas, pvlib or matplotlib): zone processes import it.
"""

from .scenarios.schema import Scenario, ScenarioError, load_scenario

__all__ = ["Scenario", "ScenarioError", "load_scenario"]
