"""The run's own errors, apart from the bus, so that what writes a run directory needs no Zenoh."""


class RunAborted(RuntimeError):
    """The run cannot go on (a member no fallback covers is gone, or never came): one line saying
    who and why, for the user; the run directory is still written."""


class PlantLost(RunAborted):
    """The plant did not answer a trigger in time: the run stops without telling its members to stop,
    so that ``dmpc coordinator --resume RUN_DIR`` continues it with the zones still waiting and the
    steps the plant ran alone meanwhile."""
