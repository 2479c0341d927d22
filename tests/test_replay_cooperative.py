"""A cooperative run over the bus ([admm] thermal_coupling = "cooperative", two rooms as separate zone
processes): the zones' cost gradients travel with their trajectories and are in the record, each zone
solved with the gradient its neighbour published in the iteration before, ``replay --zone`` re-solves
a zone with the recorded gradients and gets its recorded answer, and ``replay --check`` finds the
in-process run (the same zone code, no bus) doing what the processes did."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from dmpc.records.reconstruct import RunIndex
from dmpc.records.record import read_record
from dmpc.records.resolve import format_resolve, resolve_zone
from processes import processes_mentioning
from test_cooperative import two_rooms

pytestmark = pytest.mark.multiprocess

STEPS = 3


def dmpc(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dmpc.cli", *args], capture_output=True, text=True, timeout=600)


def test_a_cooperative_run_records_its_gradients_and_replays_from_them(tmp_path):
    scenario = two_rooms("cooperative", max_iterations=4)
    step_factor = scenario.admm.sensitivity_step
    assert 0 < step_factor < 1, "the default damps: the replay has to take the zone's own gradient before too"
    path, out = tmp_path / "two_rooms.json", tmp_path / "run"
    path.write_text(json.dumps(scenario.model_dump(mode="json")))
    done = dmpc("run", str(path), "--days", repr(STEPS * scenario.sampling_s / 86400), "--out", str(out), "--no-plots")
    assert done.returncode == 0, done.stderr[-3000:]
    record = read_record(out / "record.msgpack")
    index = RunIndex.of(record)
    temperatures = {key: r.message for key, r in index.temperatures.items()}
    assert {z for (_, _, z), m in temperatures.items() if m.cost_gradients is not None and m.cost_gradients.to_neighbours_per_K} == {"room3", "room4"}
    # each zone's solve used the neighbour's gradient of the iteration before, mixed with its own gradient before
    checked = 0
    for (step, iteration, zone), message in temperatures.items():
        other = "room3" if zone == "room4" else "room4"
        before, own_before = temperatures.get((step, iteration - 1, other)), temperatures.get((step, iteration - 1, zone))
        if iteration > 1 and before is not None and own_before is not None and before.cost_gradients.to_neighbours_per_K is not None:
            expected = step_factor * before.cost_gradients.to_neighbours_per_K[zone] + (1 - step_factor) * own_before.cost_gradients.on_own_air_per_K
            np.testing.assert_allclose(message.cost_gradients.on_own_air_per_K, expected, rtol=0, atol=1e-12)
            checked += 1
    assert checked, "no iteration after the first: the exchange of gradients was not exercised"

    step, iteration = max((s, k) for s, k, z in index.temperatures if z == "room4" and k > 1)
    again = resolve_zone(record, "room4", step, iteration)
    print(format_resolve(again))
    assert any(line.startswith("neighbours' cost gradient on room4's air: room3's of step") for line in again.inputs_from), again.inputs_from
    assert again.gradient_max_abs_diff_per_K is not None and again.gradient_max_abs_diff_per_K < 1e-12
    assert again.success and again.cca_max_abs_diff_kg_s < 1e-4 and again.temperature_max_abs_diff_K < 1e-3

    check = dmpc("replay", str(out), "--check")
    assert check.returncode == 0, check.stdout[-3000:] + check.stderr[-2000:]
    assert "every step matches the record" in check.stdout, check.stdout[-2000:]
    assert processes_mentioning(str(out)) == []
