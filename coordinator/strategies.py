"""The strategies a run can use, named once for the command line, the Python API and the closed loop."""

STRATEGIES = ("rule-based", "decentralized", "centralized", "distributed")
"""Every strategy, in the order ``dmpc compare`` runs and reports them."""

ZONE_STRATEGIES = ("distributed", "decentralized")
"""The strategies whose zones run as agents on the bus (``dmpc run`` starts one process per zone, or per ``--zones-per-process``)."""

BUILDING_STRATEGIES = ("rule-based", "centralized", "excite")
"""The strategies that decide for the whole building in one place: in the in-process closed loop, or
over the bus in the coordinator's process (no zone agents), against a plant process. ``excite`` is
``dmpc excite``'s identification experiment (``dmpc.identify.excite``), not a strategy to compare."""
