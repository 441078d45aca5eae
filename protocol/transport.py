"""The one module of gaitopt that imports zenoh (1.x API): protocol.session's ``Session`` over
Zenoh.

- ``open_session(mode, listen, connect)``: multicast scouting off, explicit endpoints, a short
  link lease (so a frozen or partitioned peer's liveliness tokens vanish in ~2-3 s); a context
  manager that always closes (a session left open can hang the interpreter at exit).
- ``ZenohSession.serve``: nothing is done inside a zenoh callback: a daemon pump thread reads
  the queryable's channel and forwards each query to the owner's queue as an ``Incoming``.
  The one callback is ``request``'s, which only queues a reply for the caller's thread.
  A session still open when the interpreter exits is closed by an atexit hook, and its pump
  threads joined: a daemon thread still blocked in a zenoh call when finalization starts is
  ended by pthread_exit, whose forced unwind pyo3 catches, and the process aborts with
  "FATAL: exception not rethrown" (SIGABRT after a finished run; tests/system/test_transport_exit.py).
- a router from a zenohd config file, and the bare request rate ``query_floor_rps`` that
  `gaitopt bench dispatch` compares the job server with.
"""
from __future__ import annotations

import atexit
import json
import queue
import threading
import time
import weakref
from typing import Any, Mapping, Sequence

import zenoh

from .session import ClosesOnExit, Incoming, LivelinessEvent, Reply

DEFAULT_LEASE_MS = 2000  # link lease: a silent peer is declared dead after ~this (notes 1.5)
# How long close() waits for the pump threads to leave their zenoh call, s. Closing the
# session ends their recv() within a millisecond here; the bound is for a machine so loaded
# that a thread is not scheduled for seconds (a thread left inside recv() at exit aborts the
# process, so waiting longer is the cheaper failure).
CLOSE_JOIN_S = 30.0
# How long after its own timeout a request stops waiting for zenoh to end the query, s: the
# query's end normally comes at its timeout; this bounds a query the transport lost.
REQUEST_GRACE_S = 2.0
_QUERY_END = object()  # queued by a query's drop callback: no more replies
_OPEN: "weakref.WeakSet[ZenohSession]" = weakref.WeakSet()  # sessions not closed yet


def make_config(mode: str, listen: Sequence[str] = (), connect: Sequence[str] = (),
                lease_ms: int = DEFAULT_LEASE_MS,
                settings: Mapping[str, Any] | None = None) -> zenoh.Config:
    """A zenoh Config: mode peer|client|router, explicit endpoints, no multicast scouting;
    ``settings``: more config keys -> JSON values (TLS, access control: protocol/site.py)."""
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, got {mode!r}")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tx/lease", json.dumps(int(lease_ms)))
    conf.insert_json5("transport/link/tx/keep_alive", "4")
    for key, value in (settings or {}).items():
        conf.insert_json5(key, json.dumps(value))
    # A client's open() fails at once when its endpoint is unreachable (the caller retries
    # with backoff, interruptibly); once open, zenoh reconnects by itself after a restart.
    return conf


class ZenohSession(ClosesOnExit):
    """A zenoh session plus the entities gaitopt declares on it; close() undeclares all."""

    def __init__(self, zsession: Any):
        self._z = zsession
        self._entities: list[Any] = []
        self._threads: list[threading.Thread] = []
        self._closed = False
        self._lock = threading.Lock()
        self._close_done = threading.Event()  # set once close() has joined the pumps
        _OPEN.add(self)

    @property
    def zid(self) -> str:
        return str(self._z.zid())

    def serve(self, key: str, tag: str, inbox: "queue.Queue", complete: bool = True) -> None:
        """Declare a queryable on ``key``; every query becomes ``Incoming(tag, ...)`` in inbox."""
        qable = self._z.declare_queryable(key, complete=complete)
        self._entities.append(qable)
        wildcard = "*" in key

        def pump() -> None:
            while True:
                try:
                    query = qable.recv()
                except Exception:  # channel closed: queryable undeclared or session closed
                    return
                try:
                    qkey = str(query.key_expr)
                    payload = query.payload.to_bytes() if query.payload is not None else b""
                except Exception:
                    try:
                        query.drop()
                    except Exception:
                        pass
                    continue
                inbox.put(Incoming(tag=tag, key=qkey, payload=payload, _query=query,
                                   _reply_key=qkey if wildcard else key))

        self._start(pump, f"serve:{key}")

    def request(self, key: str, payload: bytes = b"", timeout: float = 5.0) -> Reply:
        """One query on ``key``; the first OK reply's bytes, or None with the reason. It waits
        for zenoh to end the query (its replies come then anyway: consolidation), but never
        longer than ``timeout`` + REQUEST_GRACE_S from the call."""
        if self._closed:
            return Reply(None, "session closed")
        deadline = time.monotonic() + float(timeout) + REQUEST_GRACE_S
        replies: "queue.SimpleQueue" = queue.SimpleQueue()
        # zenoh's own thread queues the replies and the query's end (indirect=False: no extra
        # thread hop; it only needs the GIL for a put); they are read here with our deadline.
        # Iterating zenoh's reply channel had no bound of ours: a query zenoh never ended
        # would hold the caller (a stopping worker, too) for as long as that lasted.
        handler = zenoh.handlers.Callback(replies.put, lambda: replies.put(_QUERY_END), indirect=False)
        try:
            self._z.get(key, payload=payload, timeout=float(timeout), handler=handler)
        except Exception as exc:  # session closing, bad key
            return Reply(None, f"query failed: {exc}")
        ok: bytes | None = None
        errors = []
        while True:
            try:
                r = replies.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:  # the query never ended: take what came
                if ok is not None:
                    return Reply(ok)
                return Reply(None, f"no end of the query on {key} {timeout + REQUEST_GRACE_S:g} s "
                                   "after it was sent (zenoh lost it)")
            if r is _QUERY_END:
                break
            if r.ok is not None:
                if ok is None:
                    ok = r.ok.payload.to_bytes()
                continue
            try:
                errors.append(r.err.payload.to_string())
            except Exception:
                errors.append("unreadable error reply")
        if ok is not None:
            return Reply(ok)
        if errors:
            return Reply(None, "error reply: " + "; ".join(errors))
        return Reply(None, f"no reply on {key} (nothing answers, or it went away)")

    def token(self, key: str) -> Any:
        """Declare a liveliness token (undeclared on close, or by ``undeclare``)."""
        tok = self._z.liveliness().declare_token(key)
        self._entities.append(tok)
        return tok

    def undeclare(self, entity: Any) -> None:
        try:
            entity.undeclare()
        except Exception:
            pass
        with self._lock:
            if entity in self._entities:
                self._entities.remove(entity)

    def watch_liveliness(self, key: str, tag: str, inbox: "queue.Queue") -> None:
        """Forward liveliness PUT/DELETE on ``key`` (tokens present now included) to inbox."""
        sub = self._z.liveliness().declare_subscriber(key, history=True)
        self._entities.append(sub)

        def pump() -> None:
            while True:
                try:
                    sample = sub.recv()
                except Exception:
                    return
                alive = sample.kind == zenoh.SampleKind.PUT
                inbox.put(LivelinessEvent(tag=tag, key=str(sample.key_expr), alive=alive))

        self._start(pump, f"liveliness:{key}")

    def alive_tokens(self, key: str, timeout: float = 2.0) -> list[str]:
        """Keys of the liveliness tokens matching ``key`` now."""
        out = []
        try:
            for r in self._z.liveliness().get(key, timeout=float(timeout)):
                if r.ok is not None:
                    out.append(str(r.ok.key_expr))
        except Exception:
            pass
        return out

    def _start(self, fn, name: str) -> None:
        t = threading.Thread(target=fn, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent, never raises)."""
        with self._lock:
            closing_elsewhere = self._closed
            self._closed = True
            entities, self._entities = self._entities, []
        if closing_elsewhere:
            # another thread is closing it (or has): wait until it is done, so the atexit hook
            # cannot return while that close still joins pumps inside recv()
            self._close_done.wait(CLOSE_JOIN_S + 5.0)
            return
        for e in reversed(entities):
            try:
                e.undeclare()
            except Exception:
                pass
        try:
            self._z.close()  # ends every pump's recv() (undeclare cannot while recv holds it)
        except Exception:
            pass
        deadline = time.monotonic() + CLOSE_JOIN_S
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=max(0.0, deadline - time.monotonic()))
        _OPEN.discard(self)
        self._close_done.set()

    @property
    def threads_alive(self) -> int:
        """Pump threads still running (0 once close() has returned normally)."""
        return sum(t.is_alive() for t in self._threads)


@atexit.register
def _close_open_sessions() -> None:
    # atexit runs before the interpreter starts finalizing (daemon threads still run normally),
    # so the pumps can still leave their zenoh calls and exit (see the module docstring).
    for s in list(_OPEN):
        s.close()


def router_config_from_file(path: str, listen: Sequence[str] = (),
                            connect: Sequence[str] = (),
                            settings: Mapping[str, Any] | None = None) -> zenoh.Config:
    """A router Config read from a zenohd config file (JSON5 or YAML; the same file zenohd
    takes with -c, e.g. deploy/zenohd/zenohd.json5). zenoh checks every key against its 1.x
    schema (an unknown key is an error naming the expected ones); ``mode`` must be "router".
    Non-empty ``listen``/``connect`` replace the file's endpoints; ``settings`` (config key
    -> JSON value: a site's TLS and access control, protocol/site.py) replace the file's
    keys. Plugins (REST, storages) are zenohd's: a Python router ignores that section."""
    conf = zenoh.Config.from_file(str(path))
    mode = json.loads(conf.get_json("mode"))
    if mode != "router":
        raise ValueError(f"{path}: mode is {mode!r}; a router config needs mode: \"router\"")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    for key, value in (settings or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def open_router_from_file(path: str, listen: Sequence[str] = (),
                          connect: Sequence[str] = (),
                          settings: Mapping[str, Any] | None = None) -> ZenohSession:
    """Open a router session from a zenohd config file (see router_config_from_file)."""
    conf = router_config_from_file(path, listen, connect, settings)
    zenoh.init_log_from_env_or("off")
    return ZenohSession(zenoh.open(conf))


def open_session(mode: str, listen: Sequence[str] = (), connect: Sequence[str] = (),
                 lease_ms: int = DEFAULT_LEASE_MS,
                 settings: Mapping[str, Any] | None = None) -> ZenohSession:
    """Open a zenoh session (see make_config); use as ``with open_session(...) as s:``."""
    # zenoh's own log goes to stdout, which must stay clean for --json output; our code
    # reports every failure itself. RUST_LOG=error (or info, debug) turns it back on.
    zenoh.init_log_from_env_or("off")
    return ZenohSession(zenoh.open(make_config(mode, listen, connect, lease_ms, settings)))


# ----------------------------------------------------------------------------- transport floor
FLOOR_KEY = "gaitopt/bench/floor"


def _floor_querier(endpoint: str, n: int, in_flight: int, out) -> None:
    """Spawned child of query_floor_rps: ``n`` queries on FLOOR_KEY, ``in_flight`` at a time;
    puts (requests answered, wall s) on ``out``."""
    import collections
    import time
    zenoh.init_log_from_env_or("off")
    z = zenoh.open(make_config("client", connect=(endpoint,)))
    try:
        def drain(handler) -> int:
            got = 0
            for r in handler:
                got += r.ok is not None
            return got
        for _ in range(3 * in_flight):  # warm-up: the route to the queryable is resolved
            drain(z.get(FLOOR_KEY, payload=b"q", timeout=5.0))
        pending: collections.deque = collections.deque()
        answered = 0
        t0 = time.perf_counter()
        for _ in range(n):
            if len(pending) >= in_flight:
                answered += drain(pending.popleft())
            pending.append(z.get(FLOOR_KEY, payload=b"q", timeout=5.0))
        while pending:
            answered += drain(pending.popleft())
        out.put((answered, time.perf_counter() - t0))
    finally:
        z.close()


def query_floor_rps(endpoint: str, n: int = 2000, in_flight: int = 16, reply_bytes: int = 6500) -> float:
    """The bare Zenoh request rate here, requests/s: a queryable on ``endpoint`` (a peer
    session listening there) answered from the caller's thread through the same pump-thread
    -> queue path as the job server's, every reply ``reply_bytes`` bytes (6.5 KB ~ a gait
    BatchAnnounce); the querier is a spawned process (as workers are) with ``in_flight``
    queries outstanding. No gaitopt message is decoded: this is what the transport and a
    Python queryable cost, the floor the job server's dispatch rate is measured against."""
    import multiprocessing as mp
    import time
    blob = b"\x00" * int(reply_bytes)
    inbox: queue.Queue = queue.Queue()
    with open_session("peer", listen=(endpoint,)) as s:
        s.serve(FLOOR_KEY, "floor", inbox)
        ctx = mp.get_context("spawn")
        out = ctx.Queue()
        child = ctx.Process(target=_floor_querier, args=(endpoint, n, in_flight, out), name="zenoh-floor")
        child.start()
        try:
            result = None
            end = time.monotonic() + 120.0
            while result is None and time.monotonic() < end:
                try:
                    inc = inbox.get(timeout=0.05)
                    inc.reply(blob)
                    while True:
                        inbox.get_nowait().reply(blob)
                except queue.Empty:
                    pass
                try:
                    result = out.get_nowait()
                except queue.Empty:
                    if not child.is_alive() and out.empty():
                        break
        finally:
            child.join(timeout=10)
            if child.is_alive():
                child.kill()
                child.join(timeout=5)
    if result is None:
        raise RuntimeError("query_floor_rps: the querier process did not report")
    answered, wall = result
    if answered < n:
        raise RuntimeError(f"query_floor_rps: only {answered} of {n} queries were answered")
    return n / wall
