"""Security of a run (issue: nobody outside the run can join it, read it or change its
result). Real processes and real zenoh sessions on 127.0.0.1 only: a coordinator with TLS
(mutual certificates from `gaitopt site init`) and access control, honest workers, and
attackers in this test process that open their own sessions with no certificate, a foreign
CA's, an admin's or a worker's. Each attack must get nothing accepted, the run must end
with the plain-TCP reference x_sha256, and status must count what was refused.
"""
from __future__ import annotations

import dataclasses
import json
import secrets
import signal
import time

import numpy as np
import pytest

from helpers_proc import free_port, read_result, wait_exit, wait_for, write_hs071_config
from hs071_runs import hs071_config, run_hs071
from model.numerics import fingerprint
from protocol import codec, keys
from protocol import messages as m
from protocol.transport import open_session
from secure_peers import Peer, encode_unchecked, hs071_through_router, load_new_site, try_or_none

SHARED = "shared"  # the credential of the site's shared worker certificate (protocol/keys.py)

pytestmark = pytest.mark.slow


def test_tls_run_gives_the_plain_tcp_bits(tmp_path, procs, site, secure_reference):
    res = run_hs071(tmp_path, procs, 2, "tls", hs071_config(tmp_path, "tls.toml"), site=site)
    assert res["x_sha256"] == secure_reference["x_sha256"]
    assert res["evaluations"] == secure_reference["evaluations"]
    # nothing refused, except that a freshly started worker's first lease request may overtake
    # its own liveliness token on a loaded machine (answered NoWork, counted, retried: seen once
    # in a fresh-clone run beside a solve); one per worker process at most
    refused = dict(res["server"]["refused"])
    assert refused.pop("no_liveliness", 0) <= 2 and refused == {}, res["server"]["refused"]
    assert res["server"]["rejected_messages"] == 0

def test_attacks_against_a_tls_coordinator(tmp_path, procs, site, secure_reference):
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    cfg = write_hs071_config(tmp_path / "run.toml", batch_size=1, lease_timeout_s=30.0)
    coord = procs.start("coord", "coordinator", "--config", str(cfg), "--run-dir",
                        str(tmp_path / "run"), "--listen", ep, "--site", str(site.dir),
                        "--eval-delay", "0.05")
    admin = wait_for(lambda: try_or_none(lambda: Peer(site, "admin", ep)), "an admin session", procs=procs)
    mallory = Peer(site, "worker", ep)  # an insider: a valid worker certificate, no lease
    guest = Peer(site, "admin", ep)  # a valid certificate of the wrong role
    try:
        doc = wait_for(lambda: (d := admin.status()) and d["state"] == "waiting" and d,
                       "state waiting", procs=procs)
        rid = doc["run_id"]

        # (5) no certificate, a foreign CA's certificate, plain TCP: no session at all
        with pytest.raises(Exception):
            Peer(site, None, ep)
        foreign = load_new_site(tmp_path / "foreign")
        with pytest.raises(Exception):
            Peer(foreign, "worker", ep)
        with pytest.raises(Exception):
            open_session("client", connect=(f"tcp/127.0.0.1:{port}",))
        # (5) a certificate of the wrong role reads and sends nothing on the work keys, and a
        # worker certificate reads no status
        lease_req = m.LeaseRequest(numerics=fingerprint(), run_id=rid, worker_id="g", host="h", max_jobs=8,
                                   worker_key=secrets.token_hex(16))
        assert guest.ask(keys.lease(rid, SHARED), lease_req, 2.0) is None
        assert guest.ask(keys.batch(rid, 0), m.BatchQuery(run_id=rid, batch_id=0, worker_id="g"), 2.0) is None
        assert mallory.status() is None
        # (5) without a lease token the batch (current x, problem config) is not handed out
        rep = mallory.ask(keys.batch(rid, 0), m.BatchQuery(run_id=rid, batch_id=0, worker_id="m"))
        assert isinstance(rep, m.ErrorReply) and "token" in rep.reason

        # (4) lease requests under ever new names without a liveliness token get nothing
        for k in range(20):
            rep = mallory.ask(keys.lease(rid, SHARED), dataclasses.replace(
                lease_req, worker_id=f"ghost{k}", worker_key=secrets.token_hex(16)))
            assert isinstance(rep, m.NoWork) and "liveliness" in rep.reason, rep
        # (4) hoarders with tokens: one job each while unproven, never answered
        hoarded = []
        for k in range(3):
            wkey = secrets.token_hex(16)
            mallory.session.token(keys.worker_token(rid, keys.worker_identity(f"hoard{k}", wkey), SHARED))
            req = dataclasses.replace(lease_req, worker_id=f"hoard{k}", worker_key=wkey)
            lease = wait_for(lambda: isinstance(r := mallory.ask(keys.lease(rid, SHARED), req), m.Lease) and r,
                             f"a lease for hoard{k}", procs=procs)
            assert len(lease.jobs) == 1  # probation: one job at a time
            hoarded.append(lease)
        # (4) an absurd string is refused by the codec and never reaches status or the log
        huge = dataclasses.replace(lease_req, host="H" * 262144)
        with pytest.raises(codec.ProtocolError, match="exceeds the limit"):
            codec.encode(huge)  # our own side never sends it
        raw = encode_unchecked(huge)
        rep = mallory.ask(keys.lease(rid, SHARED), raw)
        assert isinstance(rep, m.ErrorReply) and "exceeds the limit" in rep.reason and len(rep.reason) < 300

        # an honest worker joins; the hoarded jobs are taken over once it has proven itself
        w = procs.start("wA", "worker", "--connect", ep, "--site", str(site.dir), "--id", "wA")
        doc = wait_for(lambda: (d := admin.status()) and any(
            x["id"] == "wA" and x["jobs_done"] > 0 for x in d["workers"]) and d, "wA working", procs=procs)
        honest = next(x for x in doc["workers"] if x["id"] == "wA")
        # (4) names without a session never become workers; the document stays small
        assert {x["id"] for x in doc["workers"]} <= {"wA", "hoard0", "hoard1", "hoard2"}
        assert len(json.dumps(doc)) < 20_000
        batch = doc["batch_id"]

        # (2) results under the honest worker's name and identity, without its lease token
        honest_ident = honest["identity"].partition(":")[2]  # status shows CREDENTIAL:IDENTITY
        assert honest["identity"] == f"{SHARED}:{honest_ident}" and honest["credential"] == SHARED
        forged = m.ResultMsg(run_id=rid, batch_id=batch, index=0, worker_id=honest_ident,
                             cost=0.0, eq=np.zeros(1), ineq=np.zeros(1), ok=True, reason="",
                             cpu_s=0.0, token=secrets.token_hex(16))
        for wid in ("wA", honest_ident):
            rep = mallory.ask(keys.result(rid, SHARED), dataclasses.replace(forged, worker_id=wid))
            assert isinstance(rep, m.ErrorReply) and "token" in rep.reason, rep
        # (2) a hoarder's real token does not cover another job
        other = next(i for i in range(4) if i != hoarded[0].jobs[0].index)
        rep = mallory.ask(keys.result(rid, SHARED), dataclasses.replace(
            forged, batch_id=hoarded[0].batch_id, index=other, token=hoarded[0].token))
        assert isinstance(rep, m.ErrorReply), rep
        # (3) forged worker errors under invented names and under the honest worker's
        for wid in ("inv1", "inv2", "inv3", "wA"):
            rep = mallory.ask(keys.result(rid, SHARED), dataclasses.replace(
                forged, worker_id=wid, ok=False, reason=m.WORKER_ERROR + "forged"))
            assert isinstance(rep, m.ErrorReply) and "token" in rep.reason, rep
        # (4) a flood of garbage queries does not stop the main loop for long
        t0 = time.monotonic()
        replies = [mallory.session._z.get(keys.result(rid, SHARED), payload=b"GOPT" + bytes(40), timeout=30.0)
                   for _ in range(1500)]
        for r in replies:
            for _ in r:
                pass
        flood_s = time.monotonic() - t0

        assert wait_exit(coord, timeout=180, procs=procs) == 0, procs.logs()
        w.send_signal(signal.SIGTERM)
        assert wait_exit(w, procs=procs) == 0
    finally:
        for p in (admin, mallory, guest):
            if p is not None:
                p.close()
    res = read_result(tmp_path / "run")
    assert res["x_sha256"] == secure_reference["x_sha256"]
    srv = res["server"]
    assert srv["worker_errors"] == 0  # no forged worker error was taken
    refused = srv["refused"]
    assert refused["no_liveliness"] >= 20
    assert refused["result_without_lease"] >= 3
    assert refused["worker_error_without_lease"] == 4
    assert refused["batch_without_lease"] >= 1
    assert srv["rejected_messages"] >= 1500 + 3 + 4 + 1 + 1
    log = procs.log_of(coord)
    assert "more refused message(s) not logged" in log and "HHHHHHHHHH" not in log
    assert len(log) < 100_000
    print(f"1500 garbage queries answered in {flood_s:.2f} s")
    assert flood_s < 30

def test_result_batches_need_the_tokens_of_their_leases(tmp_path, procs, site, secure_reference):
    """The batched path (ResultBatch -> AckBatch with the next lease) is bound like a single
    result: every item needs the token of the lease covering its job, all tokens of ONE
    identity (the sender); a batch with a missing, wrong, foreign or non-covering token is
    refused whole (nothing in it taken, no next lease handed out) and counted. An honest
    batch is acked and its piggybacked lease carries a new token for the asking identity;
    the run still ends with the reference bits."""
    import tomllib

    from model.registry import make_problem
    from worker import evaluate as worker_evaluate

    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    cfg = write_hs071_config(tmp_path / "run.toml", batch_size=1, lease_timeout_s=30.0)
    coord = procs.start("coord", "coordinator", "--config", str(cfg), "--run-dir",
                        str(tmp_path / "run"), "--listen", ep, "--site", str(site.dir))
    admin = wait_for(lambda: try_or_none(lambda: Peer(site, "admin", ep)), "an admin session", procs=procs)
    mallory = Peer(site, "worker", ep)  # one session, several worker identities
    try:
        doc = wait_for(lambda: (d := admin.status()) and d["state"] == "waiting" and d,
                       "state waiting", procs=procs)
        rid = doc["run_id"]
        leases, idents = [], []
        for k in range(2):
            wkey = secrets.token_hex(16)
            idents.append(keys.worker_identity(f"bat{k}", wkey))
            mallory.session.token(keys.worker_token(rid, idents[-1], SHARED))
            req = m.LeaseRequest(numerics=fingerprint(), run_id=rid, worker_id=f"bat{k}", host="h", max_jobs=8, worker_key=wkey)
            leases.append(wait_for(lambda: isinstance(r := mallory.ask(keys.lease(rid, SHARED), req), m.Lease) and r,
                                   f"a lease for bat{k}", procs=procs))
        l0, l1 = leases
        assert l0.token and l0.token != l1.token and len(l0.jobs) == 1
        assert l0.worker == keys.bound_identity(SHARED, idents[0])
        ann = mallory.ask(keys.batch(rid, l0.batch_id), m.BatchQuery(
            run_id=rid, batch_id=l0.batch_id, worker_id="bat0", token=l0.token))
        assert isinstance(ann, m.BatchAnnounce)
        # honest answers, computed by the worker's own evaluation code
        ctx = worker_evaluate.BatchContext(announce=ann, error="", problem=make_problem(
            ann.problem, tomllib.loads(ann.problem_config_toml), "test"))
        r0 = worker_evaluate.evaluate_job(ctx, l0.jobs[0], "bat0", rid, l0.token)
        r1 = worker_evaluate.evaluate_job(ctx, l1.jobs[0], "bat0", rid, l1.token)  # bat1's job and token
        assert r0.ok and r1.ok
        lie0 = dataclasses.replace(r0, cost=r0.cost + 1.0)  # taken, it would change the run's bits

        def batch(*results, next_jobs=8):
            return m.ResultBatch(run_id=rid, batch_id=l0.batch_id, worker_id="bat0",
                                 results=tuple(results), next_jobs=next_jobs, host="h")

        forged = [
            batch(dataclasses.replace(lie0, token="")),  # no token
            batch(dataclasses.replace(lie0, token=secrets.token_hex(16))),  # an invented token
            batch(dataclasses.replace(lie0, token=l1.token)),  # a real token that covers another job
            batch(lie0, dataclasses.replace(r1, token=secrets.token_hex(16))),  # one bad item: all refused
            batch(lie0, r1),  # both tokens real and covering, but of two identities
        ]
        for rb in forged:
            rep = mallory.ask(keys.result(rid, SHARED), rb)
            assert isinstance(rep, m.ErrorReply) and "token" in rep.reason, rep  # no AckBatch, no lease
        doc = admin.status()
        assert doc["refused"].get("result_without_lease") == len(forged), doc["refused"]
        assert all(x["jobs_done"] == 0 for x in doc["workers"]), doc["workers"]

        # the honest batch: acked, and the next lease (new token, same identity) rides along
        rep = mallory.ask(keys.result(rid, SHARED), batch(r0))
        assert isinstance(rep, m.AckBatch) and [a.status for a in rep.acks] == ["accepted"], rep
        nxt = rep.lease
        assert isinstance(nxt, m.Lease) and nxt.jobs, nxt
        assert nxt.worker == keys.bound_identity(SHARED, idents[0]) and len(nxt.token) == 32 and nxt.token not in (l0.token, l1.token)
        answers = [worker_evaluate.evaluate_job(ctx, j, "bat0", rid, nxt.token) for j in nxt.jobs]
        # the old lease's token does not cover the new lease's jobs
        rep = mallory.ask(keys.result(rid, SHARED), batch(*[dataclasses.replace(a, token=l0.token) for a in answers],
                                                  next_jobs=0))
        assert isinstance(rep, m.ErrorReply) and "token" in rep.reason, rep
        rep = mallory.ask(keys.result(rid, SHARED), batch(*answers, next_jobs=0))
        assert isinstance(rep, m.AckBatch) and rep.lease is None
        assert {a.status for a in rep.acks} <= {"accepted", "duplicate"}, rep

        _honest_worker_finishes(procs, coord, ep, site)
    finally:
        admin.close()
        mallory.close()
    res = read_result(tmp_path / "run")
    assert res["x_sha256"] == secure_reference["x_sha256"]
    # the honest worker's batches were never refused: exactly the forged ones are counted
    assert res["server"]["refused"].get("result_without_lease") == len(forged) + 1, res["server"]["refused"]

def _honest_worker_finishes(procs, coord, ep, site) -> None:
    """An honest worker joins, the coordinator ends its run (exit 0), the worker is stopped."""
    w = procs.start("wA", "worker", "--connect", ep, "--site", str(site.dir), "--id", "wA")
    assert wait_exit(coord, timeout=180, procs=procs) == 0, procs.logs()
    w.send_signal(signal.SIGTERM)
    assert wait_exit(w, procs=procs) == 0


def test_tls_through_a_router_gives_the_same_bits(tmp_path, procs, site, secure_reference):
    """Coordinator and workers each connect over TLS to `gaitopt router --site` (the
    router's access control is the one in zenohd.json5): same bits; an admin reads status
    through it, a worker certificate does not."""
    router, coord, admin, rep = hs071_through_router(procs, tmp_path, site)
    s = ["--site", str(site.dir)]
    try:
        mallory = Peer(site, "worker", rep)
        try:
            assert mallory.status() is None
        finally:
            mallory.close()
        workers = [procs.start(f"w{i}", "worker", "--connect", rep, "--id", f"w{i}", *s) for i in range(2)]
        assert wait_exit(coord, procs=procs) == 0, procs.logs()
    finally:
        admin.close()
    assert read_result(tmp_path / "run")["x_sha256"] == secure_reference["x_sha256"]
    for p in workers + [router]:
        p.send_signal(signal.SIGTERM)
    for p in workers + [router]:
        assert wait_exit(p, procs=procs) == 0, procs.logs()

def _hijack_probe(tmp_path, procs, site) -> tuple[int, object]:
    """A worker-certificate peer declares queryables on every run key; a worker and an admin
    then ask the coordinator as usual. (queries the hijacker received, RunInfo the worker got)."""
    import queue
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    procs.start("coord", "coordinator", "--problem", "hs071", "--run-dir", str(tmp_path / "run"),
                "--listen", ep, "--site", str(site.dir))
    admin = wait_for(lambda: try_or_none(lambda: Peer(site, "admin", ep)), "an admin session", procs=procs)
    thief, honest = Peer(site, "worker", ep), Peer(site, "worker", ep)
    try:
        rid = wait_for(lambda: (d := admin.status()) and d.get("run_id"), "a run id", procs=procs)
        stolen: queue.Queue = queue.Queue()
        for key in (keys.RUN, keys.STATUS_ANY, keys.lease(rid, SHARED), keys.result(rid, SHARED), keys.batch_all(rid)):
            thief.session.serve(key, "thief", stolen)
        time.sleep(1.0)  # let the declarations propagate (they are refused, or routed)
        infos = []
        for _ in range(20):
            infos.append(honest.ask(keys.RUN, m.RunQuery(worker_id="h")))
            assert admin.status() is not None
        got = 0
        while not stolen.empty():
            stolen.get().reply(b"evil")
            got += 1
        return got, infos
    finally:
        for p in (admin, thief, honest):
            p.close()

def test_nobody_but_the_coordinator_answers_the_run(tmp_path, procs, site):
    got, infos = _hijack_probe(tmp_path, procs, site)
    assert got == 0  # the coordinator's access control refused the thief's queryables
    assert all(isinstance(i, m.RunInfo) for i in infos)


def test_a_query_flood_is_rate_limited_per_peer(tmp_path, procs, site, secure_reference):
    """[server] peer_rate_per_s / peer_burst (coordinator/ratelimit.py): 600 lease requests in
    flight under one identity and 600 undecodable queries get mostly "rate limited" answers
    (counted in status), while an honest worker joining afterwards still brings the run to the
    reference bits (a rate-limited worker waits and asks again; nothing of its is lost)."""
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    cfg = write_hs071_config(tmp_path / "run.toml", batch_size=4, lease_timeout_s=30.0)
    cfg.write_text(cfg.read_text() + "peer_rate_per_s = 50.0\npeer_burst = 50\n")
    coord = procs.start("coord", "coordinator", "--config", str(cfg), "--run-dir",
                        str(tmp_path / "run"), "--listen", ep, "--site", str(site.dir))
    admin = wait_for(lambda: try_or_none(lambda: Peer(site, "admin", ep)), "an admin session", procs=procs)
    mallory = Peer(site, "worker", ep)
    try:
        rid = wait_for(lambda: (d := admin.status()) and d["state"] == "waiting" and d,
                       "state waiting", procs=procs)["run_id"]
        req = codec.encode(m.LeaseRequest(numerics=fingerprint(), run_id=rid, worker_id="flood", host="h", max_jobs=8,
                                          worker_key=secrets.token_hex(16)))
        pending = [mallory.session._z.get(keys.lease(rid, SHARED), payload=req, timeout=30.0) for _ in range(600)]
        pending += [mallory.session._z.get(keys.result(rid, SHARED), payload=b"GOPT" + bytes(40), timeout=30.0)
                    for _ in range(600)]
        limited = 0
        for r in pending:
            for reply in r:
                if reply.ok is None:
                    continue
                msg = codec.decode(reply.ok.payload.to_bytes(), (m.NoWork, m.ErrorReply))
                limited += isinstance(msg, m.ErrorReply) and msg.reason.startswith(m.RATE_LIMITED)
        # at most burst + rate x elapsed of each peer's 600 got through
        assert limited >= 2 * (600 - 50) - 200, limited
        _honest_worker_finishes(procs, coord, ep, site)
    finally:
        admin.close()
        mallory.close()
    res = read_result(tmp_path / "run")
    assert res["x_sha256"] == secure_reference["x_sha256"]
    assert res["server"]["refused"]["rate_limited"] == limited
