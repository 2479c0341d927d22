"""The run-directory contract the tests hold every strategy and process layout to (a plain module:
pytest puts tests/ on sys.path)."""

ARCHITECTURE_KPI_KEYS = (
    "strategy",
    "zones",
    "steps",
    "sampling_s",
    "simulated_s",
    "energy_kJ",
    "energy_kJ_by_source",
    "discomfort_Kh",
    "discomfort_Kh_per_zone",
    "discomfort_Kh_by_zone",
    "computation_s",
    "time_ratio",
    "closed_loop_cost",
    "iterations_mean",
    "iterations_max",
    "steps_at_iteration_cap",
    "consensus_mae",
    "consensus_rmse",
    "solver_failures",
)
"""The keys every kpis.json has (architecture.md), whichever strategy or layout wrote it."""
