"""A simulated year of the six-room building at a coarse step, run over the bus: its record comes in
daily segments, all but the last compressed, and inspect, replay (re-publish and --check) and the
dashboard read it whole."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from dmpc.records.record import read_record

SAMPLING_S = 21600.0  # four steps a day: a year is 1,460 steps
STEPS = 365 * 4


def dmpc(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dmpc.cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def year(tmp_path_factory) -> Path:
    """A year of six_rooms under the rule-based controller over the bus (plant and coordinator as processes)."""
    root = tmp_path_factory.mktemp("year")
    scenario = Path(__file__).resolve().parent.parent / "scenarios" / "six_rooms.toml"
    (root / "year.toml").write_text(
        f'extends = "{scenario.as_posix()}"\nname = "six_rooms_year"\nsampling_s = {SAMPLING_S}\nhorizon_steps = 4\nduration_days = 365\n'
    )
    out = root / "run"
    done = dmpc("run", str(root / "year.toml"), "--strategy", "rule-based", "--bus", "--out", str(out), "--no-plots")
    assert done.returncode == 0, done.stderr[-3000:]
    return out


@pytest.mark.long
def test_a_year_is_recorded_in_daily_segments_and_read_whole(year):
    segments = sorted(p.name for p in year.iterdir() if p.name.startswith("record"))
    assert len(segments) == 365 and segments[-1] == "record.msgpack.gz" and segments[-2] == "record-0364.msgpack", segments[-3:]
    assert all(name.endswith(".gz") for name in segments if name != "record-0364.msgpack"), "every ended segment compressed"
    record = read_record(year)
    assert not record.damage and record.torn_tail_bytes == 0
    assert record.complete_steps == STEPS and record.sync_steps == list(range(STEPS))
    raw = sum(len(f.get("payload", b"")) for f in record.frames)
    assert record.size_bytes < raw / 3, f"compressed: {record.size_bytes} bytes on disk for {raw} bytes of payloads"

    inspected = dmpc("inspect", str(year))
    assert inspected.returncode == 0, inspected.stdout[-2000:] + inspected.stderr[-2000:]
    assert "in 365 segments (364 compressed)" in inspected.stdout
    assert f"steps     {STEPS} of {STEPS} completed" in inspected.stdout

    checked = dmpc("replay", str(year), "--check")
    assert checked.returncode == 0, checked.stdout[-2000:] + checked.stderr[-2000:]
    assert "every step matches the record" in checked.stdout and f"{STEPS} of {STEPS} planned steps" in checked.stdout

    replayed = dmpc("replay", str(year), "--as-fast-as-possible")
    assert replayed.returncode == 0, replayed.stderr[-2000:]
    messages = sum(1 for f in record.frames if "payload" in f)
    assert f"replayed {messages} messages" in replayed.stdout + replayed.stderr

    from dmpc.dashboard.sources import open_finished

    view = open_finished(year)
    assert view.step_now == STEPS and len(view.steps) == STEPS
