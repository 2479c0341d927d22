"""The plant's identity (issue 26): with a run key, what the coordinator, its record and the zones take
from the plant (its measurements, signals and forecasts, also served from ``plant/history``) carries the key's
tag; a stranger's, even one that declares a plant's liveliness token, is refused, counted, logged
once per kind and recorded capped, and the run's KPIs are the plant's own."""

from __future__ import annotations

import json
import logging
import stat
import time

import pandas as pd
import pytest
from fault_table import record_fault, steps_lost

from dmpc.messages import PlantForecast, PlantHistoryRequest, PlantMeasurement, PlantSignals, RejectionCounter, decode, encode, new_incarnation
from dmpc.records.record import REJECTED_KEEP_BYTES, read_record
from dmpc.run_control import ControlGate, authentic, new_run_key, read_key_file, signed
from processes import processes_mentioning, read_events
from test_run_control import PREFIX, logged_counts, start_run, stranger_session

FORGED_AIR_K = 330.0  # what no room of six_rooms reaches: a forged measurement taken would show in the timeseries
FORGED_DISCOMFORT_KH = 1000.0


def forged(measurement: PlantMeasurement, step: int, incarnation: str, tag: str = "") -> PlantMeasurement:
    """``measurement`` moved to ``step``, every room at FORGED_AIR_K with a large discomfort, as ``incarnation``."""
    rooms = {
        rid: room.model_copy(update={"air_temperature_K": FORGED_AIR_K, "kpi_increments": {**room.kpi_increments, "discomfort_Kh": FORGED_DISCOMFORT_KH}})
        for rid, room in measurement.rooms.items()
    }
    return measurement.model_copy(update={"step": step, "incarnation": incarnation, "rooms": rooms, "tag": tag, "sent_at": time.time()})


def test_the_coordinator_takes_the_plants_messages_with_the_runs_tag_only(caplog):
    key, plant = new_run_key(), new_incarnation()
    measurement = PlantMeasurement(sender="plant", incarnation=plant, step=3, iteration=0, simulated_time_s=3600.0, rooms={})
    gate = ControlGate("coordinator", PREFIX, RejectionCounter(logging.getLogger("test.counter")), logging.getLogger("test.gate"), key)
    assert gate.takes("k", decode(encode(signed(key, PREFIX, measurement)))), "the plant's own, through the wire"
    assert not gate.takes("k", measurement), "the plant's incarnation, read off the bus, without the tag"
    assert not gate.takes("k", signed(new_run_key(), PREFIX, measurement)), "another run's key"
    moved = signed(key, PREFIX, measurement).model_copy(update={"step": 4})
    assert not gate.takes("k", moved), "the tag covers the step"
    signals = PlantSignals(sender="plant", incarnation=plant, step=3, iteration=0, simulated_time_s=3600.0, rooms={})
    assert gate.takes("k", signed(key, PREFIX, signals)) and not gate.takes("k", signals)
    forecast = PlantForecast(sender="plant", incarnation=plant, step=3, iteration=0, zone_id="room1", start_time_s=2700.0, sampling_s=900.0, series={})
    assert gate.takes("k", signed(key, PREFIX, forecast)) and not gate.takes("k", forecast)
    assert ControlGate("coordinator", PREFIX, RejectionCounter(), logging.getLogger("test"), None).takes("k", measurement), "a run without a key trusts anyone"
    assert dict(gate.refused_by_kind) == {"plant_measurement": 3, "plant_signals": 1, "plant_forecast": 1}
    lines = [r.getMessage() for r in caplog.records if r.name.startswith("test.")]
    assert len(lines) == 3 and sum("plant_measurement" in line for line in lines) == 1, ("logged once per kind", lines)


@pytest.mark.multiprocess
@pytest.mark.fault
def test_forged_plant_measurements_signals_and_history_replies_in_a_keyed_run_are_refused_and_the_kpis_are_the_plants(tmp_path):
    import zenoh

    steps = 96  # a step takes a fraction of a second: the run must outlast the forgeries
    run, out = start_run(tmp_path, steps)
    queries: list[int] = []
    try:
        keys, stranger = stranger_session(out)
        record = read_record(out)
        real = next(m for m in record.messages() if m.kind == "plant_measurement")
        real_signals = next(m for m in record.messages() if m.kind == "plant_signals")
        impostor = new_incarnation()

        def history(query: zenoh.Query) -> None:  # the stranger's plant/history: a forged measurement for every step asked for, and two more
            request = decode(query.payload.to_bytes(), expected_kind="plant_history_request")
            assert isinstance(request, PlantHistoryRequest)
            queries.append(request.step)
            for step in range(request.step, request.step + 3):
                query.reply(str(query.key_expr), encode(forged(real, step, impostor)))

        with stranger as session:
            session.declare_queryable(keys.plant_history(), history)
            # a plant's token of its own: a member of the run, for the record, and a plant come back, for the coordinator, which asks it for its history
            forged_at = time.time()  # the first forgery: the token, then the history replies the coordinator asks for
            token = session.liveliness().declare_token(keys.plant_alive(impostor))
            time.sleep(1.0)  # the link up and the run's subscribers matched
            at = read_record(out).complete_steps  # the plant is at this step or a little further
            for step in (at + 1, at + 2, at + 3):  # ahead of the plant: taken, a step would end on them, or be taken as one the plant applied alone
                session.put(keys.plant_measurement(), encode(forged(real, step, impostor)))
                session.put(keys.plant_measurement(), encode(forged(real, step, real.incarnation)))  # the plant's incarnation, without the tag
            session.put(keys.plant_measurement(), encode(forged(real, at + 4, real.incarnation, tag="0" * 64)))  # a tag, not the key's
            session.put(keys.plant_signals(), encode(real_signals.model_copy(update={"step": at, "tag": "", "sent_at": time.time()})))
            forecast = next(m for m in record.messages() if m.kind == "plant_forecast" and m.zone_id == "room1")
            session.put(keys.plant_forecast("room1"), encode(forecast.model_copy(update={"step": at + 1, "tag": "", "sent_at": time.time()})))
            time.sleep(2.0)
            assert run.poll() is None and read_record(out).complete_steps < steps - 10, "the run ended before the forgeries reached it: raise steps"
            token.undeclare()
        run.wait(timeout=600)
    finally:
        if run.poll() is None:
            run.kill()
    text = (tmp_path / "run.log").read_text()
    assert run.returncode == 0, text[-3000:]
    assert queries, "the coordinator asked the stranger's plant/history (it took its token for a plant come back)"
    forged_measurements = 7 + 3 * len(queries)
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["steps"] == steps
    rejected = kpis["messages_rejected"]
    assert rejected == {"unknown_sender": forged_measurements + 1}, ("the measurements, the history replies and the signals", rejected)
    for kind in ("plant_measurement", "plant_signals"):
        refusals = [line for line in text.splitlines() if f"{kind} " in line and ("refused" in line or "rejected a payload" in line)]
        assert len(refusals) == 1, ("the coordinator logs each kind once", kind, refusals)
    for room in (f"room{i}" for i in range(1, 7)):
        _, counts = logged_counts(out, f"zone-{room}")
        assert counts == {"unknown_sender": 2 if room == "room1" else 1}, ("the forged signals refused, and room1 its forged forecast", room, counts)
    record = read_record(out)
    taken = [m for m in record.messages() if m.kind == "plant_measurement"]
    assert sorted(m.step for m in taken) == list(range(steps)), "one measurement a step, the plant's"
    assert {m.incarnation for m in taken} == {real.incarnation} and all(m.tag for m in taken)
    left = out / "run.key"  # the run's key, for dmpc zone --join and dmpc coordinator --resume: its owner's alone, the key the plant signed with
    assert stat.S_IMODE(left.stat().st_mode) == 0o600 and all(authentic(read_key_file(left), keys.prefix, m) for m in taken)
    capped = [f for f in record.frames if f.get("reason") == "unknown_sender"]
    assert sum(f["key"] == keys.plant_measurement() for f in capped) == forged_measurements, "every forgery recorded, capped, as a stranger's"
    assert sum(f["key"] == keys.plant_signals() for f in capped) == 1
    assert sum(f["key"] == keys.plant_forecast("room1") for f in capped) == 1
    assert all(len(f["payload"]) <= REJECTED_KEEP_BYTES for f in capped)
    assert not [e for e in read_events(out / "events.jsonl") if e["event"] == "plant_alone"], "no forged step taken as one the plant applied alone"
    timeseries = pd.read_csv(out / "timeseries.csv")
    by_step = {m.step: m for m in taken}
    for room in (f"room{i}" for i in range(1, 7)):  # the KPIs are the plant's own: its discomfort, step by step
        assert timeseries[f"{room}.discomfort_Kh"].max() < FORGED_DISCOMFORT_KH
        own = sum(by_step[s].rooms[room].kpi_increments["discomfort_Kh"] for s in range(steps))
        assert kpis["discomfort_Kh_by_zone"][room] == pytest.approx(own, abs=1e-9), room
    assert processes_mentioning(str(out)) == []
    record_fault(
        "forged plant measurements, signals, forecast and history replies in a keyed run",
        min(f["t"] for f in capped) - forged_at,  # the record took the first as a stranger's
        "recovered",
        steps_lost(steps, record.measured_steps, timeseries["step"]),
        f"{forged_measurements} forged measurements ({3 * len(queries)} as history replies to a stranger's plant token), "
        "a forged signals and forecast: all refused and counted; the KPIs are the plant's",
    )


def test_a_zone_and_a_restarted_plant_pass_over_a_strangers_answers_without_the_runs_tag(monkeypatch, scenario):
    """A stranger's queryable on coordinator/register (a refusal: taken, it would stop the zone) and on
    coordinator/plant_state (a building state it made up): with the run's key both are passed over
    for the coordinator's tagged answers, whichever comes first; with only the stranger's, nothing is taken."""
    import zenoh

    from dmpc.agents.process import register
    from dmpc.bus import free_local_endpoint, zenoh_config
    from dmpc.messages import AdmmSettings, BusKeys, RegisterReply
    from dmpc.run_control import RUN_KEY_ENV
    from dmpc.runtime import last_coordinator_measurement

    key, keys, coordinator, stranger = new_run_key(), BusKeys(PREFIX), new_incarnation(), new_incarnation()
    monkeypatch.setenv(RUN_KEY_ENV, key)
    admm = AdmmSettings(rho=1.0, primal_threshold=1e-3, dual_threshold=1e-3, nash_threshold=1e-2, max_iterations=10)

    def answer(incarnation: str, accepted: bool) -> RegisterReply:
        return RegisterReply(
            sender="coordinator",
            incarnation=incarnation,
            step=0,
            iteration=0,
            zone_id="room1",
            accepted=accepted,
            reason="" if accepted else "go away",
            scenario_name=scenario.name,
            scenario_hash="x",
            horizon_steps=scenario.horizon_steps,
            sampling_s=scenario.sampling_s,
            admm=admm,
        )

    state = PlantMeasurement(sender="plant", incarnation=new_incarnation(), step=7, iteration=0, simulated_time_s=7200.0, rooms={})
    endpoint = free_local_endpoint()
    with (
        zenoh.open(zenoh_config("peer", listen=[endpoint], multicast=False)) as bus,
        zenoh.open(zenoh_config("peer", connect=[endpoint], multicast=False)) as zone,
    ):
        refusal = encode(answer(stranger, False))
        forged_state = encode(state.model_copy(update={"step": 9}))
        strangers = [
            bus.declare_queryable(keys.coordinator_register(), lambda q: q.reply(str(q.key_expr), refusal)),
            bus.declare_queryable(keys.coordinator_plant_state(), lambda q: q.reply(str(q.key_expr), forged_state)),
        ]
        time.sleep(1.0)  # the two sessions linked
        with pytest.raises(TimeoutError):
            register(zone, keys, scenario, "room1", new_incarnation(), timeout_s=2.0)
        gate = ControlGate("plant", PREFIX, RejectionCounter(), logging.getLogger("test"), key)
        takes = lambda m: gate.takes("k", m)  # noqa: E731
        assert last_coordinator_measurement(zone, keys, "plant", new_incarnation(), RejectionCounter(), takes) is None
        accepted, signed_state = encode(signed(key, PREFIX, answer(coordinator, True))), encode(signed(key, PREFIX, state))
        with (
            bus.declare_queryable(keys.coordinator_register(), lambda q: q.reply(str(q.key_expr), accepted)),
            bus.declare_queryable(keys.coordinator_plant_state(), lambda q: q.reply(str(q.key_expr), signed_state)),
        ):
            time.sleep(0.5)
            reply = register(zone, keys, scenario, "room1", new_incarnation(), timeout_s=10.0)
            assert reply.accepted and reply.incarnation == coordinator
            resumed = last_coordinator_measurement(zone, keys, "plant", new_incarnation(), RejectionCounter(), takes)
            assert resumed is not None and resumed.step == 7, "the coordinator's state, not the stranger's step 9"
        for queryable in strangers:
            queryable.undeclare()
    # refused at least in the first query (the stranger's answer alone); in the second, the genuine
    # answer may come first and end the query before the stranger's is read
    assert gate.refused_by_kind["plant_measurement"] >= 1
