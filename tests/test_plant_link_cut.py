"""The plant's link cut (issue 26), through a user-space TCP proxy between the plant and the router,
mid-run and restored. The plant steps alone meanwhile. Cut for less than the coordinator waits for an
absent plant (``faults.plant_wait_s``): when the plant is back the coordinator takes those steps from
its history, records them and goes on at the plant's step. Cut for longer: the coordinator stops in
one line without stopping the zones, and ``dmpc coordinator --resume`` continues with them once the
link is back. Either way no step the building ran is missing from the record, timeseries.csv or the
KPIs."""

from __future__ import annotations

import json
import re
import signal
import socket
import threading
import time
import uuid
from pathlib import Path

import pandas as pd
import pytest

from dmpc.bus import free_local_endpoint
from dmpc.records.inspection import inspect_record
from dmpc.records.reconstruct import applied_alone
from dmpc.records.record import read_record
from dmpc.scenarios import SCENARIO_DIR
from processes import Processes, processes_mentioning, read_events, wait_for_steps

pytestmark = [pytest.mark.multiprocess, pytest.mark.long]

STEPS = 16
AGENTS = ["room1", "room2", "room3"]
PLANT_TIMEOUT_S = 8.0  # s: the coordinator's --plant-timeout in the shorter cut


class CuttableProxy:
    """Forwards TCP connections from ``listen`` to ``target`` (loopback), until cut: then every
    connection is closed and new ones are refused, until restored."""

    def __init__(self, target: str):
        self.target = self._address(target)
        self.endpoint = free_local_endpoint()
        self.server = socket.create_server(self._address(self.endpoint))
        self.cut_off = threading.Event()
        self.connections: list[socket.socket] = []
        self.lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    @staticmethod
    def _address(endpoint: str) -> tuple[str, int]:
        host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
        return host, int(port)

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.server.accept()
            except OSError:
                return
            if self.cut_off.is_set():
                client.close()
                continue
            try:
                upstream = socket.create_connection(self.target)
            except OSError:
                client.close()
                continue
            with self.lock:
                self.connections += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, source: socket.socket, sink: socket.socket) -> None:
        try:
            while data := source.recv(65536):
                sink.sendall(data)
        except OSError:
            pass
        for s in (source, sink):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def cut(self) -> None:
        self.cut_off.set()
        with self.lock:
            for s in self.connections:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()
            self.connections = []

    def restore(self) -> None:
        self.cut_off.clear()

    def close(self) -> None:
        self.cut()
        self.server.close()


def scenario_file(tmp_path: Path, plant_wait_s: float = 300.0) -> Path:
    path = tmp_path / "cut.toml"
    path.write_text(
        f'extends = "{SCENARIO_DIR / "six_rooms.toml"}"\nmpc_rooms = {json.dumps(AGENTS)}\nhorizon_steps = 24\n'
        '[faults]\ncoordinator_loss = "fallback"\nplant_autonomous_after_s = 2.0\ncoordinator_wait_s = 120.0\n'
        f"plant_wait_s = {plant_wait_s}\n"
    )
    return path


def assert_no_step_lost(out: Path, alone_in_log: list[int]) -> tuple[object, object, list[dict]]:
    """Every planned step once in the record, timeseries.csv and kpis.json, the plant's own steps
    recorded as such; the KPIs recomputed from the record: (record, timeseries, events)."""
    record = read_record(out)
    assert record.measured_steps == list(range(STEPS)) and record.damage == []
    measurements = {m.step: m for m in record.messages() if m.kind == "plant_measurement"}
    assert sorted(s for s, m in measurements.items() if applied_alone(m)) == alone_in_log, "every step the plant ran alone is in the record, as such"
    ts = pd.read_csv(out / "timeseries.csv")
    assert ts.step.tolist() == list(range(STEPS))
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["steps"] == STEPS
    recomputed = inspect_record(record).kpis
    assert recomputed["energy_kJ"] == pytest.approx(kpis["energy_kJ"], rel=1e-9)
    assert recomputed["discomfort_Kh"] == pytest.approx(kpis["discomfort_Kh"], rel=1e-9, abs=1e-12)
    return record, ts, read_events(out / "events.jsonl")


class CutRun:
    """A router, the coordinator, the plant behind a CuttableProxy and the zones, each its own process,
    started up to the record's third step; closed (everything killed, the proxy shut) on exit."""

    def __init__(self, tmp_path: Path, scenario: Path, coordinator_args: tuple[str, ...] = ()):
        self.endpoint = free_local_endpoint()
        self.run_id, self.out = f"cut{uuid.uuid4().hex[:10]}", tmp_path / "run"
        self.client = ["--mode", "client", "--connect", self.endpoint]
        self.procs = Processes(tmp_path / "logs")
        self.proxy = None
        try:
            self._start(scenario, coordinator_args)
        except BaseException:  # a run that did not come up is not left running
            self.__exit__()
            raise

    def _start(self, scenario: Path, coordinator_args: tuple[str, ...]) -> None:
        days = str(STEPS * 900 / 86400)
        self.router = self.procs.start("router", ["router", "--listen", self.endpoint])
        time.sleep(0.5)
        self.proxy = CuttableProxy(self.endpoint)
        self.coordinator = self.procs.start(
            "coordinator",
            ["coordinator", str(scenario), *self.client, *coordinator_args, "--run-id", self.run_id, "--days", days, "--out", str(self.out), "--no-plots"],
        )
        plant_client = ["--mode", "client", "--connect", self.proxy.endpoint]
        self.procs.start("plant", ["plant", str(scenario), *plant_client, "--run-id", self.run_id, "--days", days])
        for zone in AGENTS:
            self.procs.start(zone, ["zone", str(scenario), "--zone", zone, *self.client, "--run-id", self.run_id])
        wait_for_steps(self.out, 3, 300)

    def __enter__(self) -> CutRun:
        return self

    def __exit__(self, *exc) -> None:
        self.procs.kill_all()
        if self.proxy is not None:
            self.proxy.close()

    def finish(self, coordinator) -> None:
        """``coordinator`` ends the run: it, the plant and the zones exit 0; the router is stopped."""
        name = next(n for n, p in self.procs.started.items() if p is coordinator)
        coordinator.wait(timeout=400)
        assert coordinator.returncode == 0, self.procs.log(name)[-3000:]
        for member in ["plant", *AGENTS]:
            self.procs.started[member].wait(timeout=60)
            assert self.procs.started[member].returncode == 0, self.procs.log(member)[-2000:]
        self.router.send_signal(signal.SIGINT)
        self.router.wait(timeout=30)

    def steps_alone(self) -> list[int]:
        """The steps the plant's log says it applied alone."""
        return sorted(int(s) for s in re.findall(r"step (\d+) applied by the plant alone", self.procs.log("plant")))


def cut_time_in_the_record(record) -> float:
    """The test cuts as soon as the record holds three steps (it polls every 0.2 s): the third
    measurement's recording time stands for the cut."""
    return next(r.t for r in record.recorded_messages if r.message is not None and r.kind == "plant_measurement" and r.message.step == 2)


@pytest.mark.fault
def test_a_plant_link_cut_longer_than_the_plant_timeout_and_shorter_than_the_plant_wait_loses_no_step(tmp_path):
    """The 60 s and 150 s cuts of issue 26 against a 120 s plant timeout, scaled: a PLANT_TIMEOUT_S
    timeout, the link cut for twice as long (the coordinator waits faults.plant_wait_s for an absent plant)."""
    with CutRun(tmp_path, scenario_file(tmp_path), ("--plant-timeout", str(PLANT_TIMEOUT_S))) as run:
        procs = run.procs
        run.proxy.cut()
        restore_at = time.monotonic() + 2 * PLANT_TIMEOUT_S
        deadline = time.monotonic() + 60
        while procs.log("plant").count("applied by the plant alone") < 3 or time.monotonic() < restore_at:
            assert time.monotonic() < deadline, procs.log("plant")[-2000:]
            time.sleep(0.2)  # the test reads the log another process writes
        assert run.coordinator.poll() is None, procs.log("coordinator")[-3000:]
        run.proxy.restore()
        run.finish(run.coordinator)
    alone_in_log = run.steps_alone()
    assert len(alone_in_log) >= 3
    record, ts, events = assert_no_step_lost(run.out, alone_in_log)
    assert sorted(e["step"] for e in events if e["event"] == "plant_alone") == alone_in_log
    assert any(e["event"] == "plant_rejoined" for e in events)
    assert processes_mentioning(run.run_id) == []
    print(f"plant alone in steps {alone_in_log}; coordinator: {[line for line in procs.log('coordinator').splitlines() if 'the plant is back' in line]}")
    from fault_table import detected_after, record_fault, steps_lost

    record_fault(
        "the plant's link cut through a TCP proxy, longer than the plant timeout, shorter than the coordinator's wait for a plant",
        detected_after(events, cut_time_in_the_record(record), ["plant_left"]),
        "recovered",
        steps_lost(record.planned_steps, record.measured_steps, ts["step"]),
        f"cut {2 * PLANT_TIMEOUT_S:.0f} s against a {PLANT_TIMEOUT_S:.0f} s plant timeout; {len(alone_in_log)} step(s) applied by the plant alone, "
        "recorded as such; timed from the record's third measurement (the test cuts a poll after it)",
    )


PLANT_WAIT_S = 6.0


@pytest.mark.fault
def test_a_plant_link_cut_longer_than_the_plant_wait_stops_the_run_in_one_line_and_resume_loses_no_step(tmp_path):
    """The 150 s cut of issue 26 against the default 120 s, scaled: the coordinator waits PLANT_WAIT_S
    for an absent plant, the link stays cut until it has stopped. Wherever in the step the cut lands
    (the zones of a step under way wait for the plant's forecasts; the iteration deadline is 120 s),
    the coordinator stops PLANT_WAIT_S after the plant left."""
    with CutRun(tmp_path, scenario_file(tmp_path, plant_wait_s=PLANT_WAIT_S)) as run:
        procs, out = run.procs, run.out
        run.proxy.cut()
        cut_at = time.monotonic()
        run.coordinator.wait(timeout=120)
        stopped_after_s = time.monotonic() - cut_at
        assert run.coordinator.returncode == 1, procs.log("coordinator")[-3000:]
        for name in ["plant", *AGENTS]:
            assert procs.started[name].poll() is None, f"{name} was stopped with the coordinator:\n{procs.log(name)[-2000:]}"
        run.proxy.restore()
        procs.wait_for_output("plant", "applied by the plant alone", 60)
        run.finish(procs.start("resumed", ["coordinator", "--resume", str(out), "--no-plots", *run.client]))
    stopped = procs.log("coordinator")
    assert "Traceback" not in stopped, stopped[-3000:]
    errors = [line for line in stopped.splitlines() if line.startswith("dmpc: error:")]
    assert len(errors) == 1, stopped[-3000:]
    assert f"no plant came back within {PLANT_WAIT_S:.0f} s (no plant is alive on the bus)" in errors[0], errors[0]
    assert f"dmpc coordinator --resume {out}" in errors[0], errors[0]
    assert stopped_after_s < PLANT_WAIT_S + 20, f"the coordinator stopped {stopped_after_s:.0f} s after the cut"
    alone_in_log = run.steps_alone()
    assert len(alone_in_log) >= 2
    record, ts, events = assert_no_step_lost(out, alone_in_log)
    resumed_at = next(e for e in events if e["event"] == "coordinator_resumed")
    assert resumed_at["steps_applied_by_plant_alone"] >= 1
    for zone in AGENTS:  # the zones that waited took part again after the resume
        assert not ts.loc[ts.step >= resumed_at["step"], f"{zone}.fallback"].all(), zone
    assert processes_mentioning(run.run_id) == []
    from fault_table import detected_after, record_fault, steps_lost

    record_fault(
        "the plant's link cut through a TCP proxy, longer than the coordinator's wait for a plant; then --resume",
        detected_after(events, cut_time_in_the_record(record), ["plant_left"]),
        "recovered",
        steps_lost(record.planned_steps, record.measured_steps, ts["step"]),
        f"the coordinator stopped in one line {stopped_after_s:.1f} s after the cut (plant_wait_s {PLANT_WAIT_S:.0f} s), the zones waited; "
        f"{len(alone_in_log)} step(s) applied by the plant alone, recorded as such; resumed at step {resumed_at['step']}",
    )
