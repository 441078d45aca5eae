"""A lease request that finds nothing to lease is held (coordinator.leasing.PARK_S), answered
with a Lease as soon as jobs are queued, or NoWork at its deadline; the job server over
protocol.inproc with two hand-driven workers (the same over Zenoh: tests/system)."""
from __future__ import annotations

import json
import secrets
import threading
import time

import numpy as np

from coordinator import sqp
from coordinator.jobserver import JobServer, Served
from coordinator.leasing import PARK_S
from model.numerics import fingerprint
from model.registry import make_problem
from protocol import codec, keys
from protocol import messages as m
from protocol.inproc import Hub
from protocol.session import StopFlag

RUN = "r1"


class HandWorker:
    """A worker identity on its own session, with its liveliness token, asking by hand."""

    def __init__(self, hub: Hub, name: str):
        self.session = hub.open()
        self.name, self.key = name, secrets.token_hex(16)
        ident = keys.worker_identity(name, self.key)
        self.session.token(keys.worker_token(RUN, ident))

    def ask(self, timeout: float = 10.0):
        req = m.LeaseRequest(run_id=RUN, worker_id=self.name, host="h", max_jobs=4,
                             worker_key=self.key, numerics=fingerprint())
        rep = self.session.request(keys.lease(RUN), codec.encode(req), timeout)
        return None if rep.data is None else codec.decode(rep.data)

    def ask_later(self) -> dict:
        """Ask in a thread; the dict gets "rep" (the decoded reply) and "s" (how long it took)."""
        out: dict = {}

        def run():
            t0 = time.monotonic()
            out["rep"] = self.ask()
            out["s"] = time.monotonic() - t0
        out["thread"] = threading.Thread(target=run, daemon=True)
        out["thread"].start()
        return out

    def report(self, lease: m.Lease, error: bool = False):
        res = tuple(m.ResultMsg(run_id=RUN, batch_id=lease.batch_id, index=j.index, worker_id=self.name,
                                cost=float(j.index), eq=np.zeros(1), ineq=np.zeros(1), ok=not error,
                                reason=m.WORKER_ERROR + "test" if error else "", cpu_s=0.0,
                                token=lease.token) for j in lease.jobs)
        msg = res[0] if error else m.ResultBatch(run_id=RUN, batch_id=lease.batch_id, worker_id=self.name,
                                                 results=res, host="h")
        rep = self.session.request(keys.result(RUN), codec.encode(msg), 10.0)
        return codec.decode(rep.data)


def _server(hub):
    spec = make_problem("hs071").spec
    srv = JobServer(Served(run_id=RUN, problem="hs071", problem_toml="", spec=spec, lease_timeout_s=60.0,
                           batch_size=4), hub.open(), StopFlag(install=False), log=lambda t: None)
    return srv, spec


def _pump_until(srv, cond, timeout=10.0):
    end = time.monotonic() + timeout
    while not cond() and time.monotonic() < end:
        srv._pump(0.02)
        srv._release_parked(time.monotonic())
    assert cond()


def test_a_held_request_gets_the_jobs_another_worker_gave_back():
    hub = Hub()
    srv, spec = _server(hub)
    a, b = HandWorker(hub, "a"), HandWorker(hub, "b")
    batch = sqp.Batch(iteration=0, phase="gradient", base_x=np.asarray(spec.x0, dtype=np.float64),
                      requests=tuple(sqp.Request(index=i, kind="base") for i in range(2)), seq=0)
    served: dict = {}
    t = threading.Thread(target=lambda: served.setdefault("res", srv.serve_batch(batch)), daemon=True)
    t.start()
    # both workers are new (unproven): one job per lease; a proves itself, then takes the other
    first = a.ask()
    assert isinstance(first, m.Lease) and [j.index for j in first.jobs] == [0]
    ack = a.report(first)
    assert [x.status for x in ack.acks] == ["accepted"]
    second = a.ask()
    assert isinstance(second, m.Lease) and [j.index for j in second.jobs] == [1]
    # nothing is queued now: b's request is held, not answered NoWork
    held = b.ask_later()
    held["thread"].join(0.3 * PARK_S)
    assert held["thread"].is_alive(), held
    # status says who waits for work (the document, and the table's leased column)
    from coordinator.status import format_table
    srv.refresh_status()
    doc = json.loads(srv._snapshot)
    assert doc["waiting_workers"] == 1
    assert [w["waiting"] for w in doc["workers"]] == [False, True]  # (sorted by identity: a, b)
    table = format_table(doc)
    assert "2 live, 1 waiting for work" in table and "wait" in table.splitlines()[-1]
    # a cannot evaluate the batch: its job is requeued, and the held request gets it
    assert a.report(second, error=True).status == "requeued"
    held["thread"].join(5.0)
    rep = held["rep"]
    assert isinstance(rep, m.Lease) and [j.index for j in rep.jobs] == [1], rep
    assert [x.status for x in b.report(rep).acks] == ["accepted"]
    t.join(5.0)
    assert [r.cost for r in served["res"]] == [0.0, 1.0]


def test_a_held_request_is_answered_no_work_at_its_deadline_and_when_the_server_closes():
    hub = Hub()
    srv, _ = _server(hub)
    a = HandWorker(hub, "a")
    _pump_until(srv, lambda: any(w.alive for w in srv.status.workers.values()))
    # no batch yet: held, then NoWork once PARK_S has passed
    held = a.ask_later()
    _pump_until(srv, lambda: not held["thread"].is_alive(), timeout=3 * PARK_S + 5)
    assert isinstance(held["rep"], m.NoWork) and held["s"] >= PARK_S, held
    # held again; closing the server answers it at once
    again = a.ask_later()
    _pump_until(srv, lambda: srv._parked)
    srv.close()
    again["thread"].join(5.0)
    assert isinstance(again["rep"], m.NoWork) and again["s"] < PARK_S, again


class FakeQuery:
    """An Incoming stand-in that records its one reply (no transport: the logic alone)."""

    def __init__(self):
        self.held, self.replies = False, []

    def reply(self, data: bytes) -> None:
        self.replies.append(codec.decode(data))


def test_a_worker_asking_again_gets_its_earlier_held_query_answered_first():
    """A worker that gave up on a held query and asks again while jobs are queued: the new
    query gets the Lease at once and the old one NoWork; no later release leases into the old
    one (whose reply nobody reads), which would also requeue the jobs the worker is computing."""
    from coordinator.jobboard import JobBoard
    from coordinator.jobserver import _Current
    from coordinator.verify import Verifier
    hub = Hub()
    srv, spec = _server(hub)
    ident = keys.bound_identity(keys.ANONYMOUS, keys.worker_identity("c", secrets.token_hex(16)))
    srv.status.token(ident, True)
    srv.status.seen(ident, "h").jobs_done = 1  # proven: a whole lease
    batch = sqp.Batch(iteration=0, phase="gradient", base_x=np.asarray(spec.x0, dtype=np.float64),
                      requests=tuple(sqp.Request(index=i, kind="base") for i in range(2)), seq=0)
    board = JobBoard(RUN, 0, 0, 2, 60.0)
    srv.cur = _Current(batch=batch, board=board, key="k", announce=b"",
                       verifier=Verifier(0, 0, 2, 0.0))
    srv.status.seen("other", "h").jobs_done = 1  # proven too: its jobs are not taken over
    board.lease("other", time.monotonic(), 2)  # nothing queued: c's first query is held
    q1 = FakeQuery()
    srv._answer_or_park(q1, ident, "h", 4)
    assert q1.held and not q1.replies and ident in srv._parked
    board.worker_lost("other")  # its jobs are queued again; c asks again before any release
    q2 = FakeQuery()
    srv._answer_or_park(q2, ident, "h", 4)
    assert isinstance(q1.replies[-1], m.NoWork) and isinstance(q2.replies[-1], m.Lease)
    assert [j.index for j in q2.replies[-1].jobs] == [0, 1] and not srv._parked
    srv._release_parked(time.monotonic() + 2 * PARK_S)
    assert len(q1.replies) == 1 and board.counts() == {"queued": 0, "in_flight": 2, "done": 0}
