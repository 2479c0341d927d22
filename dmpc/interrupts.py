"""Ctrl-C and SIGTERM for a dmpc process: one place that turns either signal into :class:`Interrupted`.

Python runs a signal's handler only between bytecodes of the main thread, and inside an IPOPT solve
CasADi calls it, catches the :class:`Interrupted` it raises and turns it into a failed solve that
the caller would carry on from. The handler therefore also remembers the signal, and
:func:`raise_if_interrupted`, called after every solve, raises it again where CasADi cannot catch
it. Code that a signal cannot reach at all for long (a CasADi solver's build holds the interpreter)
is bounded by :func:`exits_soon_after_a_signal` in commands that have nothing to save.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading

INTERRUPT_GRACE_S = 3.0
"""How long after SIGTERM or Ctrl-C a command with nothing to save (``check``, an in-process ``run``)
leaves Python to stop it before it exits regardless."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived; ``exit_status`` is the shell's for it (130, 143)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


_received: int | None = None
"""The first SIGINT or SIGTERM this process got through :func:`on_signal`, or None."""


def on_signal(signum: int, frame=None) -> None:
    """The handler of SIGINT and SIGTERM (:func:`install`): remember the signal and raise. From then on
    both are ignored: Ctrl-C pressed again would break into the process's orderly stop (a run
    directory being written) or, once the interpreter shuts down, kill it with no status of its own;
    the first is raised again after every solve that swallows it."""
    global _received
    if _received is not None:
        return
    _received = signum
    for other in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(other) is on_signal:
            signal.signal(other, signal.SIG_IGN)
    raise Interrupted(signum)


def install(signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)) -> None:
    """Make ``signals`` raise :class:`Interrupted` in the main thread (and be remembered)."""
    for signum in signals:
        signal.signal(signum, on_signal)


def received() -> int | None:
    """The signal that interrupted this process, or None."""
    return _received


def raise_if_interrupted() -> None:
    """After a solve: raise the interrupt a solver swallowed (a flag read: nothing when none came)."""
    if _received is not None:
        raise Interrupted(_received)


@contextlib.contextmanager
def exits_soon_after_a_signal(grace_s: float = INTERRUPT_GRACE_S, stream=None):
    """Within this block, SIGTERM or SIGINT ends the process at most about ``grace_s`` after it
    arrives, for code with nothing to save. The signal's wakeup byte reaches a watchdog thread at
    once, whatever the main thread does; if the process still runs ``grace_s`` later (a solver's
    build held the interpreter), the watchdog exits with the signal's status. A block that ends
    normally after a signal raises :class:`Interrupted`: the run it held was interrupted, even if
    the signal landed where a solver swallowed it."""
    import socket

    stream = stream if stream is not None else sys.stderr
    receiver, sender = socket.socketpair()
    sender.setblocking(False)
    previous = signal.set_wakeup_fd(sender.fileno(), warn_on_full_buffer=False)
    ended = threading.Event()

    def watch() -> None:
        while True:
            try:
                byte = receiver.recv(1)
            except OSError:
                return
            if not byte:  # the block ended: the socket pair is closed
                return
            if byte[0] in (signal.SIGTERM, signal.SIGINT):
                break
        if ended.wait(grace_s):  # the block ended in time: the interrupt is being handled
            return
        name = signal.Signals(byte[0]).name
        print(f"\ndmpc: interrupted ({name}); exited {grace_s:g} s after it without waiting for the solver that held the process", file=stream, flush=True)
        os._exit(128 + byte[0])

    watchdog = threading.Thread(target=watch, name="interrupt-watchdog", daemon=True)
    watchdog.start()
    try:
        yield
        raise_if_interrupted()
    finally:
        ended.set()
        signal.set_wakeup_fd(previous)
        sender.close()
        receiver.shutdown(socket.SHUT_RDWR)
        watchdog.join(timeout=1.0)
        receiver.close()
