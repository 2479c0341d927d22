"""A CCA circuit's pump capacity that binds: distributed, decentralized and centralized MPC on the same
plant, in one process (a script that prints figures, not a test).

    python benchmarks/supply_capacity.py --days 1                 # six_rooms, a pump at 60 % of the sections' summed maximum
    python benchmarks/supply_capacity.py --days 1 --share 1.0 --out benchmarks/results/supply_capacity.unbound.json  # a pump that never binds
    python benchmarks/supply_capacity.py --smoke                  # seconds: an 8-interval horizon, 3 steps

Results: benchmarks/results/supply_capacity.json (``--out`` for another), stamped (benchmarks/provenance.py).

Per strategy: closed-loop cost, energy, discomfort, CCA heat share, the largest summed CCA flow the
plant delivered (kg/s), the flow the controller asked of the plant (its circuit flow times the
sections) above what was delivered (the shortfall: its largest value, kg/s, and its integral, kg),
ADMM iterations per step and steps at the iteration cap.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from provenance import smoke_scenario, write_results

from dmpc.coordinator.closed_loop import run_closed_loop
from dmpc.output.kpis import compute_kpis
from dmpc.scenarios.schema import load_scenario, scenario_from_dict

STRATEGIES = ("distributed", "decentralized", "centralized")


def with_capacity(scenario, share: float):
    """``scenario`` with every circuit's pump at ``share`` of its sections' summed maximum."""
    data = scenario.model_dump(mode="json")
    data["weather"]["file"] = str(scenario.resolve_weather_file())
    for circuit, original in zip(data["cca_circuits"], scenario.cca_circuits):
        circuit["pump_mass_flow_max_kg_s"] = share * original.mass_flow_max_kg_s * len(original.rooms)
    return scenario_from_dict(data, source=f"{scenario.name}, pump at {share:g} of the sections' maximum", source_dir=scenario.source_dir)


def figures(scenario, strategy: str, steps: int) -> dict:
    started = time.perf_counter()
    result = run_closed_loop(scenario, strategy, steps)
    wall_s = time.perf_counter() - started
    kpis = compute_kpis(result.timeseries, result.iterations, scenario, strategy, result.computation_s)
    ts = result.timeseries
    keys = ("closed_loop_cost", "energy_kJ", "discomfort_Kh", "cca_heat_share", "iterations_mean", "steps_at_iteration_cap", "solver_failures")
    out = {key: kpis[key] for key in keys}
    out["wall_s"] = wall_s
    for circuit in scenario.cca_circuits:
        delivered = ts[[f"{r}.cca_mass_flow_kg_s" for r in circuit.rooms]].to_numpy().sum(axis=1)
        asked = len(circuit.rooms) * ts[f"{circuit.id}.cca_global_mass_flow_kg_s"].to_numpy()
        shortfall = np.maximum(0.0, asked - delivered)
        out[circuit.id] = {
            "pump_mass_flow_max_kg_s": circuit.pump_mass_flow_max_kg_s,
            "delivered_sum_max_kg_s": float(delivered.max()),
            "asked_sum_max_kg_s": float(asked.max()),
            "shortfall_max_kg_s": float(shortfall.max()),
            "shortfall_kg": float(shortfall.sum() * scenario.sampling_s),
            "steps_at_capacity": int(np.sum(delivered >= (circuit.pump_mass_flow_max_kg_s or np.inf) - 1e-9)),
        }
    print(strategy, out, flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default="six_rooms")
    parser.add_argument("--days", type=float, default=1.0)
    parser.add_argument("--share", type=float, default=0.6, help="pump capacity as a share of the sections' summed maximum")
    parser.add_argument("--strategies", nargs="+", default=list(STRATEGIES), choices=STRATEGIES)
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--out")
    args = parser.parse_args()
    base = load_scenario(args.scenario)
    if args.smoke:
        base = smoke_scenario(base)
    scenario = with_capacity(base, args.share)
    steps = 3 if args.smoke else int(round(args.days * 86400.0 / scenario.sampling_s))
    results = {"scenario": args.scenario, "days": steps * scenario.sampling_s / 86400.0, "share": args.share, "horizon_steps": scenario.horizon_steps}
    results["strategies"] = {s: figures(scenario, s, steps) for s in args.strategies}
    write_results("supply_capacity", results, args.smoke, args.out)


if __name__ == "__main__":
    main()
