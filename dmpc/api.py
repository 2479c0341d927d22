"""The Python face of dmpc, for notebooks and scripts; the command line is a thin layer over it::

    import dmpc.api as dmpc
    scenario = dmpc.load_scenario("six_rooms")
    scenario.admm.rho = 50.0
    result = dmpc.run(scenario, "distributed", days=1, out="runs/rho50")
    result.kpis["discomfort_Kh"], result.timeseries["room1.air_temperature_K"]

Each function below says what it reads and writes; the docs' Python API page lists them all.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import datetime as dt
import json
import math
import multiprocessing
import os
import shutil
import signal
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from .coordinator.closed_loop import ProgressCallback, RunResult, run_closed_loop
from .coordinator.strategies import STRATEGIES
from .output.rundir import write_run_dir
from .output.kpis import compute_kpis
from .scenarios.schema import Scenario, load_scenario


@dataclass
class Run:
    """A finished run: KPIs, time series and where they were written."""

    result: RunResult
    kpis: dict
    out_dir: Path | None
    """The run directory written; None for a run without ``out``."""

    @property
    def timeseries(self) -> pd.DataFrame:
        return self.result.timeseries

    @property
    def iterations(self) -> pd.DataFrame:
        return self.result.iterations


def steps_for(scenario: Scenario, days: float | None, strategy: str | None = None, solves_here: bool | None = None) -> int:
    """The steps of a run of ``days`` (default: the scenario's duration), checked to fit in this
    machine's memory (:func:`dmpc.model.memory.check_fits`; its NLPs counted if ``solves_here``,
    default unless the strategy is rule-based) and its building to be one an integrator can follow
    (:func:`dmpc.model.plausible.check_building`)."""
    from .model.memory import check_fits
    from .model.plausible import check_building

    if days is None:
        steps = scenario.steps
    elif not math.isfinite(days * 86400.0 / scenario.sampling_s):
        raise ValueError(f"--days {days}: not a finite number of days")
    else:
        steps = int(round(days * 86400.0 / scenario.sampling_s))
        if steps < 1:
            raise ValueError(f"--days {days} is shorter than one sampling period ({scenario.sampling_s:g} s)")
    solves = strategy != "rule-based" if solves_here is None else solves_here
    check_fits(scenario, steps, solves=solves, steps_field="duration_days" if days is None else "--days")
    check_building(scenario)
    if scenario.plant.kind == "model" and (scenario.plant.building is not None or not scenario.plant.multipliers.nominal):
        from .plant.mismatch import plant_physics

        check_building(plant_physics(scenario).scenario)  # the building the plant simulates, when not the controllers' model
    return steps


def default_out_dir(scenario: Scenario, strategy: str) -> Path:
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{scenario.name}-{strategy}-{stamp}"


def needs_bus(scenario: Scenario) -> bool:
    """Whether the scenario's plant runs only in a process of its own, over the bus (an FMU, EnergyPlus):
    the in-process closed loop simulates the scenario's own model only."""
    return scenario.plant.kind != "model"


def run(
    scenario: Scenario | str | os.PathLike | None = None,
    strategy: str = "distributed",
    days: float | None = None,
    out: str | os.PathLike | None = None,
    progress: ProgressCallback | None = None,
    plots: bool = True,
    bus: bool | None = None,
) -> Run:
    """Run one strategy and, if ``out`` is given, write the run directory. ``bus`` True: over the bus
    (a plant process, the zone agents' processes for distributed and decentralized, the coordinator
    here), False: in this process; None (the default): over the bus where the plant needs it (:func:`needs_bus`)."""
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}; choose one of {', '.join(STRATEGIES)}")
    if bus or (bus is None and needs_bus(scenario)):
        return _run_over_the_bus(scenario, strategy, steps_for(scenario, days, strategy), out, progress, plots)
    result = run_closed_loop(scenario, strategy, steps_for(scenario, days, strategy), progress=progress)
    kpis = compute_kpis(result.timeseries, result.iterations, scenario, strategy, result.computation_s)
    out_dir = None
    if out is not None:
        out_dir = write_run_dir(out, scenario, strategy, result.timeseries, result.iterations, result.events, kpis, plots=plots)
    return Run(result, kpis, out_dir)


def _run_over_the_bus(scenario: Scenario, strategy: str, steps: int, out, progress, plots: bool) -> Run:
    """``dmpc run``'s processes (``dmpc.launcher``), the result read back from the run directory they
    wrote (a temporary one, removed after, without ``out``)."""
    from .coordinator.process import Settings
    from .launcher import run_distributed

    with tempfile.TemporaryDirectory(prefix=f"dmpc-{scenario.name}-{strategy}-") as scratch:
        out_dir = Path(out) if out is not None else Path(scratch)
        kpis = run_distributed(scenario, steps, out_dir, progress=progress, settings=Settings(strategy=strategy), plots=plots and out is not None)
        events_text = (out_dir / "events.jsonl").read_text(encoding="utf-8")
        result = RunResult(
            scenario,
            strategy,
            pd.read_csv(out_dir / "timeseries.csv"),
            pd.read_csv(out_dir / "iterations.csv"),
            [json.loads(line) for line in events_text.splitlines() if line.strip()],
            float(kpis["computation_s"]),
            None,  # the building's state is the plant process's (an FMU or EnergyPlus has none to report)
        )
    return Run(result, kpis, None if out is None else out_dir)


def excite(scenario: Scenario | str | os.PathLike, days: float, out: str | os.PathLike, seed: int = 0, command: str = "") -> Path:
    """``dmpc excite``: the identification experiment on the scenario's plant, its CSV written to
    ``out``. The built-in plant runs it in this process; any other runs it over the bus as the
    building's controller (strategy ``excite``), its run directory kept beside the CSV."""
    from .identify.excite import experiment_steps, run_dir_of, write_experiment, write_experiment_of_run

    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    if scenario.plant.kind == "model":
        return write_experiment(scenario, days, out, seed=seed, command=command)
    from .coordinator.process import Settings
    from .launcher import run_distributed

    steps = experiment_steps(scenario, days)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    run_dir = run_dir_of(out)
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_distributed(scenario, steps, run_dir, settings=Settings(strategy="excite", excitation_seed=seed), plots=False)
    return write_experiment_of_run(scenario, days, out, seed, run_dir, command=command)


LONGEST_FIRST = ("centralized", "distributed", "decentralized", "rule-based")
"""The strategies by their time per step, slowest first: the order parallel comparison runs start in."""


def _run_one(scenario: Scenario, strategy: str, days: float | None, out: Path, progress_for, plots: bool) -> Run:
    return run(scenario, strategy, days, out / strategy, progress=progress_for(strategy) if progress_for else None, plots=plots)


def _run_in_parallel(scenario: Scenario, strategies, days, out: Path, progress_for, plots: bool, jobs: int) -> dict[str, Run]:
    # spawn, not fork: a child starts from a clean interpreter, whatever threads this process runs
    context = multiprocessing.get_context("spawn")
    order = sorted(strategies, key=LONGEST_FIRST.index)
    pool = concurrent.futures.ProcessPoolExecutor(max_workers=min(jobs, len(order)), mp_context=context, initializer=_comparison_worker_signals)
    try:
        with _ctrl_c_held():  # the submits start the workers; they inherit the held Ctrl-C
            futures = {s: pool.submit(_run_one, scenario, s, days, out, progress_for, plots) for s in order}
        return {s: futures[s].result() for s in strategies}
    except KeyboardInterrupt:
        _stop_workers(pool)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


WORKER_STOP_S = 10.0
"""How long an interrupted comparison waits for a worker to end its run (a run over the bus writes its
run directory) before it kills it."""


@contextlib.contextmanager
def _ctrl_c_held():
    """SIGINT blocked in this thread while the pool starts its workers, released (and any Ctrl-C that
    came meanwhile delivered) after. A spawned worker inherits the block, so a Ctrl-C during its
    interpreter's start and its imports, before :func:`_comparison_worker_signals` runs, stays
    pending instead of raising a KeyboardInterrupt traceback out of the import."""
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _comparison_worker_signals() -> None:
    """In a comparison's worker: Ctrl-C, which a terminal sends the whole process group, is left to the
    parent (it stops the workers): ignored first, which drops one held since the worker started, then
    unblocked. SIGTERM interrupts the worker's run as it does ``dmpc run``'s."""
    from .interrupts import install

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    install((signal.SIGTERM,))


def _stop_workers(pool: concurrent.futures.ProcessPoolExecutor) -> None:
    """SIGTERM to every worker of ``pool``, SIGKILL to those still running ``WORKER_STOP_S`` later. The
    executor has no public way to stop calls that have started: its ``_processes`` are the workers."""
    import time

    workers = list((pool._processes or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for worker in workers:
        worker.terminate()
    deadline = time.monotonic() + WORKER_STOP_S
    for worker in workers:
        worker.join(timeout=max(deadline - time.monotonic(), 0.0))
        if worker.is_alive():
            worker.kill()
            worker.join()


PAPER_TABLE_1 = {
    # Table 1 of the paper (JModelica + IPOPT 3.13 + ma27, 8 vCPU, 5 days, San Francisco)
    "distributed": {"energy_kJ": 683668, "discomfort_Kh": 3.03, "computation_s": 20928, "time_ratio": 0.048},
    "decentralized": {"energy_kJ": 686558, "discomfort_Kh": 7.15, "computation_s": 13772, "time_ratio": 0.032},
    "centralized": {"energy_kJ": 818130, "discomfort_Kh": 6.18, "computation_s": 292213, "time_ratio": 0.676},
}


def _ratio(kpis_by_strategy: dict[str, dict], key: str, numerator: str, denominator: str) -> float | None:
    """``key`` of one strategy over another's; None when either is missing or the denominator is 0."""
    top, bottom = kpis_by_strategy.get(numerator, {}).get(key), kpis_by_strategy.get(denominator, {}).get(key)
    if top is None or bottom is None or bottom == 0:
        return None
    return float(top) / float(bottom)


def comparison_ratios(kpis_by_strategy: dict[str, dict]) -> dict[str, float | None]:
    """Ratios that carry across building models, where absolute kJ and K h do not: each MPC's energy
    against the rule-based baseline, decentralized discomfort against distributed, distributed
    against centralized (closed-loop cost and energy), and each strategy's computation against the
    simulated time. None where a strategy was not run (or the paper has no such figure)."""
    ratios: dict[str, float | None] = {}
    for mpc in ("distributed", "decentralized", "centralized"):
        ratios[f"energy {mpc} / rule-based"] = _ratio(kpis_by_strategy, "energy_kJ", mpc, "rule-based")
    ratios["discomfort decentralized / distributed"] = _ratio(kpis_by_strategy, "discomfort_Kh", "decentralized", "distributed")
    ratios["closed-loop cost distributed / centralized"] = _ratio(kpis_by_strategy, "closed_loop_cost", "distributed", "centralized")
    ratios["energy distributed / centralized"] = _ratio(kpis_by_strategy, "energy_kJ", "distributed", "centralized")
    for strategy in ("distributed", "decentralized", "centralized", "rule-based"):
        k = kpis_by_strategy.get(strategy)
        ratios[f"computation / simulated time, {strategy}"] = None if k is None else k.get("time_ratio")
    return ratios


def comparison_table(kpis_by_strategy: dict[str, dict], days: float) -> str:
    """The paper's Table 1 with our figures beside it, as Markdown."""
    lines = [
        f"# Strategy comparison ({days:g} days)",
        "",
        "| strategy | energy kJ | discomfort Kh | Kh per zone | closed-loop cost | CCA share of heat | CCA peak kg/s | computation s "
        "| s per step, median / p90 | time ratio | iterations mean | consensus MAE kg/s | solver failures |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for strategy, k in kpis_by_strategy.items():
        mae = "-" if k.get("consensus_mae") is None else f"{k['consensus_mae']:.4f}"
        share = "-" if k.get("cca_heat_share") is None else f"{k['cca_heat_share']:.0%}"
        peak = "-" if k.get("cca_peak_mass_flow_kg_s") is None else f"{k['cca_peak_mass_flow_kg_s']:.3f}"
        per_step = (
            "-" if k.get("computation_s_per_step_median") is None else f"{k['computation_s_per_step_median']:.2f} / {k['computation_s_per_step_p90']:.2f}"
        )
        lines.append(
            f"| {strategy} | {k['energy_kJ']:,.0f} | {k['discomfort_Kh']:.2f} | {k['discomfort_Kh_per_zone']:.2f} | {k['closed_loop_cost']:.2f} | "
            f"{share} | {peak} | {k['computation_s']:.1f} | {per_step} | {k['time_ratio']:.4f} | {k['iterations_mean']:.2f} | {mae} | {k['solver_failures']} |"
        )
    lines += metered_table(kpis_by_strategy)
    lines += [
        "",
        "The paper's Table 1 (5 days, San Francisco, JModelica + IPOPT/ma27 on 8 vCPU):",
        "",
        "| strategy | energy kJ | discomfort Kh | computation s | time ratio |",
        "|---|---|---|---|---|",
    ]
    for strategy, k in PAPER_TABLE_1.items():
        lines.append(f"| {strategy} | {k['energy_kJ']:,} | {k['discomfort_Kh']:.2f} | {k['computation_s']:,} | {k['time_ratio']:.3f} |")
    ours, paper = comparison_ratios(kpis_by_strategy), comparison_ratios(PAPER_TABLE_1)
    lines += [
        "",
        "Ratios that carry across models (ours against the paper's; '-': a strategy not run, or a figure the paper has no counterpart of):",
        "",
        "| ratio | ours | paper |",
        "|---|---|---|",
    ]
    for name, value in ours.items():
        lines.append(f"| {name} | {_format_ratio(value)} | {_format_ratio(paper.get(name))} |")
    return "\n".join(lines) + "\n"


def metered_table(kpis_by_strategy: dict[str, dict]) -> list[str]:
    """Markdown lines of the plant's own meters (an EnergyPlus plant's), kWh, a row per strategy and a
    column per meter, each MPC's against the rule-based baseline where it ran; none for a plant without meters."""
    meters = list(dict.fromkeys(m for k in kpis_by_strategy.values() for m in k.get("metered_energy_kWh") or {}))
    if not meters:
        return []
    baseline = kpis_by_strategy.get("rule-based", {}).get("metered_energy_kWh") or {}
    lines = ["", "Metered by the plant, kWh (in brackets: over the rule-based baseline's):", "", "| strategy | " + " | ".join(meters) + " |"]
    lines.append("|---|" + "---|" * len(meters))
    for strategy, k in kpis_by_strategy.items():
        metered = k.get("metered_energy_kWh") or {}
        cells = []
        for meter in meters:
            value, base = metered.get(meter), baseline.get(meter)
            share = f" ({value / base:.3g})" if value is not None and base and strategy != "rule-based" else ""
            cells.append("-" if value is None else f"{value:,.2f}{share}")
        lines.append(f"| {strategy} | " + " | ".join(cells) + " |")
    return lines


def _format_ratio(value: float | None) -> str:
    return "-" if value is None else f"{value:.3g}"


def compare(
    scenario: Scenario | str | os.PathLike | None = None,
    days: float | None = None,
    out: str | os.PathLike = "runs/compare",
    strategies: tuple[str, ...] = STRATEGIES,
    progress_for=None,
    plots: bool = True,
    jobs: int = 1,
) -> dict[str, Run]:
    """Run several strategies on one scenario and write comparison.md / comparison.json in ``out``.

    ``jobs`` > 1 runs that many strategies at once, each in its own process (single-threaded solvers:
    one core each), the slowest (centralized) first; the figures are each run's own, as with
    ``jobs=1``. ``progress_for`` must then be picklable (a class or ``functools.partial``, no lambda)."""
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    out = Path(out)
    if jobs > 1 and len(strategies) > 1:
        runs = _run_in_parallel(scenario, strategies, days, out, progress_for, plots, jobs)
    else:
        runs = {s: run(scenario, s, days, out / s, progress=progress_for(s) if progress_for else None, plots=plots) for s in strategies}
    kpis = {s: r.kpis for s, r in runs.items()}
    out.mkdir(parents=True, exist_ok=True)
    simulated_days = next(iter(kpis.values()))["simulated_s"] / 86400.0
    (out / "comparison.md").write_text(comparison_table(kpis, simulated_days), encoding="utf-8")
    (out / "comparison.json").write_text(
        json.dumps(
            {"ours": kpis, "paper_table_1": PAPER_TABLE_1, "ratios": {"ours": comparison_ratios(kpis), "paper": comparison_ratios(PAPER_TABLE_1)}},
            indent=2,
        ),
        encoding="utf-8",
    )
    return runs
