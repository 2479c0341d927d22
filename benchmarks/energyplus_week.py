"""The EnergyPlus small office against its own control (prints figures; a script, not a test).

    .venv/bin/python benchmarks/energyplus_week.py --work runs/eplus-week         # a January week, every case
    .venv/bin/python benchmarks/energyplus_week.py --work runs/eplus-week --centralized-days 2
    .venv/bin/python benchmarks/energyplus_week.py --smoke                          # a minute: four steps, two cases

The ASHRAE 90.1-2019 small office of the EnergyPlus wheel (scenarios/examples/small_office_energyplus.toml)
in a January week in Chicago, run by:
- ``native``: the IDF's own thermostat schedules and packaged heat pumps (``small_office_energyplus_native.toml``:
  nothing of dmpc's is applied);
- each of dmpc's four strategies on the example's RC models sized from the IDF (``dmpc run``);
- ``identified``: distributed MPC on models identified by ``dmpc identify`` from three days of
  ``dmpc excite`` on the same EnergyPlus building in the week before;
- ``gains`` (with ``--gains``): distributed MPC on the example's models with the IDF's hourly
  internal gains in their schedule (``small_office_energyplus_gains.toml``).

Every case is judged the same way: discomfort from EnergyPlus's zone air against the IDF's own
thermostat band, energy from EnergyPlus's meters. Centralized MPC's one NLP takes far longer per
step than the others; ``--centralized-days`` runs it shorter, and every case is then also reported
over that common first period (from its record's metered energy per step and its timeseries), so
the comparison stays like with like. ``--work`` keeps every run directory; a case whose run
directory already holds a ``kpis.json`` of the same length is read, not run again. The figures go
to ``benchmarks/results/energyplus_week.json``, stamped (benchmarks/provenance.py).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
from provenance import code_version, smoke_scenario_file, write_results

from dmpc.scenarios.schema import SCENARIO_DIR

OFFICE = SCENARIO_DIR / "examples" / "small_office_energyplus.toml"
NATIVE = SCENARIO_DIR / "examples" / "small_office_energyplus_native.toml"
GAINS = SCENARIO_DIR / "examples" / "small_office_energyplus_gains.toml"
STRATEGIES = ("rule-based", "decentralized", "distributed", "centralized")
HVAC_METERS = ("Electricity:HVAC", "NaturalGas:HVAC")
"""The meters whose sum is a case's HVAC energy (heat pumps, supplementary gas coils, fans)."""


def dmpc(*args: str) -> None:
    """``dmpc ARGS`` in a child process, its output passed through; a failure stops the benchmark."""
    subprocess.run([sys.executable, "-P", "-m", "dmpc.cli", *args], check=True)  # -P: the installed dmpc, not a checkout in the working directory


def run_case(out: Path, scenario: Path, strategy: str, days: float) -> Path:
    """``dmpc run`` of one case into ``out``, unless ``out`` already holds a finished run of ``days``."""
    kpis = out / "kpis.json"
    if kpis.exists() and abs(json.loads(kpis.read_text())["simulated_s"] - days * 86400.0) < 1.0:
        print(f"{out.name}: the run in {out} reused", flush=True)
        return out
    dmpc("run", str(scenario), "--strategy", strategy, "--days", f"{days:g}", "--out", str(out), "--no-plots")
    return out


def identified_scenario(work: Path, days_before: int = 7, excite_days: float = 3.0) -> Path:
    """Excite the office's EnergyPlus building ``days_before`` days before the run, fit its zones; the fitted scenario."""
    from dmpc.scenarios.schema import load_scenario

    fitted = work / "small_office_identified.toml"
    if fitted.exists():
        print(f"identified: the fit in {fitted} reused", flush=True)
        return fitted
    office = load_scenario(OFFICE)
    start = office.start - pd.Timedelta(days=days_before)
    before = work / "excite.toml"
    # the experiment's band stays under the heating setpoint the units follow (23.8 C): heat asked for above it would not be delivered
    before.write_text(
        f'extends = "{OFFICE}"\nname = "small_office_energyplus_excite"\nstart = {start.isoformat()}\nduration_days = {excite_days:g}\n'
        f"[comfort]\nunoccupied_upper_K = {office.comfort.occupied_upper_K}\n",
        encoding="utf-8",
    )
    data = work / "excite.csv"
    dmpc("excite", str(before), "--days", f"{excite_days:g}", "--out", str(data))
    dmpc("identify", str(OFFICE), str(data), "--out", str(fitted), "--report", str(work / "identify.json"))
    return fitted


def metered_kWh(run_dir: Path, steps: int) -> dict[str, float]:
    """Each meter's energy over the run's first ``steps`` steps, kWh, from the plant's measurements in the record."""
    from dmpc.records.record import read_record

    record = read_record(run_dir)
    totals: dict[str, float] = {}
    for recorded in record.recorded_messages:
        message = recorded.message
        if type(message).__name__ == "PlantMeasurement" and message.step < steps:
            for name, joules in message.meters_J.items():
                totals[name] = totals.get(name, 0.0) + joules / 3.6e6
    return totals


def figures(run_dir: Path, steps: int, rooms: list[str]) -> dict:
    """A case's energy and discomfort over its first ``steps`` steps."""
    timeseries = pd.read_csv(run_dir / "timeseries.csv").iloc[:steps]
    meters = metered_kWh(run_dir, steps)
    by_zone = {r: float(timeseries[f"{r}.discomfort_Kh"].sum()) for r in rooms}
    return {
        "steps": int(len(timeseries)),
        "metered_kWh": {k: round(v, 3) for k, v in meters.items()},
        "hvac_kWh": round(sum(meters.get(m, 0.0) for m in HVAC_METERS), 3),
        "delivered_heat_kWh": round(float(sum(timeseries[f"{r}.heat_convector_W"].sum() for r in rooms)) * 900.0 / 3.6e6, 3),
        "discomfort_Kh_by_zone": {r: round(v, 3) for r, v in by_zone.items()},
        "discomfort_Kh_per_zone": round(float(np.mean(list(by_zone.values()))), 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--days", type=float, default=7.0, help="simulated days of each case (default 7, the example's week)")
    parser.add_argument("--centralized-days", type=float, default=None, help="days of the centralized case (default --days)")
    parser.add_argument("--strategies", default=",".join(STRATEGIES), help=f"comma-separated subset of {','.join(STRATEGIES)}")
    parser.add_argument("--no-identified", action="store_true", help="leave out the case on identified models")
    parser.add_argument("--gains", action="store_true", help="add the case of distributed MPC with the IDF's hourly internal gains in the schedule")
    parser.add_argument("--work", default=None, help="keep the run directories here, and reuse finished ones (default: a temporary directory)")
    parser.add_argument("--smoke", action="store_true", help="four steps: the native control and distributed MPC only")
    parser.add_argument("--out", default=None, help="write the results here (default: benchmarks/results/energyplus_week.json)")
    args = parser.parse_args()
    strategies = [s.strip() for s in args.strategies.split(",") if s.strip()]
    if args.smoke:
        args.days, strategies, args.no_identified = 4 * 900.0 / 86400.0, ["distributed"], True
    unknown = sorted(set(strategies) - set(STRATEGIES))
    if unknown:
        parser.error(f"unknown strategy: {', '.join(unknown)}")
    from dmpc.scenarios.schema import load_scenario

    office = load_scenario(OFFICE)
    rooms = list(office.room_ids)
    centralized_days = args.centralized_days or args.days
    version = code_version()
    with tempfile.TemporaryDirectory() as scratch:
        work = Path(args.work or scratch).resolve()
        work.mkdir(parents=True, exist_ok=True)
        print(f"code {version}; {args.days:g} days (centralized {centralized_days:g}); work in {work}", flush=True)

        def for_run(path: Path) -> Path:
            """The scenario file a case runs: ``path``, or a copy with an 8-step horizon for a smoke run."""
            return Path(smoke_scenario_file(str(path), work)) if args.smoke else path

        office_file, native_file = for_run(OFFICE), for_run(NATIVE)
        cases = {"native": run_case(work / "native", native_file, "rule-based", args.days)}
        for strategy in strategies:
            days = centralized_days if strategy == "centralized" else args.days
            cases[strategy] = run_case(work / strategy, office_file, strategy, days)
        if not args.no_identified:
            cases["identified"] = run_case(work / "identified-distributed", identified_scenario(work), "distributed", args.days)
        if args.gains:
            cases["gains"] = run_case(work / "gains-distributed", for_run(GAINS), "distributed", args.days)
        kpis = {name: json.loads((run_dir / "kpis.json").read_text()) for name, run_dir in cases.items()}
        common_steps = min(k["steps"] for k in kpis.values())
        rows = {}
        for name, run_dir in cases.items():
            k = kpis[name]
            rows[name] = {
                "days": k["simulated_s"] / 86400.0,
                "whole_run": figures(run_dir, k["steps"], rooms),
                "common_period": figures(run_dir, common_steps, rooms),
                "computation_s": round(k["computation_s"], 1),
                "computation_s_per_step_median": k.get("computation_s_per_step_median"),
                "solver_failures": k["solver_failures"],
                "iterations_mean": k["iterations_mean"],
            }
        native = rows["native"]
        for name, row in rows.items():
            for period in ("whole_run", "common_period"):
                base = native[period]["hvac_kWh"] if native[period]["steps"] == row[period]["steps"] else None
                row[period]["hvac_vs_native"] = None if not base else round(row[period]["hvac_kWh"] / base - 1.0, 4)
            w, c = row["whole_run"], row["common_period"]

            def versus(x):
                return "n/a" if x is None else f"{100 * x:+.1f} %"

            print(
                f"{name:13s} {row['days']:4.1f} d  HVAC {w['hvac_kWh']:8.1f} kWh ({versus(w['hvac_vs_native'])} on native), "
                f"{w['discomfort_Kh_per_zone']:7.3f} K h/zone | first {c['steps']} steps: HVAC {c['hvac_kWh']:8.1f} kWh "
                f"({versus(c['hvac_vs_native'])}), {c['discomfort_Kh_per_zone']:7.3f} K h/zone",
                flush=True,
            )
        record = {
            "scenario": str(OFFICE.relative_to(SCENARIO_DIR.parent)),
            "days": args.days,
            "centralized_days": centralized_days,
            "common_steps": common_steps,
            "hvac_meters": list(HVAC_METERS),
            "rows": rows,
        }
        write_results("energyplus_week", record, args.smoke, args.out)


if __name__ == "__main__":
    main()
