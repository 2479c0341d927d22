"""dmpc: distributed nonlinear MPC for multi-zone buildings, as agents over Eclipse Zenoh.

The Python API (the command line is a thin layer over it)::

    import dmpc
    scenario = dmpc.load_scenario("six_rooms")      # or a path to a TOML file
    run = dmpc.run(scenario, "distributed", days=1, out="runs/day1")
    run.kpis["energy_kJ"], run.timeseries
"""

from .scenarios.schema import Scenario, ScenarioError, load_scenario  # noqa: F401  (re-exported)
