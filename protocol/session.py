"""What a session offers the services, apart from how it is carried: the ``Session`` interface
and the values that cross it. protocol/transport.py implements it over Zenoh (the one module
that imports zenoh), protocol/inproc.py inside one process (for tests of the distributed
logic without processes or sockets).

- ``Session.serve(key, tag, inbox)``: a queryable whose queries are handed, as ``Incoming``
  items, to the caller's thread-safe ``queue.Queue``; the owner replies from its own thread
  with ``Incoming.reply`` (which always finalizes the query). No gaitopt logic runs in a
  transport callback (a request's replies are only queued there).
- ``Session.request(key, payload, timeout)``: one query; an empty reply set, an error reply or
  a timeout are failures (``Reply.data is None`` and ``Reply.reason`` says why). It returns
  within its timeout plus a short grace, whatever the transport does.
- liveliness tokens, and a watcher that forwards their appearing / vanishing to a queue.
- ``StopFlag``: SIGTERM/SIGINT set an event instead of raising, so loops end and close cleanly;
  a process still running STOP_GRACE_S after the signal prints every thread's stack and exits
  1, and SIGUSR1 prints them at any time (how to see where a service hangs).
"""
from __future__ import annotations

import faulthandler
import queue
import signal
import sys
import threading
from dataclasses import dataclass
from typing import Any, Protocol


@dataclass(frozen=True)
class Reply:
    """Outcome of ``Session.request``: data (bytes) on success, else None and a reason."""

    data: bytes | None
    reason: str = ""


@dataclass
class Incoming:
    """A query handed to the owner's queue. ``reply``/``reply_error`` finalize it (exactly
    once; later calls do nothing). ``_query`` is the transport's handle: reply(key, data),
    reply_err(data), drop(), and a context manager whose exit finalizes it."""

    tag: str
    key: str
    payload: bytes
    _query: Any
    _reply_key: str
    _done: bool = False
    held: bool = False  # the owner keeps it to answer later (a parked lease request)

    def reply(self, data: bytes) -> None:
        self._finish(data, error=False)

    def reply_error(self, data: bytes) -> None:
        self._finish(data, error=True)

    def drop(self) -> None:
        """Finalize without a reply (the querier then sees an empty reply set)."""
        if not self._done:
            self._done = True
            try:
                self._query.drop()
            except Exception:  # session already closed
                pass

    def _finish(self, data: bytes, error: bool) -> None:
        if self._done:
            return
        self._done = True
        try:
            with self._query:  # __exit__ drops the query = final reply (zenoh #1409)
                if error:
                    self._query.reply_err(data)
                else:
                    self._query.reply(self._reply_key, data)
        except Exception:  # the querier is gone or the session closed: nothing to tell
            pass


@dataclass(frozen=True)
class LivelinessEvent:
    """A worker token appeared (alive=True) or disappeared (alive=False)."""

    tag: str
    key: str
    alive: bool


class Session(Protocol):
    """The session interface the coordinator and the workers use (module doc)."""

    @property
    def zid(self) -> str: ...

    def serve(self, key: str, tag: str, inbox: "queue.Queue", complete: bool = True) -> None: ...

    def request(self, key: str, payload: bytes = b"", timeout: float = 5.0) -> Reply: ...

    def token(self, key: str) -> Any: ...

    def undeclare(self, entity: Any) -> None: ...

    def watch_liveliness(self, key: str, tag: str, inbox: "queue.Queue") -> None: ...

    def alive_tokens(self, key: str, timeout: float = 2.0) -> list[str]: ...

    def close(self) -> None: ...

    def __enter__(self) -> "Session": ...

    def __exit__(self, *exc) -> None: ...


class ClosesOnExit:
    """``with session:`` always closes it (a zenoh session left open can hang the interpreter
    at exit); the base of both Session implementations."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: s a service may take to stop after SIGTERM/SIGINT before it prints every thread's stack and
#: exits 1: systemd's default TimeoutStopSec (90 s), after which it would SIGKILL without a word.
#: The services pass their own, below their units' TimeoutStopSec (deploy/systemd/).
STOP_GRACE_S = 90.0


class StopFlag:
    """An event set by SIGTERM/SIGINT (installed only in the main thread). The first signal
    also arms a watchdog (faulthandler's own thread, so it fires even if the main thread is
    stuck in a call that never returns): if the process is still alive ``grace_s`` later it
    prints every thread's stack to stderr and exits with status 1. SIGUSR1 prints the stacks
    at any time and the process carries on (``kill -USR1 PID``). ``grace_s=None``: no
    watchdog.

    The handler takes no lock: Python runs it in the main thread between bytecodes, possibly
    while that thread holds the Event's own lock inside ``wait()``, so ``Event.set()`` there
    can deadlock (seen: 8 of 20 SIGTERMs hung a loop of ``wait(0)``). It sets a flag and puts
    the signal on a SimpleQueue (whose put is reentrant); a helper thread sets the Event."""

    def __init__(self, install: bool = True, grace_s: float | None = STOP_GRACE_S):
        self.event = threading.Event()
        self.signal_name = ""
        self.grace_s = grace_s
        self._signalled = False
        self._signals: "queue.SimpleQueue[int]" = queue.SimpleQueue()
        if install and threading.current_thread() is threading.main_thread():
            threading.Thread(target=self._relay, name="stop-signal", daemon=True).start()
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, self._on_signal)
            faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)

    def _on_signal(self, signum, _frame) -> None:
        first = not self._signalled
        self.signal_name = signal.Signals(signum).name
        self._signalled = True
        if first and self.grace_s is not None:
            faulthandler.dump_traceback_later(self.grace_s, exit=True, file=sys.stderr)
        self._signals.put(signum)

    def _relay(self) -> None:
        self._signals.get()
        self.event.set()

    def is_set(self) -> bool:
        return self._signalled or self.event.is_set()

    def set(self) -> None:
        self.event.set()

    def wait(self, seconds: float) -> bool:
        """Sleep up to ``seconds``, waking early when stopped; True if stopped."""
        return self._signalled or self.event.wait(max(0.0, seconds))
