"""The run directory's figures (``plots/*.png``), drawn from the driver's ``timeseries`` frame.

Figures are built on matplotlib's Agg canvas directly (no pyplot, no display, no global state), so
plotting works headless and from any thread. The x axis is hours since the run start. Step means
(flows, heat, power, blinds, residuals) are drawn as stairs over their step; measured and
predicted air temperatures at the end of their step. Columns that are missing or all NaN leave
their curve out rather than fail.
"""

from __future__ import annotations

import io
import math
import os
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from dmpc.scenarios.schema import Scenario

from .atomic import write_bytes_atomic

KELVIN_OFFSET = 273.15
PLOT_FILES = (
    "temperatures.png",
    "mass_flows.png",
    "cca_consensus.png",
    "power.png",
    "blinds.png",
    "interzone_heat.png",
    "admm_residuals.png",
    "estimated_heat_gain.png",
    "overview.png",
)
"""Every file :func:`write_plots` writes."""


def write_plots(timeseries: pd.DataFrame, iterations: pd.DataFrame, scenario: Scenario, out_dir: str | os.PathLike, strategy: str) -> list[Path]:
    """Draw every figure of :data:`PLOT_FILES` into ``out_dir`` (created); return their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    run = _RunSeries(timeseries, scenario, strategy)
    drawers = {
        "temperatures.png": _temperatures,
        "mass_flows.png": _mass_flows,
        "cca_consensus.png": _cca_consensus,
        "power.png": _power,
        "blinds.png": _blinds,
        "interzone_heat.png": _interzone_heat,
        "admm_residuals.png": lambda run_series: _admm_residuals(run_series, iterations),
        "estimated_heat_gain.png": _estimated_heat_gain,
        "overview.png": _overview,
    }
    paths = []
    for name in PLOT_FILES:
        figure = drawers[name](run) if run.steps else _note_figure(run, name, "no steps were simulated")
        paths.append(_save(figure, out / name))
    return paths


class _RunSeries:
    """The frame's columns as float arrays, the step edges in hours, and per-room colours."""

    def __init__(self, timeseries: pd.DataFrame, scenario: Scenario, strategy: str):
        self.frame = timeseries
        self.scenario = scenario
        self.strategy = strategy
        self.rooms = scenario.room_ids
        self.circuits = [circuit.id for circuit in scenario.cca_circuits]
        self.steps = len(timeseries)
        if "time_s" in timeseries.columns:
            start_s = pd.to_numeric(timeseries["time_s"], errors="coerce").to_numpy(dtype=float)
        else:
            start_s = np.arange(self.steps) * scenario.sampling_s
        self.edges_h = np.append(start_s, start_s[-1] + scenario.sampling_s) / 3600.0 if self.steps else np.zeros(1)
        self.end_h = self.edges_h[1:]
        first_datetime = timeseries["datetime"].iloc[0] if self.steps and "datetime" in timeseries.columns else None
        self.start_label = str(first_datetime) if first_datetime is not None else scenario.start.isoformat()

    def values(self, column: str) -> np.ndarray:
        if column not in self.frame.columns:
            return np.full(self.steps, np.nan)
        return pd.to_numeric(self.frame[column], errors="coerce").to_numpy(dtype=float)

    def has(self, column: str) -> bool:
        return bool(np.isfinite(self.values(column)).any())

    def colour(self, room: str) -> str:
        return f"C{self.rooms.index(room) % 10}"

    def title(self, subject: str) -> str:
        return f"{self.strategy}: {subject} ({self.scenario.name}, start {self.start_label})"

    def summed_positive_heat_kW(self, column_suffix: str) -> np.ndarray:
        """Sum over rooms of the heat or power into the rooms, clipped at 0 as the energy KPI counts it."""
        total = np.zeros(self.steps)
        for room in self.rooms:
            total += np.nan_to_num(np.clip(self.values(f"{room}.{column_suffix}"), 0.0, None))
        return total / 1000.0


MARGINS_IN = {"left": 0.85, "right": 0.85, "bottom": 0.5, "top": 0.8, "row_gap": 0.3, "col_gap": 0.85}
"""Fixed margins and gaps around the axes, inches: room for tick labels, axis labels (a twin axis's on
the right) and the title. A layout engine would work them out again for every figure, which is
slow, and every figure here has the same furniture."""


def _new_figure(rows: int, cols: int = 1, width: float = 11.0, row_height: float = 2.6) -> tuple[Figure, np.ndarray]:
    height = max(3.0, row_height * rows + 0.8)
    figure = Figure(figsize=(width, height))
    FigureCanvasAgg(figure)
    m = MARGINS_IN
    axes_height = (height - m["top"] - m["bottom"] - (rows - 1) * m["row_gap"]) / rows
    axes_width = (width - m["left"] - m["right"] - (cols - 1) * m["col_gap"]) / cols
    figure.subplots_adjust(
        left=m["left"] / width,
        right=1.0 - m["right"] / width,
        bottom=m["bottom"] / height,
        top=1.0 - m["top"] / height,
        hspace=m["row_gap"] / axes_height,
        wspace=m["col_gap"] / axes_width,
    )
    axes = figure.subplots(rows, cols, sharex=True, squeeze=False)
    for ax in axes[-1]:
        ax.set_xlabel("time since start, h")
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
    return figure, axes


def _room_grid(run: _RunSeries, subject: str) -> tuple[Figure, list]:
    cols = min(3, len(run.rooms))
    rows = math.ceil(len(run.rooms) / cols)
    figure, axes = _new_figure(rows, cols, width=4.2 * cols + 1.0, row_height=2.8)
    figure.suptitle(run.title(subject))
    for unused in range(len(run.rooms), rows * cols):
        row, col = divmod(unused, cols)
        axes[row, col].set_visible(False)
        above_unused = axes[row - 1, col]
        above_unused.xaxis.set_tick_params(labelbottom=True)
        above_unused.set_xlabel("time since start, h")
    return figure, list(axes.flat[: len(run.rooms)])


def _stairs(ax, run: _RunSeries, values: np.ndarray, **style) -> None:
    """Step means as stairs over their steps, without the drop to zero at both ends."""
    if np.isfinite(values).any():
        ax.stairs(values, run.edges_h, baseline=None, **style)


def _comfort_band(ax, run: _RunSeries, room: str, label: str | None = "comfort band") -> None:
    lower = run.values(f"{room}.comfort_lower_K") - KELVIN_OFFSET
    upper = run.values(f"{room}.comfort_upper_K") - KELVIN_OFFSET
    if np.isfinite(lower).any() or np.isfinite(upper).any():
        ax.fill_between(
            run.edges_h, np.append(lower, lower[-1]), np.append(upper, upper[-1]), step="post", color="tab:green", alpha=0.15, linewidth=0, label=label
        )


def _air_temperature(ax, run: _RunSeries, room: str, **style) -> None:
    measured = run.values(f"{room}.air_temperature_K") - KELVIN_OFFSET
    if np.isfinite(measured).any():
        ax.plot(run.end_h, measured, marker="o" if run.steps < 30 else None, markersize=3, **style)


def _legend(ax, **options) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize="small", **options)


def _note(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.4")


def _note_figure(run: _RunSeries, name: str, text: str) -> Figure:
    figure, axes = _new_figure(1, row_height=2.0)
    figure.suptitle(run.title(Path(name).stem.replace("_", " ")))
    axes[0, 0].set_xticks([])
    axes[0, 0].set_yticks([])
    _note(axes[0, 0], text)
    return figure


def _save(figure: Figure, path: Path) -> Path:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110)
    write_bytes_atomic(path, buffer.getvalue())
    return path


def _temperatures(run: _RunSeries) -> Figure:
    figure, axes = _room_grid(run, "room air temperature in its comfort band")
    for ax, room in zip(axes, run.rooms):
        _comfort_band(ax, run, room)
        _air_temperature(ax, run, room, color=run.colour(room), label="measured")
        predicted = run.values(f"{room}.predicted_air_temperature_K") - KELVIN_OFFSET
        if np.isfinite(predicted).any():
            ax.plot(run.end_h, predicted, linestyle="--", color="0.3", linewidth=0.9, label="predicted")
        discomfort = np.nansum(run.values(f"{room}.discomfort_Kh"))
        ax.set_title(f"{room}: discomfort {discomfort:.2f} K h", fontsize="medium")
        ax.set_ylabel("air temperature, °C")
        _legend(ax, loc="best")
    return figure


def _estimated_heat_gain(run: _RunSeries) -> Figure:
    """What each room's controller believes its model misses: the estimated unmeasured heat gain on its air."""
    if not any(run.has(f"{room}.estimated_heat_gain_W") for room in run.rooms):
        return _note_figure(run, "estimated_heat_gain.png", 'no heat gain estimated: [estimator] disturbance_model = "none"')
    figure, axes = _new_figure(1)
    ax = axes[0, 0]
    for room in run.rooms:
        ax.plot(run.end_h, run.values(f"{room}.estimated_heat_gain_W"), color=run.colour(room), linewidth=1.0, label=room)
    ax.axhline(0.0, color="0.5", linewidth=0.6)
    ax.set_title(run.title("estimated unmeasured heat gain on each room's air (what the model misses)"), fontsize="medium")
    ax.set_ylabel("heat gain, W")
    _legend(ax, loc="best", ncol=min(len(run.rooms), 6))
    return figure


def _cca_flows(ax, run: _RunSeries, local_copies: bool) -> bool:
    """Applied global CCA flow per circuit and, if asked, the rooms' local copies; True if any local copy."""
    for circuit in run.circuits:
        _stairs(ax, run, run.values(f"{circuit}.cca_global_mass_flow_kg_s"), color="black", linewidth=2.0, zorder=3, label=f"{circuit} global (applied)")
    any_local = False
    for room in run.rooms:
        local = run.values(f"{room}.cca_local_mass_flow_kg_s")
        if local_copies and np.isfinite(local).any():
            any_local = True
            _stairs(ax, run, local, color=run.colour(room), linestyle="--", linewidth=1.0, label=f"{room} local")
    ax.set_ylabel("CCA mass flow, kg/s")
    return any_local


def _mass_flows(run: _RunSeries) -> Figure:
    figure, axes = _new_figure(2)
    figure.suptitle(run.title("water mass flows"))
    convector_ax, cca_ax = axes[:, 0]
    for room in run.rooms:
        _stairs(convector_ax, run, run.values(f"{room}.convector_mass_flow_kg_s"), color=run.colour(room), label=room)
    convector_ax.set_ylabel("convector mass flow, kg/s")
    convector_ax.set_title("convectors", fontsize="medium")
    _legend(convector_ax, ncol=min(6, len(run.rooms)), loc="upper right")
    _cca_flows(cca_ax, run, local_copies=True)
    cca_ax.set_title("concrete core activation: applied global flow and the rooms' local copies", fontsize="medium")
    _legend(cca_ax, ncol=4, loc="upper right")
    return figure


def _cca_consensus(run: _RunSeries) -> Figure:
    figure, axes = _new_figure(2)
    figure.suptitle(run.title("CCA consensus, global vs local copies"))
    flows_ax, difference_ax = axes[:, 0]
    any_local = _cca_flows(flows_ax, run, local_copies=True)
    _legend(flows_ax, ncol=4, loc="upper right")
    difference_ax.axhline(0.0, color="black", linewidth=0.8)
    difference_ax.set_ylabel("local - global, kg/s")
    if not any_local:
        _note(difference_ax, f"no local CCA copies: strategy {run.strategy} has none")
        return figure
    for room in run.rooms:
        circuit = run.scenario.circuit_of(room)
        if circuit is None:
            continue
        difference = run.values(f"{room}.cca_local_mass_flow_kg_s") - run.values(f"{circuit.id}.cca_global_mass_flow_kg_s")
        _stairs(difference_ax, run, difference, color=run.colour(room), label=room)
    _legend(difference_ax, ncol=min(6, len(run.rooms)), loc="upper right")
    return figure


def _heating_power(ax, run: _RunSeries) -> None:
    """Heating power of all rooms stacked by source: CCA, convectors, lighting (kW)."""
    baseline = np.zeros(run.steps)
    for suffix, label, colour in (
        ("heat_cca_W", "CCA", "tab:orange"),
        ("heat_convector_W", "convectors", "tab:red"),
        ("light_power_W", "lighting (electric)", "gold"),
    ):
        power = run.summed_positive_heat_kW(suffix)
        ax.stairs(baseline + power, run.edges_h, baseline=baseline, fill=True, color=colour, alpha=0.8, label=label)
        baseline = baseline + power
    ax.set_ylabel("heating power, kW")


def _outdoor_temperature(ax, run: _RunSeries) -> None:
    _stairs(ax, run, run.values("outdoor_temperature_K") - KELVIN_OFFSET, color="tab:blue", label="outdoor temperature")
    ax.set_ylabel("outdoor temperature, °C")


def _power(run: _RunSeries) -> Figure:
    figure, axes = _new_figure(1, row_height=4.5)
    figure.suptitle(run.title("heating power by source, all rooms"))
    power_ax = axes[0, 0]
    _heating_power(power_ax, run)
    outdoor_ax = power_ax.twinx()
    _outdoor_temperature(outdoor_ax, run)
    handles, labels = power_ax.get_legend_handles_labels()
    outdoor_handles, outdoor_labels = outdoor_ax.get_legend_handles_labels()
    power_ax.legend(handles + outdoor_handles, labels + outdoor_labels, fontsize="small", loc="upper right")
    return figure


def _blinds(run: _RunSeries) -> Figure:
    figure, axes = _new_figure(3)
    figure.suptitle(run.title("blinds and facade irradiance"))
    irradiance_ax, position_ax, slat_ax = axes[:, 0]
    for room in run.rooms:
        style = {"color": run.colour(room), "label": room}
        _stairs(irradiance_ax, run, run.values(f"{room}.facade_irradiance_W_m2"), **style)
        _stairs(position_ax, run, run.values(f"{room}.blind_position"), **style)
        _stairs(slat_ax, run, run.values(f"{room}.slat_angle_deg"), **style)
    irradiance_ax.set_ylabel("facade irradiance, W/m²")
    position_ax.set_ylabel("blind position (0 open, 1 closed), -")
    position_ax.set_ylim(-0.05, 1.05)
    slat_ax.set_ylabel("slat angle, deg")
    _legend(irradiance_ax, ncol=min(6, len(run.rooms)), loc="upper right")
    return figure


def _interzone_heat(run: _RunSeries) -> Figure:
    figure, axes = _room_grid(run, "heat from neighbouring rooms: inner walls vs open doors")
    for ax, room in zip(axes, run.rooms):
        walls = run.values(f"{room}.heat_walls_W")
        doors = run.values(f"{room}.heat_doors_W")
        ax.axhline(0.0, color="black", linewidth=0.6)
        _stairs(ax, run, walls, color="tab:brown", label=f"walls (mean |q| {_mean_magnitude(walls):.0f} W)")
        _stairs(ax, run, doors, color="tab:purple", label=f"doors (mean |q| {_mean_magnitude(doors):.0f} W)")
        ax.set_title(room, fontsize="medium")
        ax.set_ylabel("heat into room, W")
        _legend(ax, loc="best")
    return figure


def _mean_magnitude(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(np.mean(np.abs(finite))) if finite.size else 0.0


def _admm_residuals(run: _RunSeries, iterations: pd.DataFrame) -> Figure:
    residual_columns = ("primal_residual", "dual_residual", "nash_residual")
    if run.strategy != "distributed" or not any(run.has(column) for column in residual_columns):
        return _note_figure(run, "admm_residuals.png", f"no ADMM residuals: strategy {run.strategy} does not iterate on a consensus")
    admm = run.scenario.admm
    figure, axes = _new_figure(4)
    figure.suptitle(run.title("ADMM iterations and residuals per step (last iteration)"))
    iterations_ax = axes[0, 0]
    _stairs(iterations_ax, run, run.values("iterations"), color="black", label="iterations")
    iterations_ax.axhline(admm.max_iterations, color="tab:red", linestyle="--", label=f"cap K = {admm.max_iterations}")
    failed_steps = _steps_with_solver_failures(iterations)
    if failed_steps.size:
        failed = np.isin(run.values("step"), failed_steps)
        step_middle_h = (run.edges_h[:-1] + run.edges_h[1:]) / 2.0
        iterations_ax.plot(step_middle_h[failed], run.values("iterations")[failed], linestyle="none", marker="x", color="tab:red", label="a zone solve failed")
    iterations_ax.set_ylabel("iterations, -")
    iterations_ax.set_ylim(0, admm.max_iterations + 1)
    _legend(iterations_ax, loc="upper right")
    for ax, column, threshold, label, unit in (
        (axes[1, 0], "primal_residual", admm.primal_threshold, "primal residual (Eq. 12)", "kg/s"),
        (axes[2, 0], "dual_residual", admm.dual_threshold, "dual residual (Eq. 13)", "kg/s"),
        (axes[3, 0], "nash_residual", admm.nash_threshold, "Nash residual (Eq. 1)", "K"),
    ):
        values = run.values(column)
        _stairs(ax, run, values, color="tab:blue", label=label)
        ax.axhline(threshold, color="tab:red", linestyle="--", label=f"threshold {threshold:g} {unit}")
        if (values[np.isfinite(values)] > 0).any():
            ax.set_yscale("log")
        ax.set_ylabel(f"{column.split('_')[0]}, {unit}")
        _legend(ax, loc="upper right")
    return figure


def _steps_with_solver_failures(iterations: pd.DataFrame) -> np.ndarray:
    if iterations.empty or not {"step", "success"} <= set(iterations.columns):
        return np.empty(0)
    failed = iterations.loc[~iterations["success"].astype(bool), "step"]
    return pd.to_numeric(failed, errors="coerce").dropna().unique()


def _overview(run: _RunSeries) -> Figure:
    figure, axes = _new_figure(4, row_height=2.5)
    figure.suptitle(run.title("overview"))
    weather_ax, temperature_ax, flow_ax, power_ax = axes[:, 0]

    _outdoor_temperature(weather_ax, run)
    irradiance_ax = weather_ax.twinx()
    for room in run.rooms:
        _stairs(irradiance_ax, run, run.values(f"{room}.facade_irradiance_W_m2"), color=run.colour(room), linewidth=0.7, alpha=0.7)
    irradiance_ax.set_ylabel("facade irradiance, W/m²")
    weather_ax.set_title("weather (irradiance per facade in the room colours)", fontsize="medium")

    shaded_bands: list[tuple[np.ndarray, np.ndarray]] = []
    for room in run.rooms:
        band = (run.values(f"{room}.comfort_lower_K"), run.values(f"{room}.comfort_upper_K"))
        if not any(np.array_equal(band[0], lower, equal_nan=True) and np.array_equal(band[1], upper, equal_nan=True) for lower, upper in shaded_bands):
            _comfort_band(temperature_ax, run, room, label="comfort band" if not shaded_bands else None)
            shaded_bands.append(band)
        _air_temperature(temperature_ax, run, room, color=run.colour(room), linewidth=1.0, label=room)
    temperature_ax.set_ylabel("air temperature, °C")
    _legend(temperature_ax, ncol=min(7, len(run.rooms) + 1), loc="upper right")

    _cca_flows(flow_ax, run, local_copies=False)
    for room in run.rooms:
        _stairs(flow_ax, run, run.values(f"{room}.convector_mass_flow_kg_s"), color=run.colour(room), linewidth=0.9, label=f"{room} convector")
    flow_ax.set_ylabel("mass flow, kg/s")
    flow_ax.set_title("CCA supply (black) and convectors", fontsize="medium")
    _legend(flow_ax, ncol=4, loc="upper right")

    _heating_power(power_ax, run)
    _legend(power_ax, ncol=3, loc="upper right")
    return figure
