"""Run a real dmpc process whose Zenoh session notes what it declares, puts and asks, for
tests/test_process_shape.py:

    python tests/record_declarations.py LOG -- zone six_rooms --zone room3 ...

Everything is the real process (``dmpc.cli``); its session (``dmpc.bus.open_session``) is wrapped
so that every ``declare_subscriber``, ``declare_publisher``, ``declare_queryable``, ``put``, ``get``
and liveliness ``declare_token``, ``declare_subscriber`` and ``get`` appends one JSON line
``[what, key]`` to LOG (``subscribes``, ``publishers``, ``serves``, ``puts``, ``queries``,
``tokens``, ``watches``, ``liveliness_queries``), in the order they are made.
"""

from __future__ import annotations

import json
import sys
import threading


class Note:
    def __init__(self, path: str):
        self._file = open(path, "a", buffering=1)
        self._lock = threading.Lock()

    def __call__(self, what: str, key) -> None:
        with self._lock:
            self._file.write(json.dumps([what, str(key)]) + "\n")


class RecordingLiveliness:
    def __init__(self, liveliness, note: Note):
        self._liveliness, self._note = liveliness, note

    def declare_token(self, key, *args, **kwargs):
        self._note("tokens", key)
        return self._liveliness.declare_token(key, *args, **kwargs)

    def declare_subscriber(self, key, *args, **kwargs):
        self._note("watches", key)
        return self._liveliness.declare_subscriber(key, *args, **kwargs)

    def get(self, key, *args, **kwargs):
        self._note("liveliness_queries", key)
        return self._liveliness.get(key, *args, **kwargs)


class RecordingSession:
    """A real session that notes every declaration, put and query made through it."""

    def __init__(self, session, note: Note):
        self._session, self._note = session, note

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return self._session.__exit__(*exc)

    def declare_subscriber(self, key, *args, **kwargs):
        self._note("subscribes", key)
        return self._session.declare_subscriber(key, *args, **kwargs)

    def declare_publisher(self, key, *args, **kwargs):
        self._note("publishers", key)
        return self._session.declare_publisher(key, *args, **kwargs)

    def declare_queryable(self, key, *args, **kwargs):
        self._note("serves", key)
        return self._session.declare_queryable(key, *args, **kwargs)

    def put(self, key, *args, **kwargs):
        self._note("puts", key)
        return self._session.put(key, *args, **kwargs)

    def get(self, key, *args, **kwargs):
        self._note("queries", key)
        return self._session.get(key, *args, **kwargs)

    def liveliness(self):
        return RecordingLiveliness(self._session.liveliness(), self._note)

    def __getattr__(self, name):
        return getattr(self._session, name)


def main(argv: list[str]) -> int:
    log, separator, *args = argv
    assert separator == "--", "usage: record_declarations.py LOG -- DMPC ARGS"
    import dmpc.bus as bus  # before any process module binds open_session

    note = Note(log)
    real_open = bus.open_session
    bus.open_session = lambda config: RecordingSession(real_open(config), note)
    from dmpc.cli import main as dmpc_main

    return dmpc_main(args)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
