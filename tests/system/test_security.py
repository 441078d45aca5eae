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
import os
import secrets
import signal
import stat
import subprocess
import time

import numpy as np
import pytest

from helpers_proc import GAITOPT, Procs, free_port, read_result, wait_exit, wait_for, write_hs071_config
from protocol import codec, keys
from protocol import messages as m
from protocol import site as site_mod
from protocol.transport import open_session

pytestmark = pytest.mark.slow


def _init_site(path) -> site_mod.Site:
    out = subprocess.run([str(GAITOPT), "site", "init", str(path)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return site_mod.load_site(path)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    return _init_site(tmp_path_factory.mktemp("site") / "site")


class Peer:
    """A session of this test process with ``role``'s certificate (None: a TLS client with
    the CA but no certificate of its own)."""

    def __init__(self, site: site_mod.Site, role: str | None, endpoint: str):
        if role is None:
            settings = {"transport/link/tls": {"root_ca_certificate": str(site.dir / "ca.pem")}}
        else:
            settings = site_mod.session_settings(site, role)
        self.session = open_session("client", connect=(endpoint,), settings=settings)

    def ask(self, key: str, msg, timeout: float = 5.0):
        """The decoded reply to ``msg`` on ``key``, or None when nothing answered."""
        rep = self.session.request(key, msg if isinstance(msg, bytes) else codec.encode(msg), timeout)
        return None if rep.data is None else codec.decode(rep.data)

    def status(self) -> dict | None:
        rep = self.session.request(keys.STATUS_ANY, b"", 3.0)
        return None if rep.data is None else json.loads(rep.data)

    def close(self) -> None:
        self.session.close()


def _run(tmp_path, procs, tag: str, n_workers: int, site=None, extra=()) -> dict:
    port = free_port()
    proto, site_args = ("tls", ["--site", str(site.dir)]) if site else ("tcp", [])
    ep = f"{proto}/127.0.0.1:{port}"
    cfg = write_hs071_config(tmp_path / f"{tag}.toml", batch_size=1)
    coord = procs.start(f"coord-{tag}", "coordinator", "--config", str(cfg), "--run-dir",
                        str(tmp_path / f"run-{tag}"), "--listen", ep, *site_args, *extra)
    workers = [procs.start(f"w{tag}{i}", "worker", "--connect", ep, "--id", f"w{tag}{i}", *site_args)
               for i in range(n_workers)]
    assert wait_exit(coord, procs=procs) == 0, procs.logs()
    for w in workers:
        w.send_signal(signal.SIGTERM)
    for w in workers:
        assert wait_exit(w, procs=procs) == 0, procs.logs()
    return read_result(tmp_path / f"run-{tag}")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Plain TCP on loopback, 1 coordinator + 2 workers: the bits every secured run must give."""
    tmp = tmp_path_factory.mktemp("ref")
    procs = Procs(tmp / "logs")
    try:
        return _run(tmp, procs, "ref", 2)
    finally:
        procs.kill_all()


# ------------------------------------------------------------------------------ site files
def test_site_init_keys_are_private_and_it_refuses_to_overwrite(site, tmp_path):
    assert stat.S_IMODE(os.stat(site.dir).st_mode) == 0o700
    for role in ("coordinator", "router", "worker", "admin"):
        pem, key = site.cert(role)
        assert stat.S_IMODE(os.stat(key).st_mode) == 0o600, key
        subj = subprocess.run(["openssl", "x509", "-in", str(pem), "-noout", "-subject"],
                              capture_output=True, text=True, check=True).stdout
        assert f"gaitopt-{role}" in subj
        ok = subprocess.run(["openssl", "verify", "-CAfile", str(site.dir / "ca.pem"), str(pem)],
                            capture_output=True, text=True)
        assert ok.returncode == 0, ok.stderr
    assert stat.S_IMODE(os.stat(site.dir / "ca.key").st_mode) == 0o600
    again = subprocess.run([str(GAITOPT), "site", "init", str(site.dir)], capture_output=True,
                           text=True, timeout=60)
    assert again.returncode == 2 and "refusing to overwrite" in again.stderr
    # a key readable by others is refused with the fix in the message
    bad = _init_site(tmp_path / "loose")
    os.chmod(bad.cert("worker")[1], 0o644)
    with pytest.raises(site_mod.SiteError, match="chmod 600"):
        site_mod.session_settings(bad, "worker")
    zd = (site.dir / "zenohd.json5").read_text()
    conf = json.loads(zd[zd.index("{"):])
    assert conf["access_control"]["default_permission"] == "deny"
    assert "rest" not in conf["plugins"] and conf["adminspace"]["enabled"] is False
    assert conf["listen"]["endpoints"][0].startswith("tls/")


def test_endpoint_policy(site):
    warn = site_mod.check_endpoints(["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:1"], None, False)
    assert len(warn) == 3 and all("plain tcp" in w for w in warn)
    for ep in ("tcp/0.0.0.0:7447", "tcp/10.1.2.3:7447", "tcp/[::]:7447", "tcp/node1:7447"):
        with pytest.raises(site_mod.SiteError, match="--insecure"):
            site_mod.check_endpoints([ep], None, False)
        assert "--insecure" in site_mod.check_endpoints([ep], None, True)[0]
    with pytest.raises(site_mod.SiteError, match="tls needs a site"):
        site_mod.check_endpoints(["tls/127.0.0.1:7447"], None, False)
    with pytest.raises(site_mod.SiteError, match="must be tls/"):
        site_mod.check_endpoints(["tcp/127.0.0.1:7447"], site, False)
    assert site_mod.check_endpoints(["tls/0.0.0.0:7447"], site, False) == []
    out = subprocess.run([str(GAITOPT), "worker", "--connect", "tcp/10.1.2.3:7447"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--insecure" in out.stderr


def test_status_forgets_silent_workers_and_stays_bounded():
    from coordinator.status import Status
    st = Status(run_id="r", problem="hs071", max_workers=4)
    for k in range(10):
        st.token(f"w{k}.{k:012x}", True)
    assert len(st.workers) == 4 and st.forgotten_workers == 6  # unproven ones evicted
    st.token("w9.000000000009", False)
    st.workers["w9.000000000009"].last_seen -= 100
    assert st.forget(60.0, holding=set()) == 1 and "w9.000000000009" not in st.workers
    st.token("w8.000000000008", False)
    st.workers["w8.000000000008"].last_seen -= 100
    assert st.forget(60.0, holding={"w8.000000000008"}) == 0  # it still holds a lease
    st.seen("w7.000000000007", host="H" * 100000)
    assert len(st.workers["w7.000000000007"].host) == 64


def test_access_control_tables_deny_by_default():
    for role in ("coordinator", "worker", "admin", "router"):
        acl = site_mod.access_control(role)
        assert acl["enabled"] is True and acl["default_permission"] == "deny"
        assert all(r["permission"] == "allow" for r in acl["rules"])
        ids = {r["id"] for r in acl["rules"]}
        assert ids == {i for p in acl["policies"] for i in p["rules"]}
    coord = site_mod.access_control("coordinator")
    by_id = {r["id"]: r for r in coord["rules"]}
    subjects = {s["id"]: s["cert_common_names"] for s in coord["subjects"]}
    # nobody may declare a queryable on, or put into, the coordinator's keys
    for p in coord["policies"]:
        for rid in p["rules"]:
            r = by_id[rid]
            if "ingress" in r["flows"]:
                assert not {"declare_queryable", "put", "delete"} & set(r["messages"]), r
    assert subjects["admin"] == ["gaitopt-admin"] and "admin-queries-in" in by_id
    assert set(by_id["admin-queries-in"]["key_exprs"]) == set(site_mod.STATUS_KEYS)


# ------------------------------------------------------------------------------ runs
def test_tls_run_gives_the_plain_tcp_bits(tmp_path, procs, site, reference):
    res = _run(tmp_path, procs, "tls", 2, site=site)
    assert res["x_sha256"] == reference["x_sha256"]
    assert res["evaluations"] == reference["evaluations"]
    assert res["server"]["refused"] == {} and res["server"]["rejected_messages"] == 0


def test_attacks_against_a_tls_coordinator(tmp_path, procs, site, reference):
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    cfg = write_hs071_config(tmp_path / "run.toml", batch_size=1, lease_timeout_s=30.0)
    coord = procs.start("coord", "coordinator", "--config", str(cfg), "--run-dir",
                        str(tmp_path / "run"), "--listen", ep, "--site", str(site.dir),
                        "--eval-delay", "0.05")
    admin = wait_for(lambda: _try(lambda: Peer(site, "admin", ep)), "an admin session", procs=procs)
    mallory = Peer(site, "worker", ep)  # an insider: a valid worker certificate, no lease
    guest = Peer(site, "admin", ep)  # a valid certificate of the wrong role
    try:
        doc = wait_for(lambda: (d := admin.status()) and d["state"] == "waiting" and d,
                       "state waiting", procs=procs)
        rid = doc["run_id"]

        # (5) no certificate, a foreign CA's certificate, plain TCP: no session at all
        with pytest.raises(Exception):
            Peer(site, None, ep)
        foreign = _init_site(tmp_path / "foreign")
        with pytest.raises(Exception):
            Peer(foreign, "worker", ep)
        with pytest.raises(Exception):
            open_session("client", connect=(f"tcp/127.0.0.1:{port}",))
        # (5) a certificate of the wrong role reads and sends nothing on the work keys, and a
        # worker certificate reads no status
        lease_req = m.LeaseRequest(run_id=rid, worker_id="g", host="h", max_jobs=8,
                                   worker_key=secrets.token_hex(16))
        assert guest.ask(keys.lease(rid), lease_req, 2.0) is None
        assert guest.ask(keys.batch(rid, 0), m.BatchQuery(run_id=rid, batch_id=0, worker_id="g"), 2.0) is None
        assert mallory.status() is None
        # (5) without a lease token the batch (current x, problem config) is not handed out
        rep = mallory.ask(keys.batch(rid, 0), m.BatchQuery(run_id=rid, batch_id=0, worker_id="m"))
        assert isinstance(rep, m.ErrorReply) and "token" in rep.reason

        # (4) lease requests under ever new names without a liveliness token get nothing
        for k in range(20):
            rep = mallory.ask(keys.lease(rid), dataclasses.replace(
                lease_req, worker_id=f"ghost{k}", worker_key=secrets.token_hex(16)))
            assert isinstance(rep, m.NoWork) and "liveliness" in rep.reason, rep
        # (4) hoarders with tokens: one job each while unproven, never answered
        hoarded = []
        for k in range(3):
            wkey = secrets.token_hex(16)
            mallory.session.token(keys.worker_token(rid, keys.worker_identity(f"hoard{k}", wkey)))
            req = dataclasses.replace(lease_req, worker_id=f"hoard{k}", worker_key=wkey)
            lease = wait_for(lambda: isinstance(r := mallory.ask(keys.lease(rid), req), m.Lease) and r,
                             f"a lease for hoard{k}", procs=procs)
            assert len(lease.jobs) == 1  # probation: one job at a time
            hoarded.append(lease)
        # (4) an absurd string is refused by the codec and never reaches status or the log
        huge = dataclasses.replace(lease_req, host="H" * 262144)
        with pytest.raises(codec.ProtocolError, match="exceeds the limit"):
            codec.encode(huge)  # our own side never sends it
        raw = _encode_unchecked(huge)
        rep = mallory.ask(keys.lease(rid), raw)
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
        forged = m.ResultMsg(run_id=rid, batch_id=batch, index=0, worker_id=honest["identity"],
                             cost=0.0, eq=np.zeros(1), ineq=np.zeros(1), ok=True, reason="",
                             cpu_s=0.0, token=secrets.token_hex(16))
        for wid in ("wA", honest["identity"]):
            rep = mallory.ask(keys.result(rid), dataclasses.replace(forged, worker_id=wid))
            assert isinstance(rep, m.ErrorReply) and "token" in rep.reason, rep
        # (2) a hoarder's real token does not cover another job
        other = next(i for i in range(4) if i != hoarded[0].jobs[0].index)
        rep = mallory.ask(keys.result(rid), dataclasses.replace(
            forged, batch_id=hoarded[0].batch_id, index=other, token=hoarded[0].token))
        assert isinstance(rep, m.ErrorReply), rep
        # (3) forged worker errors under invented names and under the honest worker's
        for wid in ("inv1", "inv2", "inv3", "wA"):
            rep = mallory.ask(keys.result(rid), dataclasses.replace(
                forged, worker_id=wid, ok=False, reason=m.WORKER_ERROR + "forged"))
            assert isinstance(rep, m.ErrorReply) and "token" in rep.reason, rep
        # (4) a flood of garbage queries does not stop the main loop for long
        t0 = time.monotonic()
        replies = [mallory.session._z.get(keys.result(rid), payload=b"GOPT" + bytes(40), timeout=30.0)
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
    assert res["x_sha256"] == reference["x_sha256"]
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


def test_result_batches_need_the_tokens_of_their_leases(tmp_path, procs, site, reference):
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
    admin = wait_for(lambda: _try(lambda: Peer(site, "admin", ep)), "an admin session", procs=procs)
    mallory = Peer(site, "worker", ep)  # one session, several worker identities
    try:
        doc = wait_for(lambda: (d := admin.status()) and d["state"] == "waiting" and d,
                       "state waiting", procs=procs)
        rid = doc["run_id"]
        leases, idents = [], []
        for k in range(2):
            wkey = secrets.token_hex(16)
            idents.append(keys.worker_identity(f"bat{k}", wkey))
            mallory.session.token(keys.worker_token(rid, idents[-1]))
            req = m.LeaseRequest(run_id=rid, worker_id=f"bat{k}", host="h", max_jobs=8, worker_key=wkey)
            leases.append(wait_for(lambda: isinstance(r := mallory.ask(keys.lease(rid), req), m.Lease) and r,
                                   f"a lease for bat{k}", procs=procs))
        l0, l1 = leases
        assert l0.token and l0.token != l1.token and l0.worker == idents[0] and len(l0.jobs) == 1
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
            rep = mallory.ask(keys.result(rid), rb)
            assert isinstance(rep, m.ErrorReply) and "token" in rep.reason, rep  # no AckBatch, no lease
        doc = admin.status()
        assert doc["refused"].get("result_without_lease") == len(forged), doc["refused"]
        assert all(x["jobs_done"] == 0 for x in doc["workers"]), doc["workers"]

        # the honest batch: acked, and the next lease (new token, same identity) rides along
        rep = mallory.ask(keys.result(rid), batch(r0))
        assert isinstance(rep, m.AckBatch) and [a.status for a in rep.acks] == ["accepted"], rep
        nxt = rep.lease
        assert isinstance(nxt, m.Lease) and nxt.jobs, nxt
        assert nxt.worker == idents[0] and len(nxt.token) == 32 and nxt.token not in (l0.token, l1.token)
        answers = [worker_evaluate.evaluate_job(ctx, j, "bat0", rid, nxt.token) for j in nxt.jobs]
        # the old lease's token does not cover the new lease's jobs
        rep = mallory.ask(keys.result(rid), batch(*[dataclasses.replace(a, token=l0.token) for a in answers],
                                                  next_jobs=0))
        assert isinstance(rep, m.ErrorReply) and "token" in rep.reason, rep
        rep = mallory.ask(keys.result(rid), batch(*answers, next_jobs=0))
        assert isinstance(rep, m.AckBatch) and rep.lease is None
        assert {a.status for a in rep.acks} <= {"accepted", "duplicate"}, rep

        w = procs.start("wA", "worker", "--connect", ep, "--site", str(site.dir), "--id", "wA")
        assert wait_exit(coord, timeout=180, procs=procs) == 0, procs.logs()
        w.send_signal(signal.SIGTERM)
        assert wait_exit(w, procs=procs) == 0
    finally:
        admin.close()
        mallory.close()
    res = read_result(tmp_path / "run")
    assert res["x_sha256"] == reference["x_sha256"]
    # the honest worker's batches were never refused: exactly the forged ones are counted
    assert res["server"]["refused"].get("result_without_lease") == len(forged) + 1, res["server"]["refused"]


def _try(fn):
    try:
        return fn()
    except Exception:
        return None


def _encode_unchecked(msg) -> bytes:
    """Encode ``msg`` as a hostile peer would: without this side's length limits."""
    saved = codec.MAX_STR
    codec.MAX_STR = 1 << 30
    try:
        return codec.encode(msg)
    finally:
        codec.MAX_STR = saved


def test_shipped_secure_zenohd_config_is_the_generated_one():
    """deploy/zenohd/zenohd-secure.json5 must not drift from what `site init` writes."""
    from pathlib import Path

    from protocol.site_cli import zenohd_text
    shipped = Path(__file__).resolve().parents[2] / "deploy" / "zenohd" / "zenohd-secure.json5"
    assert shipped.read_text() == zenohd_text(Path("/etc/gaitopt/site"))


def test_tls_through_a_router_gives_the_same_bits(tmp_path, procs, site, reference):
    """Coordinator and workers each connect over TLS to `gaitopt router --site` (the
    router's access control is the one in zenohd.json5): same bits; an admin reads status
    through it, a worker certificate does not."""
    rport, cport = free_port(), free_port()
    rep = f"tls/127.0.0.1:{rport}"
    s = ["--site", str(site.dir)]
    router = procs.start("router", "router", "--listen", rep, *s)
    cfg = write_hs071_config(tmp_path / "run.toml", batch_size=1)
    coord = procs.start("coord", "coordinator", "--config", str(cfg), "--run-dir", str(tmp_path / "run"),
                        "--listen", f"tls/127.0.0.1:{cport}", "--connect", rep, *s)
    admin = wait_for(lambda: _try(lambda: Peer(site, "admin", rep)), "an admin session", procs=procs)
    try:
        wait_for(lambda: (d := admin.status()) and d["state"] == "waiting", "status through the router",
                 procs=procs)
        mallory = Peer(site, "worker", rep)
        try:
            assert mallory.status() is None
        finally:
            mallory.close()
        workers = [procs.start(f"w{i}", "worker", "--connect", rep, "--id", f"w{i}", *s) for i in range(2)]
        assert wait_exit(coord, procs=procs) == 0, procs.logs()
    finally:
        admin.close()
    assert read_result(tmp_path / "run")["x_sha256"] == reference["x_sha256"]
    for p in workers + [router]:
        p.send_signal(signal.SIGTERM)
    for p in workers + [router]:
        assert wait_exit(p, procs=procs) == 0, procs.logs()


def _verify_config(path, fraction: float, wait_s: float):
    path.write_text('problem = "hs071"\n\n[server]\nbatch_size = 1\nlease_timeout_s = 30.0\n'
                    f"verify_fraction = {fraction}\nverify_wait_s = {wait_s}\n")
    return path


class Liar:
    """A peer with a valid worker certificate that answers every job it is leased with cost
    0 and zero constraints (the issue's attack 1), until it is refused."""

    def __init__(self, site, endpoint: str, run_id: str):
        import threading
        self.peer = Peer(site, "worker", endpoint)
        self.key = secrets.token_hex(16)
        self.identity = keys.worker_identity("liar", self.key)
        self.peer.session.token(keys.worker_token(run_id, self.identity))
        self.rid, self.lies, self.refusal = run_id, 0, ""
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self):
        req = m.LeaseRequest(run_id=self.rid, worker_id="liar", host="h", max_jobs=8, worker_key=self.key)
        while not self.stop.is_set():
            rep = self.peer.ask(keys.lease(self.rid), req)
            if isinstance(rep, m.ErrorReply):
                self.refusal = rep.reason
                return
            if not isinstance(rep, m.Lease):
                self.stop.wait(0.05)
                continue
            for job in rep.jobs:
                ack = self.peer.ask(keys.result(self.rid), m.ResultMsg(
                    run_id=self.rid, batch_id=rep.batch_id, index=job.index, worker_id="liar",
                    cost=0.0, eq=np.zeros(1), ineq=np.zeros(1), ok=True, reason="", cpu_s=0.0,
                    token=rep.token))
                self.lies += isinstance(ack, m.Ack)

    def close(self):
        self.stop.set()
        self.thread.join(timeout=30)
        self.peer.close()


def test_a_lying_worker_is_caught_by_redundant_evaluation(tmp_path, procs, site, reference):
    """Attack 1 by an insider with a valid worker certificate: with verify_fraction = 1 its
    answers are contradicted by two honest workers, it is barred, and the run ends with the
    reference bits."""
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    s = ["--site", str(site.dir)]
    coord = procs.start("coord", "coordinator", "--config", str(_verify_config(tmp_path / "v.toml", 1.0, 60.0)),
                        "--run-dir", str(tmp_path / "run"), "--listen", ep, *s)
    admin = wait_for(lambda: _try(lambda: Peer(site, "admin", ep)), "an admin session", procs=procs)
    liar = None
    try:
        rid = wait_for(lambda: (d := admin.status()) and d["state"] == "waiting" and d["run_id"],
                       "state waiting", procs=procs)
        liar = Liar(site, ep, rid)
        wait_for(lambda: liar.lies > 0, "the liar's first lie", procs=procs)
        workers = [procs.start(f"w{i}", "worker", "--connect", ep, "--id", f"w{i}", *s) for i in range(2)]
        assert wait_exit(coord, procs=procs) == 0, procs.logs()
    finally:
        admin.close()
        if liar is not None:
            liar.close()
    res = read_result(tmp_path / "run")
    assert res["x_sha256"] == reference["x_sha256"]
    ver = res["server"]["verification"]
    assert ver["barred_workers"] == [liar.identity], ver
    assert ver["mismatches"] >= 1 and ver["verified_jobs"] > 0
    assert "barred" in liar.refusal
    for w in workers:
        w.send_signal(signal.SIGTERM)
        assert wait_exit(w, procs=procs) == 0


def test_verification_with_one_worker_keeps_the_bits(tmp_path, procs, reference):
    """A one-worker run cannot get second opinions: the single answers stand (counted as
    unverified) and the bits are the reference's."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    coord = procs.start("coord", "coordinator", "--config", str(_verify_config(tmp_path / "v.toml", 0.5, 0.2)),
                        "--run-dir", str(tmp_path / "run"), "--listen", ep)
    w = procs.start("w", "worker", "--connect", ep, "--id", "w")
    assert wait_exit(coord, procs=procs) == 0, procs.logs()
    w.send_signal(signal.SIGTERM)
    assert wait_exit(w, procs=procs) == 0
    res = read_result(tmp_path / "run")
    assert res["x_sha256"] == reference["x_sha256"]
    ver = res["server"]["verification"]
    assert ver["unverified_jobs"] > 0 and ver["barred_workers"] == [] and ver["mismatches"] == 0


def _hijack_probe(tmp_path, procs, site) -> tuple[int, object]:
    """A worker-certificate peer declares queryables on every run key; a worker and an admin
    then ask the coordinator as usual. (queries the hijacker received, RunInfo the worker got)."""
    import queue
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    procs.start("coord", "coordinator", "--problem", "hs071", "--run-dir", str(tmp_path / "run"),
                "--listen", ep, "--site", str(site.dir))
    admin = wait_for(lambda: _try(lambda: Peer(site, "admin", ep)), "an admin session", procs=procs)
    thief, honest = Peer(site, "worker", ep), Peer(site, "worker", ep)
    try:
        rid = wait_for(lambda: (d := admin.status()) and d.get("run_id"), "a run id", procs=procs)
        stolen: queue.Queue = queue.Queue()
        for key in (keys.RUN, keys.STATUS_ANY, keys.lease(rid), keys.result(rid), keys.batch_all(rid)):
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
