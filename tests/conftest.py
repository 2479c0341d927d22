"""Fixtures shared by the test modules (pytest finds this file; tests/ is on sys.path for the
plain helper modules such as processes.py)."""

from __future__ import annotations

import pytest

from dmpc.scenarios.schema import load_scenario

PROCESS_MARKERS = ("multiprocess", "container")  # "long" tests that start processes are marked multiprocess too
LIGHT_PROCESS_MODULES = {
    "test_bus_delivery",
    "test_deployment",
    "test_fmu_plant",
    "test_messages_bus",
    "test_process_shape",
    "test_replay_cooperative",
    "test_run_keys",
    "test_security",
}
"""Modules whose processes are few and mostly idle (single processes refusing input, one- and
two-room FMU runs, a few sessions exchanging messages): they run beside the in-process tests, at the
same time as the process group, and no deadline of theirs is near what they take."""


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (``-n 2 --dist loadgroup``, pyproject.toml): every test of a module that
    starts real multi-zone runs runs on one worker, one after another, as the suite always ran them
    (their deadlines were set for a machine doing one such run at a time, and a module's fixtures,
    such as a recorded run, are then built once); the in-process tests and the light process modules
    (LIGHT_PROCESS_MODULES) share out over the other worker."""
    with_processes = {item.module.__name__ for item in items if any(item.get_closest_marker(m) for m in PROCESS_MARKERS)}
    process_group = set()
    for item in items:
        if item.module.__name__ in LIGHT_PROCESS_MODULES:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))  # its module fixtures built once
        elif item.module.__name__ in with_processes:
            item.add_marker(pytest.mark.xdist_group("processes"))
            process_group.add(item.nodeid)
    # the process group is the longest single unit of work: first, so that its worker starts on it at once
    items.sort(key=lambda item: item.nodeid not in process_group)


@pytest.fixture(scope="module")
def scenario():
    """The packaged six-room reference scenario, loaded once per test module (a module that changes
    it changes only its own copy)."""
    return load_scenario("six_rooms")
