"""Fixtures shared by the test modules (pytest finds this file; tests/ is on sys.path for the
plain helper modules such as processes.py)."""

from __future__ import annotations

import pytest

from dmpc.scenarios.schema import load_scenario

PROCESS_MARKERS = ("multiprocess", "container")  # "long" tests that start processes are marked multiprocess too


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (``-n 2 --dist loadgroup``, pyproject.toml): every test of a module that
    starts real processes runs on one worker, one after another, as the suite always ran them (their
    deadlines were set for a machine doing one such run at a time, and a module's fixtures, such as
    a recorded run, are then built once); the in-process tests share out over the other worker."""
    with_processes = {item.module.__name__ for item in items if any(item.get_closest_marker(m) for m in PROCESS_MARKERS)}
    for item in items:
        if item.module.__name__ in with_processes:
            item.add_marker(pytest.mark.xdist_group("processes"))


@pytest.fixture(scope="module")
def scenario():
    """The packaged six-room reference scenario, loaded once per test module (a module that changes
    it changes only its own copy)."""
    return load_scenario("six_rooms")
