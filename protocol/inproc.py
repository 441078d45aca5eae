"""protocol.session's ``Session`` inside one process, for tests of the distributed logic (job
server, workers, leases, resume) without processes, sockets or zenoh.

Sessions opened on the same ``Hub`` see each other's queryables and liveliness tokens, as
peers of one zenoh network do; key expressions match as zenoh's do for the keys gaitopt uses
(``*`` = one chunk, ``**`` = any number of chunks). A query is delivered to every matching
queryable's queue and waits for the first reply; like zenoh, a queryable that finalizes
without replying, or a timeout, gives an empty reply set. What is NOT modelled: link leases
and partitions (a token vanishes only by undeclare or close), access control, TLS.

    hub = Hub()
    with hub.open() as coordinator, hub.open() as worker: ...
    Worker(config, stop, open_session=hub.open_role_session)
"""
from __future__ import annotations

import itertools
import queue
import threading
from typing import Any

from .session import ClosesOnExit, Incoming, LivelinessEvent, Reply


def key_matches(pattern: str, key: str) -> bool:
    """Does the concrete ``key`` lie in key expression ``pattern`` (chunks split on '/')?"""
    def match(p: list[str], k: list[str]) -> bool:
        if not p:
            return not k
        if p[0] == "**":
            return any(match(p[1:], k[i:]) for i in range(len(k) + 1))
        return bool(k) and (p[0] == "*" or p[0] == k[0]) and match(p[1:], k[1:])
    return match(pattern.split("/"), key.split("/"))


class _Query:
    """The transport handle behind an ``Incoming``: the first reply wins, finalizing counts
    down the queryables still to answer."""

    def __init__(self, pending: "_Pending"):
        self._pending = pending

    def __enter__(self) -> "_Query":
        return self

    def __exit__(self, *exc) -> None:
        self.drop()

    def reply(self, key: str, data: bytes) -> None:
        self._pending.answer(Reply(bytes(data)))

    def reply_err(self, data: bytes) -> None:
        self._pending.answer(Reply(None, "error reply: " + bytes(data).decode("utf-8", "replace")))

    def drop(self) -> None:
        self._pending.finalize()


class _Pending:
    """One query in flight: its answer, and how many queryables have not finalized yet."""

    def __init__(self, targets: int):
        self._cond = threading.Condition()
        self._open = targets
        self._reply: Reply | None = None

    def answer(self, reply: Reply) -> None:
        with self._cond:
            if self._reply is None:
                self._reply = reply
            self._cond.notify_all()

    def finalize(self) -> None:
        with self._cond:
            self._open -= 1
            self._cond.notify_all()

    def wait(self, timeout: float) -> Reply | None:
        with self._cond:
            self._cond.wait_for(lambda: self._reply is not None or self._open <= 0, timeout)
            return self._reply


class Hub:
    """The "network" of in-process sessions: queryables, liveliness tokens and watchers."""

    def __init__(self):
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._queryables: list[tuple["InprocSession", str, str, queue.Queue]] = []
        self._tokens: dict[int, tuple["InprocSession", str]] = {}
        self._watchers: list[tuple["InprocSession", str, str, queue.Queue]] = []

    def open(self) -> "InprocSession":
        return InprocSession(self, next(self._ids))

    def open_role_session(self, role: str = "", mode: str = "", listen=(), connect=(), site=None,
                          insecure: bool = False, warn=None) -> "InprocSession":
        """``protocol.site.open_role_session``'s signature, for a Worker's ``open_session``:
        every session of the hub reaches every other, whatever the endpoints say."""
        return self.open()

    # -- used by the sessions
    def _add_queryable(self, s: "InprocSession", key: str, tag: str, inbox: queue.Queue) -> None:
        with self._lock:
            self._queryables.append((s, key, tag, inbox))

    def _request(self, key: str, payload: bytes, timeout: float) -> Reply:
        with self._lock:
            targets = [(k, tag, inbox) for _, k, tag, inbox in self._queryables if key_matches(k, key)]
        if not targets:
            return Reply(None, f"no reply on {key} (nothing answers, or it went away)")
        pending = _Pending(len(targets))
        for k, tag, inbox in targets:
            inbox.put(Incoming(tag=tag, key=key, payload=bytes(payload), _query=_Query(pending),
                               _reply_key=key))
        got = pending.wait(timeout)
        if got is None:
            return Reply(None, f"no reply on {key} (nothing answers, or it went away)")
        return got

    def _add_token(self, s: "InprocSession", key: str) -> int:
        with self._lock:
            tid = next(self._ids)
            self._tokens[tid] = (s, key)
            watchers = [(tag, inbox) for _, k, tag, inbox in self._watchers if key_matches(k, key)]
        for tag, inbox in watchers:
            inbox.put(LivelinessEvent(tag=tag, key=key, alive=True))
        return tid

    def _drop_token(self, tid: int) -> None:
        with self._lock:
            got = self._tokens.pop(tid, None)
            watchers = [] if got is None else [
                (tag, inbox) for _, k, tag, inbox in self._watchers if key_matches(k, got[1])]
        for tag, inbox in watchers:
            inbox.put(LivelinessEvent(tag=tag, key=got[1], alive=False))

    def _watch(self, s: "InprocSession", key: str, tag: str, inbox: queue.Queue) -> None:
        with self._lock:
            self._watchers.append((s, key, tag, inbox))
            present = [k for _, k in self._tokens.values() if key_matches(key, k)]
        for k in present:  # history, as zenoh's liveliness subscriber with history=True
            inbox.put(LivelinessEvent(tag=tag, key=k, alive=True))

    def _alive(self, key: str) -> list[str]:
        with self._lock:
            return [k for _, k in self._tokens.values() if key_matches(key, k)]

    def _close(self, s: "InprocSession") -> None:
        with self._lock:
            self._queryables = [q for q in self._queryables if q[0] is not s]
            self._watchers = [w for w in self._watchers if w[0] is not s]
            mine = [tid for tid, (owner, _) in self._tokens.items() if owner is s]
        for tid in mine:
            self._drop_token(tid)


class _Token:
    def __init__(self, hub: Hub, tid: int):
        self._hub, self._tid = hub, tid

    def undeclare(self) -> None:
        self._hub._drop_token(self._tid)


class InprocSession(ClosesOnExit):
    """One session on a Hub (protocol.session.Session)."""

    def __init__(self, hub: Hub, sid: int):
        self._hub = hub
        self._sid = sid
        self._closed = False

    @property
    def zid(self) -> str:
        return f"inproc-{self._sid}"

    def serve(self, key: str, tag: str, inbox: queue.Queue, complete: bool = True) -> None:
        self._hub._add_queryable(self, key, tag, inbox)

    def request(self, key: str, payload: bytes = b"", timeout: float = 5.0) -> Reply:
        if self._closed:
            return Reply(None, "session closed")
        return self._hub._request(key, payload, timeout)

    def token(self, key: str) -> Any:
        return _Token(self._hub, self._hub._add_token(self, key))

    def undeclare(self, entity: Any) -> None:
        entity.undeclare()

    def watch_liveliness(self, key: str, tag: str, inbox: queue.Queue) -> None:
        self._hub._watch(self, key, tag, inbox)

    def alive_tokens(self, key: str, timeout: float = 2.0) -> list[str]:
        return self._hub._alive(key)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._hub._close(self)
