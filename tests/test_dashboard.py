"""The dashboard (``dmpc dashboard``, ``dmpc run --dashboard``; dmpc/dashboard/).

Fast tests: the fold of bus messages into what the page shows (zone statuses, events, a step's
summary), the pages' drop-oldest queues and the bus callbacks that only copy, the package data a
wheel must carry, the run's processes importing none of it, and a 96-zone building's page in
headless Chromium (synthetic steps, served in this process).

Multi-process tests (one module fixture: two real three-step runs side by side, one with
``dmpc run --dashboard`` plus a second dashboard whose page never reads, one without): the live
page in headless Chromium updates without a reload and ends showing the rooms and the step counter
of the run's own timeseries.csv; the two runs take the same iterations and reach the same figures;
the page opens the finished run directory, a run directory without a record, and the record, and
its time slider steps back.

Screenshots: set DMPC_DASHBOARD_SCREENSHOTS=DIR to keep them (the documentation's are docs/dashboard.png
and docs/dashboard-96-zones.png, made so).
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from browser import CHROMIUM, Chromium
from processes import processes_mentioning

from dmpc.dashboard.hub import Hub
from dmpc.dashboard.view import RunView, run_info
from dmpc.messages import (
    CoordinatorIteration,
    PlantForecast,
    PlantMeasurement,
    PlantTrigger,
    RoomMeasurement,
    StepStart,
    ZoneCca,
    ZoneTemperature,
    new_incarnation,
)
from dmpc.model.physics import INPUT_NAMES
from dmpc.scenarios import SCENARIO_DIR, load_scenario

ROOT = Path(__file__).resolve().parents[1]
DMPC = str(Path(sys.executable).parent / "dmpc")
SCREENSHOTS = os.environ.get("DMPC_DASHBOARD_SCREENSHOTS")
needs_chromium = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian's chromium (apt-get install chromium; .ci/run installs it)")
INCARNATION = new_incarnation()


def keep_screenshot(shot: Path, name: str) -> None:
    if SCREENSHOTS:
        Path(SCREENSHOTS).mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, Path(SCREENSHOTS) / name)


# -- synthetic messages ------------------------------------------------------------------------
def measurement(scenario, step: int, air_K: dict[str, float], fallback: set[str] = frozenset()) -> PlantMeasurement:
    rooms = {
        rid: RoomMeasurement(
            air_temperature_K=air_K[rid],
            state_K=np.array([air_K[rid]]),
            applied_inputs={name: 0.01 * (i + 1) for i, name in enumerate(INPUT_NAMES)},
            disturbances={"outdoor_temperature_K": 273.15},
            heat_flows_W={},
            kpi_increments={"discomfort_Kh": 0.1 if air_K[rid] < 293.0 else 0.0, "fallback": float(rid in fallback), "coordinator_absent": 0.0},
        )
        for rid in scenario.room_ids
    }
    return PlantMeasurement(sender="plant", incarnation=INCARNATION, step=step, iteration=0, simulated_time_s=(step + 1) * scenario.sampling_s, rooms=rooms)


def feed_step(view: RunView, scenario, step: int, air_K: dict[str, float], fallback: set[str] = frozenset(), missing: tuple[str, ...] = ()) -> None:
    """One step of messages as a run publishes them: start, forecasts, one iteration, trigger, measurement."""
    N, dc = scenario.horizon_steps, scenario.collocation_points
    agents = [z for z in scenario.room_ids if z not in fallback]
    circuits = {c.id: np.full(N, 0.02) for c in scenario.cca_circuits}
    view.absorb(
        StepStart(
            sender="coordinator",
            incarnation=INCARNATION,
            step=step,
            iteration=0,
            simulated_time_s=step * scenario.sampling_s,
            iteration_budget=7,
            deadline_s=60.0,
            participants=agents,
            global_cca_kg_s=circuits,
        ),
        time.time(),
    )
    for zone in agents:
        view.absorb(
            PlantForecast(
                sender="plant",
                incarnation=INCARNATION,
                step=step,
                iteration=0,
                zone_id=zone,
                start_time_s=0.0,
                sampling_s=scenario.sampling_s,
                series={"comfort_lower_K": np.full(N, 293.15), "comfort_upper_K": np.full(N, 297.15)},
            )
        )
        view.absorb(
            ZoneTemperature(
                sender=zone,
                incarnation=INCARNATION,
                step=step,
                iteration=1,
                zone_id=zone,
                initial_K=air_K[zone],
                trajectory_K=np.full((N, dc), 294.0),
                heat_gain_W=-120.04,
            )
        )
        circuit = scenario.circuit_of(zone)
        view.absorb(
            ZoneCca(
                sender=zone,
                incarnation=INCARNATION,
                step=step,
                iteration=1,
                zone_id=zone,
                circuit_id=circuit.id,
                mass_flow_kg_s=np.full(N, 0.021),
                objective=1.0,
                solve_time_s=0.1,
                solver_status="Solve_Succeeded",
                solver_success=True,
                solver_iterations=12,
            )
        )
    view.absorb(
        CoordinatorIteration(
            sender="coordinator",
            incarnation=INCARNATION,
            step=step,
            iteration=1,
            global_cca_kg_s=circuits,
            duals={z: np.zeros(N) for z in agents if z not in missing},
            primal_residual_kg_s=1e-4,
            dual_residual_kg_s=2e-4,
            nash_residual_K=0.05,
            status="converged",
            next_iteration=1,
            missing_zones=list(missing),
        ),
        time.time(),
    )
    view.absorb(
        PlantTrigger(
            sender="coordinator",
            incarnation=INCARNATION,
            step=step,
            iteration=1,
            zone_inputs={},
            cca_mass_flow_kg_s={c: 0.02 for c in circuits},
            fallback_zones=sorted(fallback),
        ),
        time.time(),
    )
    view.absorb(measurement(scenario, step, air_K, fallback), time.time())


# -- the fold ------------------------------------------------------------------------------------
def test_the_view_folds_a_step_its_zones_and_events_as_the_page_shows_them():
    scenario = load_scenario("six_rooms")
    view = RunView(run_info(scenario, "live", "dmpc/six_rooms/t", None, 3))
    zones = scenario.room_ids
    for zone in zones:
        view.liveliness("zone_alive", zone, INCARNATION, True, time.time())
    assert {view.zones[z].status for z in zones} == {"fallback"}, "alive but not admitted yet"
    air = {z: 294.0 for z in zones} | {"room2": 292.0}
    feed_step(view, scenario, 0, air, missing=("room3",))
    update = view.take_update()
    (summary,) = update.steps
    assert summary.step == 0 and summary.iterations == 1 and summary.air_K[zones.index("room2")] == 292.0
    assert summary.lower_K == [293.15] * 6 and summary.upper_K == [297.15] * 6, "the band is each zone's forecast"
    assert summary.cca_global_kg_s == {"floor": 0.02} and summary.discomfort_Kh[zones.index("room2")] == 0.1
    assert view.zones["room3"].status == "timed_out" and view.zones["room1"].status == "mpc"
    assert [(e.event, e.zone) for e in update.events if e.event == "zone_timed_out"] == [("zone_timed_out", "room3")]
    assert view.live.predicted_K["room1"] == [294.0] * scenario.horizon_steps and view.live.cca_local_kg_s["room1"][0] == 0.021
    assert view.live.heat_gain_W["room1"] == -120.0, "what the zone's estimator believes its model misses"
    assert [(d.step, d.iteration, d.status) for d in update.finished] == [(0, 1, "converged")], "a step's last detail, whatever the live rate"
    assert view.take_update() is None, "nothing new, no update"

    view.liveliness("zone_alive", "room4", INCARNATION, False, time.time())
    assert view.zones["room4"].status == "left"
    view.liveliness("zone_alive", "room4", new_incarnation(), True, time.time())
    assert view.zones["room4"].status == "rejoined"
    feed_step(view, scenario, 1, air, fallback={"room4"})
    update = view.take_update()
    assert view.zones["room4"].status == "fallback" and update.steps[0].fallback[zones.index("room4")] is True
    assert [e.event for e in update.events] == ["zone_left", "zone_rejoined", "fallback"]
    feed_step(view, scenario, 2, air, fallback={"room4"})
    assert [e.event for e in view.take_update().events] == [], "a room that stays under fallback is no news"
    assert view.tally().steps == 3 and view.tally().fallback_steps_by_room[zones.index("room4")] == 2
    assert view.snapshot().steps == [view.steps[0], view.steps[1], view.steps[2]]


def test_a_page_that_never_reads_loses_its_oldest_updates_and_holds_up_nobody():
    hub = Hub(backlog=3)
    loop = asyncio.new_event_loop()
    try:
        stalled, reading = hub.subscribe(loop), hub.subscribe(loop)
        started = time.monotonic()
        for i in range(1000):
            hub.broadcast(f"update {i}")
            if i % 3 == 2:  # a page that keeps up: it reads before its backlog of 3 is full
                assert loop.run_until_complete(reading.next(1.0))[-1] == f"update {i}"
        assert time.monotonic() - started < 2.0, "broadcast never waits for a page"
        assert stalled.dropped == 997 and reading.dropped == 0
        assert loop.run_until_complete(stalled.next(1.0)) == ["update 997", "update 998", "update 999"], "the newest stay"
        assert hub.stats()["dropped"] == 997
        hub.close()
        assert loop.run_until_complete(stalled.next(1.0)) is None, "a closed hub ends every stream"
    finally:
        loop.close()


def test_the_bus_callbacks_only_copy_into_a_bounded_backlog():
    from dmpc.dashboard.feed import BusFeed
    from dmpc.messages import BusKeys, encode

    scenario = load_scenario("six_rooms")
    keys = BusKeys("dmpc/six_rooms/t")
    view = RunView(run_info(scenario, "live", keys.prefix, None, None))
    hub = Hub()

    class Sample:  # what zenoh hands a callback
        def __init__(self, key: str, payload: bytes):
            self.key_expr, self.payload = key, type("Payload", (), {"to_bytes": lambda _: payload})()

    feed = BusFeed(keys, view, hub, backlog=5)
    payload = encode(measurement(scenario, 0, {z: 294.0 for z in scenario.room_ids}))
    started = time.monotonic()
    for _ in range(20):  # the fold thread is not running: nothing is folded, nothing waits
        feed.on_sample(Sample(keys.plant_measurement(), payload))
    feed.on_sample(Sample(keys.zone_cca("room1"), b"not msgpack"))
    assert time.monotonic() - started < 1.0
    assert feed.stats()["received"] == 21 and feed.stats()["dropped"] == 16 and feed.stats()["waiting"] == 5
    with feed:  # started: it folds what is waiting
        pass
    assert view.steps[0].air_K == [294.0] * 6 and view.tally().messages_rejected == 1


def test_with_the_run_key_the_dashboard_folds_only_signed_plant_messages_and_counts_the_others_rejected():
    from dmpc.dashboard.feed import BusFeed
    from dmpc.messages import BusKeys, encode
    from dmpc.run_control import new_run_key, signed

    scenario = load_scenario("six_rooms")
    keys, run_key = BusKeys("dmpc/six_rooms/t"), new_run_key()

    class Sample:
        def __init__(self, key: str, payload: bytes):
            self.key_expr, self.payload = key, type("Payload", (), {"to_bytes": lambda _: payload})()

    forged = measurement(scenario, 0, {z: 280.0 for z in scenario.room_ids})  # a stranger's: no tag
    genuine = signed(run_key, keys.prefix, measurement(scenario, 0, {z: 294.0 for z in scenario.room_ids}))
    for key_of_feed, sent, expected_air, expected_rejected in ((run_key, (forged, genuine), 294.0, 1), (None, (forged,), 280.0, 0)):
        view = RunView(run_info(scenario, "live", keys.prefix, None, None))
        feed = BusFeed(keys, view, Hub(), run_key=key_of_feed)
        for message in sent:
            feed.on_sample(Sample(keys.plant_measurement(), encode(message)))
        with feed:
            pass
        assert view.steps[0].air_K == [expected_air] * 6, "keyed: the signed one only; unkeyed: the stranger's is believed"
        assert view.tally().messages_rejected == expected_rejected
        assert feed.stats()["rejected"] == ({"unknown_sender": 1} if key_of_feed else {})


def test_the_wheel_carries_the_page_and_the_run_processes_never_import_the_dashboard():
    package_data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["dmpc.dashboard"]
    static = ROOT / "dmpc" / "dashboard"
    shipped = {p for pattern in package_data for p in static.glob(pattern)}
    assert shipped == {p for p in (static / "static").rglob("*") if p.is_file()}, "every file the page needs is package data"
    code = (
        "import sys\n"
        "import dmpc.agents.process, dmpc.agents.host, dmpc.plant.process, dmpc.coordinator.process, dmpc.launcher, dmpc.cli\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('starlette', 'uvicorn') or m.startswith('dmpc.dashboard')))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT.parent)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "[]", "a zone, the plant, the coordinator and the launcher import no dashboard module"


# -- the page ----------------------------------------------------------------------------------
class InProcessServer:
    """The dashboard's app over ``view`` on a free port, served by uvicorn on a thread of this process."""

    def __init__(self, view: RunView):
        import uvicorn

        from dmpc.dashboard.server import _Server, build_app, listening_socket, url_of

        self.hub = Hub()
        self.sock = listening_socket("127.0.0.1", 0)
        self.url = url_of(self.sock)
        config = uvicorn.Config(build_app(view, self.hub), log_level="warning", timeout_graceful_shutdown=2, lifespan="off")
        self.server = _Server(config, self.hub)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def __enter__(self) -> InProcessServer:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)
        self.sock.close()


READY = "document.body !== null && document.body.dataset.ready === '1'"
"""The page has drawn its first snapshot (its body may not even exist yet when the browser starts)."""
ROOMS_SHOWN = "[...document.querySelectorAll('.room')].map(t => [t.dataset.room, t.dataset.airK, t.dataset.status])"


@needs_chromium
def test_a_96_zone_building_is_a_grid_by_circuit_with_detail_on_click(tmp_path):
    from dmpc.scenarios.generate import generate_office, validate

    scenario = validate(generate_office(4, 24))
    view = RunView(run_info(scenario, "record", "a synthetic 96-zone record", "distributed", 8))
    rng = np.random.default_rng(14)
    for step in range(8):
        air = {z: float(v) for z, v in zip(scenario.room_ids, rng.normal(294.5, 1.2, len(scenario.room_ids)))}
        feed_step(view, scenario, step, air, fallback={"f2_n3", "f3_n7"} if step >= 5 else set(), missing=("f4_n2",) if step == 6 else ())
    view.ended = True
    view.take_update()
    with InProcessServer(view) as served, Chromium(served.url, width=1600, height=1000) as page:
        page.wait_for(READY, 30, "the page")
        tiles = page.evaluate(ROOMS_SHOWN)
        assert [t[0] for t in tiles] == scenario.room_ids
        assert page.evaluate("[...document.querySelectorAll('.circuit h4')].map(h => h.textContent)") == [f"circuit floor{i} · 24 rooms" for i in range(1, 5)]
        last = view.steps[7]
        assert [float(t[1]) for t in tiles] == last.air_K
        assert dict((t[0], t[2]) for t in tiles)["f2_n3"] == "fallback"
        colours = page.evaluate("[...document.querySelectorAll('.room')].map(t => ['below', 'inband', 'above'].find(c => t.classList.contains(c)))")
        expected = ["below" if a < 293.15 - 1e-3 else "above" if a > 297.15 + 1e-3 else "inband" for a in last.air_K]
        assert colours == expected
        page.evaluate("document.querySelector('.room[data-room=\"f3_n5\"]').click()")
        page.wait_for("document.getElementById('room-name').textContent === 'f3_n5'", 5, "the clicked room's detail")
        assert page.evaluate("document.getElementById('cca-circuit').textContent") == "floor3"
        assert page.evaluate("charts['chart-cca'].series.length") == 2 + 24, "the circuit's global CCA and its 24 local copies"
        shot = page.screenshot(tmp_path / "dashboard-96-zones.png")
    keep_screenshot(shot, "dashboard-96-zones.png")


# -- real runs ---------------------------------------------------------------------------------
STEPS = 3
AGENTS = ["room1", "room2", "room3"]
"""The rooms under MPC in the real runs (the others run the fallback controller): half the solver
processes of the six-room case, so two runs side by side fit the test's time, and the page shows both."""
TIMING_COLUMNS = {"computation_s", "solve_s", "iteration_wall_s"}
TIMING_KPIS = {"computation_s", "time_ratio", "computation_s_per_step_median", "computation_s_per_step_p90"}


def wait_for_line(path: Path, pattern: str, process: subprocess.Popen, timeout_s: float) -> re.Match:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = re.search(pattern, path.read_text(errors="replace")) if path.exists() else None
        if found:
            return found
        if process.poll() is not None:
            break
        time.sleep(0.1)  # the test reads a log another process writes
    raise AssertionError(f"no {pattern!r} in {path} (status {process.poll()}):\n{path.read_text(errors='replace')[-2000:] if path.exists() else ''}")


def start(args: list[str], log: Path) -> subprocess.Popen:
    with open(log, "wb") as out:
        return subprocess.Popen([DMPC, *args], stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def http_json(url: str) -> dict:
    import urllib.request

    with urllib.request.urlopen(url, timeout=5) as reply:
        return json.loads(reply.read())


class Runs:
    """Two real runs of STEPS steps: ``watched`` with dashboards, ``alone`` without."""

    def __init__(self, root: Path):
        self.root = root
        self.watched, self.alone = root / "watched", root / "alone"
        self.live: dict = {}
        """What the live test saw (the fixture starts the browser on the watched run's page)."""


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("dashboard")
    r = Runs(root)
    days = str(STEPS * 900 / 86400)
    scenario = root / "three_agents.toml"
    scenario.write_text(f'extends = "{(SCENARIO_DIR / "six_rooms.toml").resolve()}"\nmpc_rooms = {json.dumps(AGENTS)}\n')
    processes = []
    try:
        watched = start(["run", str(scenario), "--days", days, "--out", str(r.watched), "--no-plots", "--dashboard", "127.0.0.1:0"], root / "watched.log")
        alone = start(["run", str(scenario), "--days", days, "--out", str(r.alone), "--no-plots"], root / "alone.log")
        processes += [watched, alone]
        r.url = wait_for_line(root / "watched.log", r"dashboard at (http://\S+)", watched, 60).group(1)
        # a second dashboard on the same run, with a page that asks for the stream and never reads it
        wait_for_line(r.watched / "bus.json", r"endpoint", watched, 60)
        second = start(["dashboard", "--join", str(r.watched), "--port", "0", "--backlog", "2"], root / "second.log")
        processes.append(second)
        r.second_url = wait_for_line(root / "second.log", r"(http://\S+)", second, 60).group(1)
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        host, port = re.match(r"http://([\d.]+):(\d+)/", r.second_url).groups()
        stalled.connect((host, int(port)))
        stalled.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")
        with Chromium(r.url) as page:
            page.wait_for(READY, 60, "the page")
            page.evaluate("window.loadedOnce = true")  # gone if the page ever reloaded
            shown, screenshots = [], {}
            while watched.poll() is None:
                state = page.evaluate("[document.getElementById('steps-done').textContent, document.getElementById('connection').textContent]")
                if not shown or shown[-1] != state[0]:
                    shown.append(state[0])
                # the documentation's picture (docs/dashboard.md): mid-run, connected, a step done (and again at the last but one)
                if state[1] == "connected" and int(state[0]) in (1, STEPS - 1) and state[0] not in screenshots:
                    time.sleep(0.6)  # the live detail that follows a step (sent at most every 0.5 s)
                    shot = page.screenshot(root / f"dashboard-live-{state[0]}.png")
                    if page.evaluate("document.getElementById('connection').textContent") == "connected":  # still mid-run
                        screenshots[state[0]] = shot
                        r.live["health"] = http_json(r.second_url + "api/health")
                time.sleep(0.2)  # the test watches the page; the page is pushed its updates
            r.live.update(
                shown=shown, screenshot=screenshots[max(screenshots)] if screenshots else None, reloaded=not page.evaluate("window.loadedOnce === true")
            )
            r.live["counter"] = page.evaluate("[document.getElementById('steps-done').textContent, document.getElementById('steps-planned').textContent]")
            r.live["tiles"] = page.evaluate(ROOMS_SHOWN)
            r.live["steps"] = page.evaluate("state.steps.map(s => [s.step, s.iterations, s.air_K])")
            r.live["connection"] = page.evaluate("document.getElementById('connection').textContent")
        stalled.close()
        for p in (watched, alone):
            p.wait(timeout=300)
        second.terminate()  # a dashboard of its own serves on after the run, until stopped
        second.wait(timeout=30)
        r.returncodes = [watched.returncode, alone.returncode, second.returncode]
        yield r
    finally:
        for p in processes:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert processes_mentioning(str(root)) == [], "no process of the runs or their dashboards outlives the tests"


@pytest.mark.multiprocess
@needs_chromium
def test_the_live_page_updates_without_a_reload_and_shows_the_runs_own_figures(runs):
    assert runs.returncodes == [0, 0, 0], (runs.root / "watched.log").read_text()[-3000:] + (runs.root / "second.log").read_text()[-3000:]
    live = runs.live
    assert live["screenshot"] is not None, f"the page never showed a finished step while connected: {live}"
    keep_screenshot(live["screenshot"], "dashboard.png")
    assert not live["reloaded"]
    assert live["shown"][0] in ("0", "1") and live["shown"][-1] == str(STEPS) and len(live["shown"]) >= 2, f"steps came one by one: {live['shown']}"
    assert live["counter"] == [str(STEPS), f" / {STEPS}"]
    timeseries = pd.read_csv(runs.watched / "timeseries.csv")
    assert len(timeseries) == STEPS
    last = timeseries.iloc[-1]
    for room, air_K, _ in live["tiles"]:
        assert float(air_K) == pytest.approx(last[f"{room}.air_temperature_K"], abs=1e-4), room
    assert [t[0] for t in live["tiles"]] == [c.removesuffix(".air_temperature_K") for c in timeseries.columns if c.endswith(".air_temperature_K")]
    for step, iterations, air_K in live["steps"]:
        row = timeseries.iloc[step]
        assert iterations == row["iterations"], f"step {step}"
        assert air_K == pytest.approx([row[f"{t[0]}.air_temperature_K"] for t in live["tiles"]], abs=1e-4)
    assert live["connection"] == "run ended"
    # the second dashboard served its health while its page sat on an unread stream
    assert live["health"]["pages"]["pages"] >= 1 and live["health"]["bus"]["received"] > 0


@needs_chromium  # its runs fixture watches one run with a browser page
@pytest.mark.multiprocess
def test_a_run_with_dashboards_attached_takes_the_same_iterations_and_figures_as_one_without(runs):
    assert runs.returncodes[:2] == [0, 0], (runs.root / "alone.log").read_text()[-3000:]
    for name in ("timeseries.csv", "iterations.csv"):
        watched, alone = (
            pd.read_csv(d / name).sort_values(["step", "iteration", "zone"] if name == "iterations.csv" else ["step"], ignore_index=True)
            for d in (runs.watched, runs.alone)
        )
        assert list(watched.columns) == list(alone.columns)
        same = [c for c in watched.columns if c not in TIMING_COLUMNS]
        pd.testing.assert_frame_equal(watched[same], alone[same], check_exact=False, rtol=1e-9, atol=1e-9, obj=name)
    watched_kpis, alone_kpis = (json.loads((d / "kpis.json").read_text()) for d in (runs.watched, runs.alone))
    assert {k: v for k, v in watched_kpis.items() if k not in TIMING_KPIS} == {k: v for k, v in alone_kpis.items() if k not in TIMING_KPIS}

    def events(run_dir: Path) -> list[tuple]:  # sorted: the zones register in the order their solvers get built
        return sorted((e["step"], e["event"], e["zone"]) for e in map(json.loads, (run_dir / "events.jsonl").read_text().splitlines()))

    assert events(runs.watched) == events(runs.alone)
    assert {zone for _, event, zone in events(runs.watched) if event == "fallback"} == {"room4", "room5", "room6"}, "only the rooms without an agent"
    assert not [e for e in events(runs.watched) if e[1] in ("zone_timed_out", "process_exited", "solver_failure")]


def check_finished_page(url: str, what: str, source: str, timeseries: pd.DataFrame, horizon: int) -> None:
    """The page of a finished run at ``url``: the steps, the rooms' last temperatures, and the time
    slider back at step 0 (with that step's own predictions where the source has them)."""
    with Chromium(url) as page:
        page.wait_for(READY, 30, what)
        assert page.evaluate("document.getElementById('source').textContent") == source, what
        assert page.evaluate("document.getElementById('steps-done').textContent") == str(len(timeseries)), what
        for room, air_K, _ in page.evaluate(ROOMS_SHOWN):
            assert float(air_K) == pytest.approx(timeseries.iloc[-1][f"{room}.air_temperature_K"], abs=1e-4), (what, room)
        page.evaluate("const s = document.getElementById('slider'); s.value = '0'; s.dispatchEvent(new Event('input'))")
        page.wait_for("document.getElementById('slider-label').textContent.startsWith('step 0 ')", 5, f"{what}: step 0")
        for room, air_K, status in page.evaluate(ROOMS_SHOWN):
            assert float(air_K) == pytest.approx(timeseries.iloc[0][f"{room}.air_temperature_K"], abs=1e-4), (what, room)
            assert status == ("fallback" if timeseries.iloc[0][f"{room}.fallback"] else "mpc"), (what, room)
        if source == "record":  # the step's own predictions and consensus, from /api/detail/0
            page.wait_for("document.getElementById('admm-now').textContent.startsWith('step 0:')", 10, f"{what}: step 0's detail")
            assert page.evaluate("charts['chart-temperature'].data[4].filter(v => v !== null).length") == horizon, what


@pytest.mark.multiprocess
@needs_chromium
def test_the_page_opens_the_finished_run_its_record_and_a_run_directory_without_one(runs, tmp_path):
    from dmpc.dashboard.sources import open_finished

    timeseries = pd.read_csv(runs.watched / "timeseries.csv")
    horizon = load_scenario(runs.watched / "scenario.json").horizon_steps
    # the command, on the run directory (its record inside)
    server = start(["dashboard", str(runs.watched), "--port", "0"], tmp_path / "dashboard.log")
    try:
        url = wait_for_line(tmp_path / "dashboard.log", r"(http://\S+)", server, 60).group(1)
        check_finished_page(url, "the run directory", "record", timeseries, horizon)
    finally:
        server.terminate()
        server.wait(timeout=30)
    assert server.returncode == 0, (tmp_path / "dashboard.log").read_text()[-2000:]
    # the record file itself, and a run directory without a record (an in-process run's), served here
    bare = tmp_path / "no-record"
    bare.mkdir()
    for name in ("timeseries.csv", "scenario.json", "events.jsonl", "kpis.json"):
        shutil.copy(runs.watched / name, bare / name)
    for what, path, source in (("the record", runs.watched / "record.msgpack", "record"), ("no record", bare, "run directory")):
        with InProcessServer(open_finished(path)) as served:
            check_finished_page(served.url, what, source, timeseries, horizon)
