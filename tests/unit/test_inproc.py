"""The distributed logic in one process: coordinator and workers over protocol.inproc (no
processes, sockets or zenoh). The real transport is tested by tests/system; the refusals
below were a process test of the coordinator before (it answers the same over Zenoh)."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import socket
import struct
import threading
import time

import numpy as np
import pytest

from coordinator import sqp
from coordinator.jobserver import JobServer, Served
from coordinator.service import CoordinatorOptions, run_coordinator
from model.numerics import fingerprint
from model.registry import make_problem
from protocol import codec, keys
from protocol import messages as m
from protocol.inproc import Hub, key_matches
from protocol.session import StopFlag
from worker.service import Worker, WorkerConfig


@pytest.mark.parametrize("pattern, key, hit", [
    ("gaitopt/run", "gaitopt/run", True),
    ("gaitopt/*/lease", "gaitopt/r1/lease", True),
    ("gaitopt/*/lease", "gaitopt/r1/result", False),
    ("gaitopt/r1/batch/*", "gaitopt/r1/batch/12", True),
    ("gaitopt/r1/batch/*", "gaitopt/r1/batch", False),
    ("gaitopt/**", "gaitopt/r1/workers/w", True),
    ("gaitopt/**", "gaitopt", True),
    ("gaitopt/*/workers/*", "gaitopt/r1/workers/w.0123", True),
])
def test_key_expressions(pattern, key, hit):
    assert key_matches(pattern, key) is hit


def test_liveliness_and_queries_between_sessions():
    import queue
    hub = Hub()
    with hub.open() as a, hub.open() as b:
        inbox: queue.Queue = queue.Queue()
        b.token("gaitopt/r/workers/w1")
        a.watch_liveliness("gaitopt/r/workers/*", "live", inbox)  # history: w1 is there
        assert inbox.get(timeout=1).alive
        a.serve("gaitopt/r/lease", "lease", inbox)

        def answer():
            inc = inbox.get(timeout=5)
            inc.reply(inc.payload[::-1])
        t = threading.Thread(target=answer)
        t.start()
        assert b.request("gaitopt/r/lease", b"abc", 5.0).data == b"cba"
        t.join()
        assert b.request("gaitopt/r/result", b"", 0.1).data is None  # nothing serves it
    ev = inbox.get(timeout=1)  # b closed: its token vanished
    assert ev.alive is False and ev.key == "gaitopt/r/workers/w1"


def _direct(problem, cfg):
    """The same optimization without any transport: ask, evaluate, tell."""
    st = sqp.init(problem.spec, cfg)
    while (b := sqp.ask(st)) is not None:
        st = sqp.tell(st, [sqp.EvalResult.from_evaluation(problem.evaluate(r.point(b.base_x)))
                           for r in b.requests])
    return sqp.result(st)


def _workers(hub, n, stop):
    out = []
    for i in range(n):
        cfg = WorkerConfig(connect=("tcp/127.0.0.1:1",), worker_id=f"w{i}", host=socket.gethostname(),
                           max_jobs=4)
        w = Worker(cfg, stop, open_session=hub.open_role_session)
        t = threading.Thread(target=w.run, name=f"worker-{i}", daemon=True)
        t.start()
        out.append(t)
    return out


def test_a_run_served_to_two_workers_gives_the_direct_bits(tmp_path):
    """run_coordinator + two Worker loops in threads: the result is bitwise that of the
    optimizer driven directly, and result.json says so."""
    hub, stop = Hub(), StopFlag(install=False)
    threads = _workers(hub, 2, stop)
    try:
        rc = run_coordinator(CoordinatorOptions(run_dir=tmp_path / "run", problem="hs071",
                                                listen=("tcp/127.0.0.1:1",), linger_s=0.1),
                             stop=StopFlag(install=False), open_session=hub.open_role_session)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=10)
    assert rc == 0
    doc = json.loads((tmp_path / "run" / "result.json").read_text())
    ref = _direct(make_problem("hs071"), sqp.OptConfig())
    assert doc["success"] and doc["status"] == "converged"
    assert doc["x_sha256"] == hashlib.sha256(np.ascontiguousarray(ref.x, "<f8").tobytes()).hexdigest()
    assert doc["server"]["rejected_messages"] == 0


def test_a_run_stopped_after_two_batches_resumes_to_the_same_bits(tmp_path):
    """Stop the coordinator after its second batch (checkpoint written), resume it from the
    run directory with new workers: the result is the uninterrupted run's, bit for bit."""
    hub = Hub()
    run_dir = tmp_path / "run"
    stop_coord, stop_workers = StopFlag(install=False), StopFlag(install=False)
    seen = []

    def after(row):
        seen.append(row["batch"])
        if len(seen) == 2:
            stop_coord.set()
    threads = _workers(hub, 2, stop_workers)
    try:
        rc = run_coordinator(CoordinatorOptions(run_dir=run_dir, problem="hs071", listen=("tcp/127.0.0.1:1",),
                                                linger_s=0.0),
                             stop=stop_coord, on_iteration=after, open_session=hub.open_role_session)
        assert rc == 1 and not (run_dir / "result.json").exists()  # stopped, resumable
        rc = run_coordinator(CoordinatorOptions(run_dir=run_dir, resume=True, listen=("tcp/127.0.0.1:1",),
                                                linger_s=0.0),
                             stop=StopFlag(install=False), open_session=hub.open_role_session)
    finally:
        stop_workers.set()
        for t in threads:
            t.join(timeout=10)
    assert rc == 0
    ref = _direct(make_problem("hs071"), sqp.OptConfig())
    doc = json.loads((run_dir / "result.json").read_text())
    assert doc["x_sha256"] == hashlib.sha256(np.ascontiguousarray(ref.x, "<f8").tobytes()).hexdigest()
    assert doc["evaluations"] == ref.evaluations
    # the time profile covers both attempts: every evaluation is a job of some logged batch
    prof = doc["profile"]
    assert prof["total"]["jobs"] == ref.evaluations and prof["total"]["restored"] == 0
    assert set(prof["by_phase"]) == {"gradient", "line_search"}
    assert prof["total"]["batches"] == sum(d["batches"] for d in prof["by_phase"].values())
    assert prof["total"]["worker_cpu_s"] > 0 and prof["total"]["serve_s"] > 0
    assert 0 < prof["coordinator_share"] < 1


def test_the_job_server_refuses_garbage_and_keeps_serving():
    """Garbage, truncated and ill-addressed messages on every coordinator key: each gets an
    ErrorReply naming what is wrong, and rejected_messages counts them."""
    hub, stop = Hub(), StopFlag(install=False)
    spec = make_problem("hs071").spec
    with hub.open() as coord, hub.open() as client:
        srv = JobServer(Served(run_id="r1", problem="hs071", problem_toml="", spec=spec,
                               lease_timeout_s=30.0, batch_size=1), coord, stop, log=lambda t: None)
        good = m.LeaseRequest(numerics=fingerprint(), run_id="r1", worker_id="w", host="h", max_jobs=1)
        res = m.ResultMsg(run_id="r1", batch_id=0, index=0, worker_id="w", cost=1.0, eq=np.zeros(1),
                          ineq=np.zeros(1), ok=True, reason="", cpu_s=0.0)
        attacks = [
            (keys.lease("r1"), b"garbage", "bad magic"),
            (keys.lease("r1"), codec.encode(good)[:-3], "truncated"),
            (keys.lease("r1"), codec.encode(dataclasses.replace(good, run_id="other")), "unknown run id"),
            (keys.lease("r1"), codec.encode(m.ErrorReply("x")), "expected LeaseRequest"),
            (keys.lease("r1"), codec.encode(good), "worker_key"),
            (keys.result("r1"), codec.encode(dataclasses.replace(res, batch_id=99)), "unknown batch 99"),
            (keys.result("r1"), codec.encode(dataclasses.replace(res, batch_id=0, eq=np.zeros(3))), "n_eq=1"),
            (keys.result("r1"), codec.encode(res).replace(struct.pack("<d", 1.0), struct.pack("<d", np.nan)),
             "must be finite"),
            # a ResultBatch is refused whole when one item is wrong (nothing of it is taken)
            (keys.result("r1"), codec.encode(m.ResultBatch(run_id="r1", batch_id=0, worker_id="w", results=(
                res, dataclasses.replace(res, worker_id="w-2")))), "results[1]: run/batch/worker"),
            (keys.result("r1"), codec.encode(m.ResultBatch(run_id="r1", batch_id=0, worker_id="w", results=(
                res, dataclasses.replace(res, index=1, eq=np.zeros(3))))), "results[1]: ResultMsg.eq"),
            (keys.RUN, b"\x00" * 3, "truncated"),
            (keys.batch("r1", 0), codec.encode(m.BatchQuery(run_id="r1", batch_id=5, worker_id="w")),
             "does not match key"),
        ]
        answers = []

        def ask_all():
            for key, payload, _ in attacks:
                answers.append(client.request(key, payload, 5.0))
            stop.set()
        t = threading.Thread(target=ask_all)
        t.start()
        # batch 0 of a run is being served (no worker: nothing can be leased) while they come
        assert srv.serve_batch(sqp.ask(sqp.init(spec))) is None
        t.join()
        for (_, _, why), rep in zip(attacks, answers):
            reply = codec.decode(rep.data)
            assert isinstance(reply, m.ErrorReply) and why in reply.reason, (why, reply)
        assert srv.status.rejected_messages == len(attacks)
        assert srv.status.state in ("starting", "waiting")  # nothing was leased to garbage
        srv.close()


def test_unsendable_requests_become_failed_evaluations():
    import numpy as np

    from coordinator import sqp as o
    from coordinator.leasing import invalid_requests
    from model.registry import make_problem
    spec = make_problem("hs071").spec
    b = o.Batch(iteration=0, phase="line_search", base_x=np.ones(4), seq=0, requests=(
        o.Request(0, "point", x=np.array([1, np.nan, 1, 1.0])), o.Request(1, "point", x=np.ones(4)),
        o.Request(2, "perturb", var=7, step=1e-3), o.Request(3, "point", x=np.ones(3)),
        o.Request(4, "perturb", var=1, step=float("inf")), o.Request(5, "base")))
    bad = invalid_requests(b, spec)
    assert sorted(bad) == [0, 2, 3, 4]
    assert all(not r.ok and r.eq.shape == (1,) and r.ineq.shape == (1,) for r in bad.values())
    b2 = o.Batch(iteration=0, phase="gradient", base_x=np.array([1, 2, np.inf, 4.0]), seq=0,
                 requests=(o.Request(0, "base"), o.Request(1, "perturb", var=0, step=1e-6)))
    assert sorted(invalid_requests(b2, spec)) == [0, 1]


def test_barred_workers_are_kept_in_the_run_dir(tmp_path):
    """A barred identity is written to barred.json at once, and a job server started on the
    same file (a resumed coordinator) refuses that identity's lease requests; a corrupt file
    is an error naming it, not a silent amnesty."""
    import secrets

    from coordinator.jobserver import load_barred
    hub, stop = Hub(), StopFlag(install=False)
    spec = make_problem("hs071").spec
    path = tmp_path / "barred.json"
    served = Served(run_id="r1", problem="hs071", problem_toml="", spec=spec, lease_timeout_s=30.0,
                    batch_size=1, barred_path=path)
    wkey = secrets.token_hex(16)
    liar = keys.bound_identity(keys.ANONYMOUS, keys.worker_identity("liar", wkey))
    with hub.open() as coord:
        srv = JobServer(served, coord, stop, log=lambda t: None)
        srv._bar(liar, "a test")
    assert json.loads(path.read_text()) == [liar]
    with hub.open() as coord, hub.open() as client:
        srv = JobServer(served, coord, stop, log=lambda t: None)
        assert srv.barred == {liar} and srv.status.barred_workers == [liar]
        req = m.LeaseRequest(numerics=fingerprint(), run_id="r1", worker_id="liar", host="h", max_jobs=1, worker_key=wkey)
        got = {}

        def ask():
            got["rep"] = client.request(keys.lease("r1"), codec.encode(req), 5.0)
        t = threading.Thread(target=ask)
        t.start()
        deadline = time.monotonic() + 5.0
        while t.is_alive() and time.monotonic() < deadline:
            srv._pump(0.05)
        t.join()
        rep = codec.decode(got["rep"].data)
        assert isinstance(rep, m.ErrorReply) and "barred" in rep.reason
        assert srv.status.refused["barred"] == 1
    path.write_text("{not json")
    with pytest.raises(ValueError, match="barred.json"):
        load_barred(path)
