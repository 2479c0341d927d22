"""Benchmark: where a control message's time goes on its way through the bus (a script, not a test).

    python benchmarks/bus_path.py                  # 1, 6, 24, 48 and 96 zones
    python benchmarks/bus_path.py --zones 6 --round-trips 2000
    python benchmarks/bus_path.py --smoke          # seconds: 6 zones, 100 round trips, 50 codec calls

Results: benchmarks/results/bus_path.json, stamped (benchmarks/provenance.py).

1. The codec, in this process, per message of the ADMM loop: building it (pydantic validation of
   its fields and arrays), ``encode`` (msgpack of its fields with the array ext type), ``decode``
   (msgpack + array ext + validation) and, for the coordinator's iteration message (every zone's
   dual, one global CCA per circuit of 24 zones), the same with Z zones; each in a hot loop, and
   right after the thread slept 3 ms, as every call in the ADMM loop is made (the process wakes up
   to a message among seven others on two cores: its caches hold what the others ran). With Z zones every
   iteration the coordinator builds and encodes one iteration message, which each of the Z zones
   decodes, and decodes 2 Z zone messages.
2. The round trip through Zenoh between this process and a child (``python -P``, peers on a
   loopback tcp endpoint, as ``dmpc run`` starts them), one message each way:

   - ``zenoh, direct``: bytes echoed from a callback that zenoh runs on its own thread
     (``Callback(indirect=False)``): what the network stack and Zenoh's routing cost.
   - ``zenoh, python thread``: the same with zenoh-python's default callback, which hands each
     sample to a Python thread of the subscriber's: one thread wake-up more per hop.
   - ``codec in the callback``: the messages of ``dmpc`` below, decoded, built and encoded in
     zenoh-python's callback thread; this process's thread takes the decoded answer from a queue.
   - ``dmpc``: what the processes do, through :func:`dmpc.runtime.declare_listeners`, an
     :class:`~dmpc.runtime.Inbox` and the process's own thread: this process builds, encodes and
     puts a coordinator iteration message for Z zones; the child's inbox decodes it, its thread
     takes it, builds, encodes and puts a zone's CCA copy; this process's inbox decodes that and
     its thread takes it.

   The difference between the first two is the thread wake-ups zenoh-python adds, the third adds
   the codec (part 1), the last the hand-off from the callback to the process's own thread in the
   zone (the child), which wakes up, builds and answers.

Timings depend on the machine's load: print ``uptime`` beside them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROLE_FLAG = "--echo"
HORIZON = 96
COLLOCATION_POINTS = 3
ZONES_PER_CIRCUIT = 24
MODES = ("zenoh, direct", "zenoh, python thread", "codec in the callback", "dmpc")


def messages(zones: int, incarnation: str):
    """Builders of the loop's messages with ``zones`` zones: (name, kind, build)."""
    from dmpc.messages import COORDINATOR_SENDER, CoordinatorIteration, ZoneCca, ZoneTemperature

    rng = np.random.default_rng(0)
    common = dict(sender="room1", incarnation=incarnation, step=5, iteration=2, zone_id="room1")
    trajectory = 290.0 + rng.random((HORIZON, COLLOCATION_POINTS))
    cca = 0.1 * rng.random(HORIZON)
    circuits = {f"circuit{c}": 0.1 * rng.random(HORIZON) for c in range(max(1, -(-zones // ZONES_PER_CIRCUIT)))}
    duals = {f"room{z}": rng.random(HORIZON) for z in range(1, zones + 1)}
    return [
        ("zone temperature", "zone_temperature", lambda: ZoneTemperature(**common, initial_K=293.0, trajectory_K=trajectory)),
        (
            "zone CCA copy",
            "zone_cca",
            lambda: ZoneCca(
                **common,
                circuit_id="circuit0",
                mass_flow_kg_s=cca,
                objective=1.0,
                solve_time_s=0.1,
                solver_status="Solve_Succeeded",
                solver_success=True,
                solver_iterations=5,
            ),
        ),
        (
            f"coordinator iteration, {zones} zones",
            "coordinator_iteration",
            lambda: CoordinatorIteration(
                sender=COORDINATOR_SENDER,
                incarnation=incarnation,
                step=5,
                iteration=2,
                global_cca_kg_s=circuits,
                duals=duals,
                primal_residual_kg_s=0.1,
                dual_residual_kg_s=0.1,
                nash_residual_K=0.1,
                status="continue",
                next_iteration=3,
                missing_zones=[],
            ),
        ),
    ]


def _per_call_us(function, repeats: int) -> float:
    function()
    started = time.perf_counter()
    for _ in range(repeats):
        function()
    return (time.perf_counter() - started) / repeats * 1e6


COLD_SLEEP_S = 0.003
"""How long the thread sleeps before each call of a cold codec figure: about a zone's wait for the
next iteration message with the solves taken out."""


def _after_sleep_us(function, repeats: int) -> float:
    """Median time of one call made right after the thread slept COLD_SLEEP_S, as every call in the
    loop is: a process wakes up to one message, handles it and sleeps again while the others run."""
    times = []
    for _ in range(repeats):
        time.sleep(COLD_SLEEP_S)
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return statistics.median(times) * 1e6


def codec_figures(zones: int, repeats: int, cold_repeats: int) -> list[dict]:
    from dmpc.messages import decode, encode, new_incarnation

    rows = []
    for name, kind, build in messages(zones, new_incarnation()):
        message = build()
        payload = encode(message)
        row = {"message": name, "bytes": len(payload)}
        for step, function in (("build", build), ("encode", lambda: encode(message)), ("decode", lambda: decode(payload, expected_kind=kind))):
            row[f"{step}_us"] = _per_call_us(function, repeats)
            row[f"{step}_after_sleep_us"] = _after_sleep_us(function, cold_repeats)
        rows.append(row)
    return rows


def echo(mode: str, prefix: str, endpoint: str) -> None:
    """The child: answers every coordinator iteration message with a zone's CCA copy, until stdin closes."""
    import threading

    import zenoh
    from contextlib import ExitStack

    from dmpc.bus import open_session, publication, zenoh_config
    from dmpc.messages import BusKeys, ZoneCca, decode, encode, new_incarnation
    from dmpc.messages.roles import Role
    from dmpc.runtime import Inbox, declare_listeners

    keys = BusKeys(prefix)
    incarnation = new_incarnation()
    with open_session(zenoh_config("peer", connect=[endpoint], multicast=False)) as session, ExitStack() as stack:
        publisher = stack.enter_context(session.declare_publisher(keys.zone_cca("room1"), **publication("zone_cca")))
        if mode == "dmpc":
            inbox = Inbox(keys)
            declare_listeners(stack, session, Role("zone", "room1", subscribes=(keys.coordinator_iteration(),)), inbox)

            def answer() -> None:
                cca = np.full(HORIZON, 0.05)
                while True:
                    update = inbox.get()
                    reply = ZoneCca(
                        sender="room1",
                        incarnation=incarnation,
                        step=update.step,
                        iteration=update.iteration,
                        zone_id="room1",
                        circuit_id="circuit0",
                        mass_flow_kg_s=cca,
                        objective=1.0,
                        solve_time_s=0.0,
                        solver_status="Solve_Succeeded",
                        solver_success=True,
                        solver_iterations=5,
                    )
                    publisher.put(encode(reply))

            threading.Thread(target=answer, daemon=True).start()
        elif mode == "codec in the callback":
            build_reply = messages(1, incarnation)[1][2]

            def on_sample(sample: zenoh.Sample) -> None:
                decode(sample.payload.to_bytes(), expected_kind="coordinator_iteration")
                publisher.put(encode(build_reply()))

            stack.enter_context(session.declare_subscriber(keys.coordinator_iteration(), on_sample))
        else:
            reply = encode(messages(1, incarnation)[1][2]())
            handler = zenoh.handlers.Callback(lambda sample: publisher.put(reply), indirect=mode == "zenoh, python thread")
            stack.enter_context(session.declare_subscriber(keys.coordinator_iteration(), handler))
        print("ready", flush=True)
        sys.stdin.read()


def round_trips(mode: str, zones: int, count: int) -> list[float]:
    """Round-trip times (s) of ``count`` iteration messages for ``zones`` zones answered by the child in ``mode``."""
    import queue

    import zenoh
    from contextlib import ExitStack

    from dmpc.bus import free_local_endpoint, open_session, publication, zenoh_config
    from dmpc.messages import ANY, BusKeys, decode, encode, new_incarnation
    from dmpc.messages.roles import Role
    from dmpc.runtime import Inbox, declare_listeners

    keys = BusKeys(f"dmpc/bus-path/{new_incarnation()}")
    endpoint = free_local_endpoint()
    build = messages(zones, new_incarnation())[2][2]
    times = []
    with open_session(zenoh_config("peer", listen=[endpoint], multicast=False)) as session, ExitStack() as stack:
        publisher = stack.enter_context(session.declare_publisher(keys.coordinator_iteration(), **publication("coordinator_iteration")))
        if mode == "dmpc":
            inbox = Inbox(keys)
            declare_listeners(stack, session, Role("coordinator", "coordinator", subscribes=(keys.zone_cca(ANY),)), inbox)
            receive = inbox.get
        else:
            arrived: queue.SimpleQueue = queue.SimpleQueue()
            if mode == "codec in the callback":
                handler = lambda sample: arrived.put(decode(sample.payload.to_bytes(), expected_kind="zone_cca"))  # noqa: E731
            else:
                handler = zenoh.handlers.Callback(lambda sample: arrived.put(sample), indirect=mode == "zenoh, python thread")
            stack.enter_context(session.declare_subscriber(keys.zone_cca(ANY), handler))
            payload = encode(build())

            def receive(timeout: float) -> object:
                try:
                    return arrived.get(timeout=timeout)
                except queue.Empty:
                    return None

        child = subprocess.Popen(
            [sys.executable, "-P", str(Path(__file__).resolve()), ROLE_FLAG, mode, keys.prefix, endpoint],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        try:
            if child.stdout.readline().strip() != "ready":
                raise RuntimeError("the echo child did not start")
            deadline = time.monotonic() + 10.0
            while not publisher.matching_status.matching:  # start-up only: until the child's subscriber is seen
                if time.monotonic() > deadline:
                    raise RuntimeError("the echo child's subscriber never matched")
                time.sleep(0.01)
            for _ in range(count + count // 10):  # the first tenth warms up
                started = time.perf_counter()
                publisher.put(payload if mode.startswith("zenoh") else encode(build()))
                if receive(timeout=5.0) is None:
                    raise RuntimeError("no answer from the echo child within 5 s")
                times.append(time.perf_counter() - started)
        finally:
            child.stdin.close()
            child.wait(timeout=10)
    return times[count // 10 :]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--zones", type=int, action="append", help="zones of the coordinator's message (repeatable; default 1, 6, 24, 48, 96)")
    parser.add_argument("--round-trips", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=500, help="calls per codec figure (those after a sleep: a fifth of it)")
    parser.add_argument("--smoke", action="store_true", help="seconds: 6 zones, 100 round trips, 50 codec calls")
    parser.add_argument("--out", default=None, help="write the figures here (default: benchmarks/results/bus_path.json)")
    args = parser.parse_args()
    if args.smoke:
        args.zones, args.round_trips, args.repeats = args.zones or [6], 100, 50
    zone_counts = args.zones or [1, 6, 24, 48, 96]
    print(f"load: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f} on {os.cpu_count()} cores")
    result = {"load_before": os.getloadavg(), "codec": {}, "round_trip": {}}
    print(f"codec, per message (us): in a hot loop / right after a {COLD_SLEEP_S * 1e3:.0f} ms sleep, as in the ADMM loop")
    print(f"  {'message':36s} {'bytes':>7s} {'build':>15s} {'encode':>15s} {'decode':>15s}")
    for zones in zone_counts:
        rows = codec_figures(zones, args.repeats, max(args.repeats // 5, 1))
        result["codec"][zones] = rows
        for row in rows if zones == zone_counts[0] else rows[2:]:
            figures = "".join(f" {row[f'{step}_us']:6.1f} / {row[f'{step}_after_sleep_us']:6.1f}" for step in ("build", "encode", "decode"))
            print(f"  {row['message']:36s} {row['bytes']:7d}{figures}")
    print("round trip through Zenoh, median / p90 (us):")
    for zones in zone_counts:
        for mode in MODES if zones == zone_counts[0] else ("dmpc",):
            times = round_trips(mode, zones, args.round_trips)
            ordered = sorted(times)
            figures = {"median_us": statistics.median(ordered) * 1e6, "p90_us": ordered[int(0.9 * (len(ordered) - 1))] * 1e6}
            result["round_trip"][f"{mode}, {zones} zones"] = figures
            print(f"  {mode:22s} {zones:3d} zones  {figures['median_us']:8.1f} / {figures['p90_us']:8.1f}")
    from provenance import write_results

    result["load_after"] = os.getloadavg()
    write_results("bus_path", result, args.smoke, args.out)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == ROLE_FLAG:
        echo(sys.argv[2], sys.argv[3], sys.argv[4])
    else:
        main()
