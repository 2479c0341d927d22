"""The fault table (issue 26): every test marked ``fault`` injects one fault into a real run, and
this script runs them and prints what each cost (prints figures; a script, not a test).

    .venv/bin/python benchmarks/faults.py            # every fault test, the long ones too (tens of minutes)
    .venv/bin/python benchmarks/faults.py --no-long  # without the tests marked long (minutes)
    .venv/bin/python benchmarks/faults.py --smoke    # one cheap fault test: the plant killed and restarted

It runs ``pytest -m fault`` in a child process with ``DMPC_FAULT_TABLE`` naming a scratch file, to
which each fault test appends one row measured from its run's own outputs (tests/fault_table.py):
the fault, how long after its injection the run noticed it (events.jsonl's times, or the record's,
against the moment the test injected it), whether the run recovered (went on to its end) or
stopped (ended early with what it had), and how many steps the building ran that the record or
timeseries.csv lacks. It prints the table with each test's result and writes it to
``benchmarks/results/faults.json``, stamped (benchmarks/provenance.py). The exit status is 1 when a
fault test failed, or passed without recording its row.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ElementTree
from pathlib import Path

from provenance import code_version, write_results

ROOT = Path(__file__).resolve().parent.parent
SMOKE_TEST = "tests/test_faults.py::test_a_killed_plant_restarts_from_its_last_published_state"
"""The cheapest fault test: ten steps of three zones on a 6 h horizon, the plant killed once."""


def test_results(junit_xml: Path) -> dict[str, dict]:
    """Each test's result from pytest's JUnit XML: {test function name: {"result", "duration_s", "message"}}."""
    results = {}
    if not junit_xml.exists():
        return results
    for case in ElementTree.parse(junit_xml).getroot().iter("testcase"):
        result, message = "passed", ""
        for tag in ("failure", "error", "skipped"):
            found = case.find(tag)
            if found is not None:
                result = {"failure": "failed", "error": "error", "skipped": "skipped"}[tag]
                message = (found.get("message") or "").splitlines()[0][:300] if found.get("message") else ""
                break
        module = case.get("classname", "").replace(".", "/")
        results[f"{module}.py::{case.get('name')}"] = {"result": result, "duration_s": round(float(case.get("time", 0.0)), 1), "message": message}
    return results


def read_rows(table: Path) -> list[dict]:
    if not table.exists():
        return []
    return [json.loads(line) for line in table.read_text().splitlines() if line.strip()]


def merge(rows: list[dict], results: dict[str, dict]) -> list[dict]:
    """One entry per fault test run: its recorded row (or none) with the test's result."""
    by_test: dict[str, list[dict]] = {}
    for row in rows:
        by_test.setdefault(row["test"], []).append(row)
    merged = []
    for test, outcome in results.items():
        recorded = by_test.pop(test, [])
        if not recorded:
            missing = {"passed": "passed without recording its row"}.get(outcome["result"])
            merged.append(
                {
                    "test": test,
                    "fault": None,
                    "detected_after_s": None,
                    "outcome": None,
                    "steps_lost": None,
                    "note": missing or outcome["message"],
                    "result": "failed" if missing else outcome["result"],
                    "duration_s": outcome["duration_s"],
                }
            )
        for row in recorded:
            merged.append({**row, "result": outcome["result"], "duration_s": outcome["duration_s"]})
    for recorded in by_test.values():  # rows of a test the XML does not name (should not happen)
        merged += [{**row, "result": "unknown", "duration_s": None} for row in recorded]
    return merged


def print_table(entries: list[dict]) -> None:
    print(f"{'fault':72s} {'detected after':>14s}  {'outcome':9s} {'steps lost':>10s}  test")
    for e in entries:
        detected = "-" if e["detected_after_s"] is None else f"{e['detected_after_s']:.2f} s"
        lost = "-" if e["steps_lost"] is None else str(e["steps_lost"])
        name = (e["fault"] or e["test"].split("::")[-1])[:72]
        print(f"{name:72s} {detected:>14s}  {e['outcome'] or '-':9s} {lost:>10s}  {e['result']} ({e['duration_s']} s)")
        if e["note"]:
            print(f"    {e['note']}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--no-long", action="store_true", help="leave out the fault tests marked long")
    parser.add_argument("--smoke", action="store_true", help=f"one cheap fault test ({SMOKE_TEST.split('::')[-1]})")
    parser.add_argument("--out", default=None, help="write the results here (default: benchmarks/results/faults.json)")
    args = parser.parse_args()
    selection = "fault and not long" if args.no_long or args.smoke else "fault"
    version = code_version()
    with tempfile.TemporaryDirectory(prefix="dmpc-faults-") as scratch:
        table, junit = Path(scratch) / "faults.jsonl", Path(scratch) / "junit.xml"
        command = [sys.executable, "-m", "pytest", "-m", selection, "-p", "no:cacheprovider", "-n", "0", "-q", "-rfEs", f"--junitxml={junit}"]
        if args.smoke:
            command.append(SMOKE_TEST)
        print(f"code {version}; {' '.join(command[2:])}", flush=True)
        started = time.monotonic()
        pytest = subprocess.run(command, cwd=ROOT, env={**os.environ, "DMPC_FAULT_TABLE": str(table)})
        elapsed_s = time.monotonic() - started
        entries = merge(read_rows(table), test_results(junit))
    print_table(entries)
    failed = [e["test"] for e in entries if e["result"] not in ("passed", "skipped")]
    results = {
        "selection": f"pytest -m '{selection}'" + (f" {SMOKE_TEST}" if args.smoke else ""),
        "long_tests": selection == "fault",
        "pytest_exit_status": pytest.returncode,
        "elapsed_s": round(elapsed_s, 1),
        "tests": len(entries),
        "failed": failed,
        "rows": entries,
    }
    write_results("faults", results, args.smoke, args.out)
    if pytest.returncode not in (0, 5) or failed or not entries:
        named = ", ".join(failed) or f"(pytest exit status {pytest.returncode})"
        print(f"faults: {len(failed)} fault tests failed or recorded no row: {named}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
