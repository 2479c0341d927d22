"""The run's own errors, apart from the bus, so that what writes a run directory needs no Zenoh."""


class RunAborted(RuntimeError):
    """The run cannot go on (a member no fallback covers is gone, or never came): one line saying
    who and why, for the user; the run directory is still written."""
