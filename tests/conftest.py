"""Fixtures shared by the test modules (pytest finds this file; tests/ is on sys.path for the
plain helper modules such as processes.py)."""

from __future__ import annotations

import pytest

from dmpc.scenarios.schema import load_scenario


@pytest.fixture(scope="module")
def scenario():
    """The packaged six-room reference scenario, loaded once per test module (a module that changes
    it changes only its own copy)."""
    return load_scenario("six_rooms")
