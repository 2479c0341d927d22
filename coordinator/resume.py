"""``dmpc coordinator --resume RUN_DIR``: a coordinator that was killed comes back and continues the run.

What a resumed coordinator knows it takes from the run directory and the plant, never from memory:

1. The record (``record.msgpack``) holds every message of the run up to its predecessor's death, less
   at most the frames it had not written out yet. A torn last frame is cut off; recording goes on in
   the same file, after a resume marker. A record damaged in the middle is read past its damage
   (``read_record`` resynchronises): the measurements lost in it are taken from the plant's history,
   the steps the damage reaches are rebuilt from their measurements alone, and one line says so.
2. The plant never stopped: while no coordinator was alive it applied steps on its own (held inputs
   or the fallback controller, as the scenario's ``faults`` say). Its ``plant/history`` queryable
   returns every measurement since the record's last one; they are recorded now.
3. The rows of every step so far, the building state, the last trajectories and the ADMM variables
   are rebuilt from the record exactly as ``dmpc inspect`` does (:func:`~.reconstruct.reconstruct_run`),
   and the coordinator takes them over (:meth:`~.process.Coordinator.restore`); a building strategy's
   controller goes through the recorded steps again (:meth:`~.process.Coordinator.catch_up_controller`).
4. The run continues at the plant's next step: a step the predecessor left unfinished before its
   trigger is run again (its StepStart replaces the unfinished one), a step the plant has applied is
   never applied again. The zones still alive register again when they see this coordinator's token.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh

from ..messages import COORDINATOR_SENDER, MessageRejected, PlantHistoryRequest, PlantSignals, decode, encode
from ..messages.keys import ANY
from ..records.reconstruct import RunIndex, applied_alone, reconstruct_run
from ..records.record import Recorder, read_record

if TYPE_CHECKING:  # the coordinator imports this module when it resumes, never the other way round
    from .process import Coordinator

log = logging.getLogger("dmpc.coordinator")

HISTORY_QUERY_TIMEOUT_S = 10.0
LIVELINESS_QUERY_TIMEOUT_S = 5.0


class ResumeError(RuntimeError):
    """The run directory cannot be resumed (no record, or nothing the plant and record agree on)."""


def previous_rejections(events_path: Path) -> dict[str, int]:
    """Totals per reason of the messages the predecessor rejected (its last ``message_rejected`` lines)."""
    totals: dict[str, int] = {}
    if not events_path.exists():
        return totals
    for line in events_path.read_text(encoding="utf-8").splitlines():
        try:
            event = json.loads(line)
        except json.JSONDecodeError:  # a line cut short by the kill
            continue
        if event.get("event") == "message_rejected":
            totals[event["reason"]] = int(event["total"])
    return totals


def fetch_plant_history(session: zenoh.Session, coordinator: Coordinator, since_step: int) -> dict[int, bytes]:
    """Step -> encoded measurement, for every step from ``since_step`` the plant has applied. With a
    run key, a reply without its tag is a stranger's: refused (counted, logged once) and recorded capped."""
    request = PlantHistoryRequest(sender=COORDINATOR_SENDER, incarnation=coordinator.incarnation, step=since_step, iteration=0)
    found: dict[int, bytes] = {}
    # every reply has the same key: the default consolidation would keep only one of them
    for reply in session.get(
        coordinator.keys.plant_history(), payload=encode(request), timeout=HISTORY_QUERY_TIMEOUT_S, consolidation=zenoh.ConsolidationMode.NONE
    ):
        if reply.ok is None:
            continue
        payload = reply.ok.payload.to_bytes()
        try:
            measurement = decode(payload, expected_kind="plant_measurement")
        except MessageRejected as exc:
            coordinator.inbox.counter.reject(coordinator.keys.plant_history(), exc)
            continue
        if not coordinator.control.takes(coordinator.keys.plant_history(), measurement):
            if coordinator.record_fetched is not None:
                coordinator.record_fetched(payload)  # the record keeps a stranger's capped: its size, digest and who it claims to be
            continue
        if measurement.step >= since_step:
            found[measurement.step] = payload
    return found


def fetch_plant_signals(session: zenoh.Session, coordinator: Coordinator, since_step: int) -> dict[int, PlantSignals]:
    """Step -> the signals the plant measured after it, for every step from ``since_step`` it still
    serves (``plant/signals_history``): what a resumed building strategy's controller observed and the
    record lost (the predecessor's last frames) or never had (steps the plant applied alone)."""
    request = PlantHistoryRequest(sender=COORDINATOR_SENDER, incarnation=coordinator.incarnation, step=since_step, iteration=0)
    found: dict[int, PlantSignals] = {}
    for reply in session.get(
        coordinator.keys.plant_signals_history(), payload=encode(request), timeout=HISTORY_QUERY_TIMEOUT_S, consolidation=zenoh.ConsolidationMode.NONE
    ):
        if reply.ok is None:
            continue
        try:
            signals = decode(reply.ok.payload.to_bytes(), expected_kind="plant_signals")
        except MessageRejected as exc:
            coordinator.inbox.counter.reject(coordinator.keys.plant_signals_history(), exc)
            continue
        if signals.step >= since_step:
            found[signals.step] = signals
    return found


def step_ranges(steps: list[int]) -> str:
    """'3-5, 9' for [3, 4, 5, 9]."""
    spans: list[list[int]] = []
    for step in steps:
        if spans and step == spans[-1][1] + 1:
            spans[-1][1] = step
        else:
            spans.append([step, step])
    return ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in spans)


def resume(coordinator: Coordinator, recorder: Recorder, session: zenoh.Session) -> int:
    """Bring ``coordinator`` to where the run is; return the step it continues at."""
    out_dir = coordinator.out_dir
    recorded = read_record(out_dir)
    recorded_steps = recorded.complete_steps
    measured = set(recorded.measured_steps)
    keys, timeout_s = coordinator.keys, coordinator.settings.startup_timeout_s
    last = next((m for m in reversed(recorded.messages()) if m.kind == "plant_measurement" and m.step == recorded_steps - 1), None)
    if last is not None:  # handed to a plant started from now on (coordinator/plant_state): it continues from the record's last state
        coordinator.last_measurement = last
    if not coordinator.plant_alive:
        log.warning(
            "resuming the run at step %d of its record: waiting up to %.0f s for its plant on %s (one still running goes on from its own state, "
            "one started now from the record's)",
            recorded_steps,
            timeout_s,
            keys.prefix,
        )
    if not coordinator.wait_until(lambda: bool(coordinator.plant_alive), timeout_s):
        raise ResumeError(
            f"no plant appeared on {keys.prefix} within {timeout_s:.0f} s: a resumed coordinator goes on from the plant's state "
            f"(start it: dmpc plant {coordinator.scenario.name} ... --run-id {keys.prefix.rsplit('/', 1)[-1]}, then --resume again)"
        )
    history = fetch_plant_history(session, coordinator, max(recorded_steps - 1, 0))
    if recorded_steps > 0 and recorded_steps - 1 not in history:
        raise ResumeError(
            f"the plant on {keys.prefix} has not the building's state after step {recorded_steps - 1}, the record's last: it started anew "
            "(at step 0) before this coordinator, and a building that has left the record behind is not stepped; stop that plant, "
            "--resume again and start the plant while the coordinator waits (it takes the record's last state)"
        )
    plant_steps = recorded_steps
    while plant_steps in history or plant_steps in measured:
        plant_steps += 1
    beyond = sorted(s for s in measured | set(history) if s > plant_steps)
    if beyond:
        raise ResumeError(
            f"step {plant_steps} is in neither the record ({recorded.damage_summary() or 'not damaged'}) nor the plant's history, "
            f"which go on to step {beyond[-1]}: the building's state after it is unknown; start the run again"
        )
    fetched = [step for step in range(recorded_steps, plant_steps) if step not in measured]
    for step in fetched:
        recorder.record_missing_measurement(keys.plant_measurement(), history[step], step)
        recorder.sync(step)
    lost = recorded.steps_in_damage(plant_steps)
    if recorded.damage:
        regions = "; ".join(region.describe() for region in recorded.damage)
        refetched = len(set(fetched) & set(lost))
        log.warning(
            "the record is damaged, %s (%s): %s %s rebuilt from their plant measurements alone%s",
            recorded.damage_summary(),
            regions,
            "step" if len(lost) == 1 else "steps",
            step_ranges(lost) or "none",
            f", {refetched} of them taken from the plant's history" if refetched else "",
        )
    recorder.mark_resumed(plant_steps, coordinator.incarnation)
    recorder.flush()
    record = read_record(out_dir)
    index = RunIndex.of(record)
    run = reconstruct_run(coordinator.scenario, index, plant_steps, record.planned_steps, measured_only=set(lost))
    coordinator.restore(
        run, plant_steps, previous_rejections(out_dir / "events.jsonl"), index.measurements[plant_steps - 1].message if plant_steps > 0 else None
    )
    if coordinator.controller is not None:
        recorded_signals = {step: m.message for step, m in index.signals.items()}
        missing = [step for step in range(plant_steps) if step not in recorded_signals]
        fetched_signals = fetch_plant_signals(session, coordinator, missing[0]) if missing else {}
        coordinator.catch_up_controller(index, plant_steps, {**fetched_signals, **recorded_signals})

    # the zones still alive register again when they see this coordinator's token: wait for them
    live = set()
    for reply in session.liveliness().get(keys.zone_alive(ANY, ANY), timeout=LIVELINESS_QUERY_TIMEOUT_S):
        if reply.ok is not None:
            live.add(keys.parse(str(reply.ok.key_expr)).zone_id)
    if not coordinator.wait_until(lambda: live <= coordinator.membership.live_zones(), coordinator.settings.startup_timeout_s):
        log.warning("zones alive but not registered again: %s", ", ".join(sorted(live - coordinator.membership.live_zones())))

    alone = [s for s in range(recorded_steps, plant_steps) if applied_alone(index.measurements[s].message)]
    coordinator.events.emit(
        "coordinator_resumed",
        plant_steps,
        incarnation=coordinator.incarnation,
        recorded_steps=recorded_steps,
        steps_applied_by_plant_alone=len(alone),
        torn_bytes_dropped=recorder.torn_bytes_dropped,
        damaged_bytes_skipped=recorded.damaged_bytes,
        steps_rebuilt_from_measurements=lost,
    )
    for step in alone:
        rooms = index.measurements[step].message.rooms
        coordinator.events.emit("plant_alone", step, mode=coordinator.scenario.faults.coordinator_loss)
        for rid in sorted(r for r, room in rooms.items() if room.kpi_increments.get("fallback", 0.0) > 0.5):
            coordinator.events.emit("fallback", step, zone=rid)
    log.warning("resumed at step %d: %d steps in the record, %d applied by the plant alone", plant_steps, recorded_steps, len(alone))
    return plant_steps
