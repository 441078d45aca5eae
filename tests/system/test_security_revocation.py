"""Per-worker credentials and their revocation, with real coordinator and worker processes
and real zenoh sessions over TLS on 127.0.0.1 (issue 10: one leaked worker key must be cut
off alone). `gaitopt site add-worker` gives each worker host a certificate of its own
(CN gaitopt-worker-NAME.K); `gaitopt site revoke` takes it out of the access control the
coordinator's session is configured with; with `site init --password-auth`, zenoh's
user-password authentication is a second factor bound to the certificate."""
from __future__ import annotations

import dataclasses
import json
import secrets
import signal
import subprocess
import time

import numpy as np
import pytest

from helpers_proc import GAITOPT, free_port, read_result, wait_exit, wait_for, write_hs071_config
from model.numerics import fingerprint
from protocol import codec, keys
from protocol import messages as m
from protocol import site as site_mod
from protocol.transport import open_session
from secure_peers import Peer, hs071_through_router, load_new_site, try_or_none

pytestmark = pytest.mark.slow


def site_cmd(*args: str) -> str:
    """`gaitopt site ARGS...`: its stdout; the command must succeed."""
    out = subprocess.run([str(GAITOPT), "site", *args], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout


def add_worker(site: site_mod.Site, name: str) -> site_mod.Site:
    """`gaitopt site add-worker`: the worker host's own site directory, loaded."""
    site_cmd("add-worker", str(site.dir), name)
    return site_mod.load_site(site.dir / "workers" / name)


def asks_run(settings: dict, ep: str) -> object:
    """Open a client with ``settings`` and ask for the run: RunInfo, None (nothing answered)
    or the exception that kept the session from opening."""
    try:
        s = open_session("client", connect=(ep,), settings=settings)
    except Exception as exc:  # the link was refused
        return exc
    try:
        rep = s.request(keys.RUN, codec.encode(m.RunQuery(worker_id="probe")), 2.0)
        return None if rep.data is None else codec.decode(rep.data)
    finally:
        s.close()


def test_a_revoked_worker_is_shut_out_when_the_coordinator_restarts(tmp_path, procs, secure_reference):
    """Two workers with their own certificates serve a run; one is revoked, the coordinator
    is killed and restarted with --resume: it admits the other one only. The revoked
    worker's process keeps running and reconnecting, and gets nothing; the other finishes
    with the reference bits."""
    site = load_new_site(tmp_path / "site")
    good, bad = add_worker(site, "good"), add_worker(site, "bad")
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    run_dir = tmp_path / "run"
    cfg = write_hs071_config(tmp_path / "run.toml", batch_size=1)
    coord_args = ("coordinator", "--config", str(cfg), "--run-dir", str(run_dir), "--listen", ep,
                  "--site", str(site.dir), "--eval-delay", "0.15")
    coord = procs.start("coord", *coord_args)
    w_good = procs.start("good", "worker", "--connect", ep, "--site", str(good.dir), "--id", "good")
    w_bad = procs.start("bad", "worker", "--connect", ep, "--site", str(bad.dir), "--id", "bad")
    admin = wait_for(lambda: try_or_none(lambda: Peer(site, "admin", ep)), "an admin session", procs=procs)
    try:
        doc = wait_for(lambda: (d := admin.status()) and d["iteration"] >= 2 and all(
            any(w["id"] == n and w["jobs_done"] > 0 for w in d["workers"]) for n in ("good", "bad")) and d,
            "a checkpoint and both workers with jobs done", procs=procs)
        run_id = doc["run_id"]
    finally:
        admin.close()
    assert "worker credentials admitted: 3" in procs.log_of(coord)  # shared, good, bad

    out = site_cmd("revoke", str(site.dir), "bad", "--reason", "key leaked")
    assert "revoked bad (gaitopt-worker-bad.1" in out
    reg = site_mod.load_site(site.dir).registry
    assert [c.common_name for c in reg.credentials if c.revoked] == ["gaitopt-worker-bad.1"]
    coord.send_signal(signal.SIGKILL)
    wait_exit(coord, procs=procs)
    again = procs.start("coord-resumed", *coord_args, "--resume")
    admin = wait_for(lambda: try_or_none(lambda: Peer(site, "admin", ep)), "an admin session", procs=procs)
    seen: set[str] = set()
    try:
        wait_for(lambda: (d := admin.status()) and d["run_id"] == run_id, "the resumed run", procs=procs)
        # the revoked certificate: the TLS handshake passes (same CA), nothing else does
        assert isinstance(asks_run(site_mod.session_settings(good, "worker"), ep), m.RunInfo)
        assert asks_run(site_mod.session_settings(bad, "worker"), ep) is None
        while again.poll() is None:
            d = admin.status()
            if d:
                seen |= {w["id"] for w in d["workers"] if w["jobs_done"] > 0}
            time.sleep(0.2)
    finally:
        admin.close()
    assert again.returncode == 0, procs.logs()
    res = read_result(run_dir)
    assert res["x_sha256"] == secure_reference["x_sha256"]
    assert "good" in seen and "bad" not in seen, seen
    log = procs.log_of(again)
    assert "resuming from" in log and "worker credentials admitted: 2" in log and "1 revoked" in log
    assert w_bad.poll() is None  # it kept trying; nothing of it reached the run
    for w in (w_good, w_bad):
        w.send_signal(signal.SIGTERM)
    assert wait_exit(w_good, procs=procs) == 0


def test_a_revocation_takes_effect_without_a_restart(tmp_path, procs, secure_reference):
    """Live revocation: `gaitopt site revoke` while the run goes on. The coordinator (the
    same process throughout) sees workers.toml change, reopens its session with the new access
    control and carries on: the revoked worker gets nothing accepted from then on (its lease,
    if it held one, goes back to the queue), the other one's session reconnects by itself and
    finishes the run with the reference bits; status counts the reload."""
    site = load_new_site(tmp_path / "site")
    good, bad = add_worker(site, "good"), add_worker(site, "bad")
    ep = f"tls/127.0.0.1:{free_port()}"
    run_dir = tmp_path / "run"
    cfg = write_hs071_config(tmp_path / "run.toml", batch_size=1)
    coord = procs.start("coord", "coordinator", "--config", str(cfg), "--run-dir", str(run_dir),
                        "--listen", ep, "--site", str(site.dir), "--eval-delay", "0.3")
    procs.start("good", "worker", "--connect", ep, "--site", str(good.dir), "--id", "good")
    w_bad = procs.start("bad", "worker", "--connect", ep, "--site", str(bad.dir), "--id", "bad")

    def status() -> dict | None:  # a new admin session each time: the coordinator's session is reopened
        peer = try_or_none(lambda: Peer(site, "admin", ep))
        if peer is None:
            return None
        try:
            return peer.status()
        finally:
            peer.close()

    def done_by(d: dict, name: str) -> int:
        return sum(w["jobs_done"] for w in d["workers"] if w["id"] == name)

    d = wait_for(lambda: (d := status()) and d["iteration"] >= 1 and done_by(d, "good") > 0
                 and done_by(d, "bad") > 0 and d, "both workers with jobs done", procs=procs)
    assert d["access_reloads"] == 0
    site_cmd("revoke", str(site.dir), "bad", "--reason", "key leaked")
    d = wait_for(lambda: (d := status()) and d["access_reloads"] == 1 and d, "the access control reloaded",
                 timeout=30, procs=procs)
    bad_done, good_done = done_by(d, "bad"), done_by(d, "good")
    assert coord.poll() is None, procs.logs()  # no restart
    assert asks_run(site_mod.session_settings(bad, "worker"), ep) is None  # shut out now
    assert isinstance(asks_run(site_mod.session_settings(good, "worker"), ep), m.RunInfo)
    seen_after, deadline = [], time.monotonic() + 240
    while coord.poll() is None and time.monotonic() < deadline:
        if (d := status()) is not None:
            seen_after.append((done_by(d, "bad"), done_by(d, "good")))
        time.sleep(0.2)
    assert wait_exit(coord, timeout=10, procs=procs) == 0, procs.logs()
    assert seen_after and all(b == bad_done for b, _ in seen_after), (bad_done, seen_after)
    assert max(g for _, g in seen_after) > good_done, seen_after  # the run went on, served by good
    res = read_result(run_dir)
    assert res["x_sha256"] == secure_reference["x_sha256"]
    log = procs.log_of(coord)
    assert "site credentials changed: reopening the session" in log
    assert "worker credentials admitted: 2" in log and "1 revoked" in log
    assert w_bad.poll() is None  # it keeps trying; nothing of it reaches the run


def _settings(site: site_mod.Site, role: str, password: str | None = "", user: str | None = None) -> dict:
    """``role``'s session settings with the zenoh user/password changed: ``password`` None:
    no user-password at all; "": the credential's own."""
    st = site_mod.session_settings(site, role)
    if password is None:
        st.pop("transport/auth/usrpwd")
    elif password or user:
        own_user, own_pw = site.credentials(role)
        st["transport/auth/usrpwd"] = {"user": user or own_user, "password": password or own_pw}
    return st


def test_password_auth_is_a_second_factor_bound_to_the_certificate(tmp_path, procs, secure_reference):
    """`site init --password-auth`: a client with valid certificates but a wrong or no
    password cannot open a session at all; a revoked worker's password no longer exists; a
    valid password with another worker's certificate opens a session that gets nothing; the
    worker with both runs the run to the reference bits."""
    sdir = tmp_path / "site"
    site_cmd("init", str(sdir), "--password-auth")
    site = site_mod.load_site(sdir)
    assert site.config.password_auth
    good, bad = add_worker(site, "good"), add_worker(site, "bad")
    site_cmd("revoke", str(site.dir), "bad")
    site = site_mod.load_site(sdir)
    users = [x.split(":", 1)[0] for x in site.dictionary.read_text().split()]
    assert "gaitopt-worker-good.1" in users and "gaitopt-worker-bad.1" not in users
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    cfg = write_hs071_config(tmp_path / "run.toml", batch_size=1)
    coord = procs.start("coord", "coordinator", "--config", str(cfg), "--run-dir", str(tmp_path / "run"),
                        "--listen", ep, "--site", str(sdir))
    admin = wait_for(lambda: try_or_none(lambda: Peer(site, "admin", ep)), "an admin session", procs=procs)
    try:
        wait_for(lambda: (d := admin.status()) and d["state"] == "waiting", "state waiting", procs=procs)
        assert isinstance(asks_run(_settings(good, "worker"), ep), m.RunInfo)  # both factors
        for label, st in [("wrong password", _settings(good, "worker", "x" * 48)),
                          ("no password", _settings(good, "worker", None)),
                          ("revoked worker, its own password", _settings(bad, "worker"))]:
            got = asks_run(st, ep)
            assert isinstance(got, Exception) and "Unable to connect" in str(got), (label, got)
        # good's user and password with the shared worker certificate: the session opens
        # (the dictionary knows the user) but the access control wants the matching certificate
        good_user, good_pw = good.credentials("worker")
        assert asks_run(_settings(site, "worker", good_pw, good_user), ep) is None
        assert isinstance(asks_run(_settings(site, "worker"), ep), m.RunInfo)  # shared: both its own
        w = procs.start("good", "worker", "--connect", ep, "--site", str(good.dir), "--id", "good")
        assert wait_exit(coord, timeout=180, procs=procs) == 0, procs.logs()
        w.send_signal(signal.SIGTERM)
        assert wait_exit(w, procs=procs) == 0
    finally:
        admin.close()
    res = read_result(tmp_path / "run")
    assert res["x_sha256"] == secure_reference["x_sha256"]
    assert "user-password authentication on" in procs.log_of(coord)
    zd = (sdir / "zenohd.json5").read_text()
    conf = json.loads(zd[zd.index("{"):])
    assert conf["transport"]["auth"]["usrpwd"]["dictionary_file"] == str(site.dictionary)


@pytest.mark.parametrize("password_auth", [False, True], ids=["acl", "acl+password"])
def test_through_a_router_the_router_shuts_out_a_revoked_worker(tmp_path, procs, secure_reference,
                                                                password_auth):
    """With a router (`gaitopt router --site`) between them, the coordinator sees workers
    only through the router's link, so the router's access control is the one that must
    drop a revoked worker. Without password_auth the revoked worker's session to the router
    opens and gets nothing; with it (the coordinator then shows its own user to the router)
    it cannot open, nor can a valid certificate with a wrong password. The valid worker
    ends the run with the reference bits."""
    sdir = tmp_path / "site"
    site_cmd("init", str(sdir), *(["--password-auth"] if password_auth else []))
    site = site_mod.load_site(sdir)
    good, bad = add_worker(site, "good"), add_worker(site, "bad")
    site_cmd("revoke", str(sdir), "bad")
    router, coord, admin, rep = hs071_through_router(procs, tmp_path, site)
    try:
        assert isinstance(asks_run(site_mod.session_settings(good, "worker"), rep), m.RunInfo)
        got = asks_run(site_mod.session_settings(bad, "worker"), rep)
        if password_auth:
            assert isinstance(got, Exception) and "Unable to connect" in str(got), got
            got = asks_run(_settings(good, "worker", "y" * 48), rep)
            assert isinstance(got, Exception) and "Unable to connect" in str(got), got
        else:
            assert got is None  # connected, and nothing answered
        w = procs.start("good", "worker", "--connect", rep, "--site", str(good.dir), "--id", "good")
        assert wait_exit(coord, timeout=180, procs=procs) == 0, procs.logs()
    finally:
        admin.close()
    assert read_result(tmp_path / "run")["x_sha256"] == secure_reference["x_sha256"]
    for p in (w, router):
        p.send_signal(signal.SIGTERM)
    for p in (w, router):
        assert wait_exit(p, procs=procs) == 0, procs.logs()


def test_zenohd_with_the_sites_config_checks_passwords_and_shuts_out_a_revoked_worker(tmp_path, procs,
                                                                                       secure_reference):
    """zenohd itself (not our Python router) run with the zenohd.json5 that `site init
    --password-auth` writes: TLS, the router's access control, user-password authentication
    against passwords.txt. A revoked worker, and a valid certificate with a wrong password,
    cannot open a session through it; the valid worker ends the run with the reference bits."""
    from zenohd_bin import find_zenohd
    zenohd, why = find_zenohd()
    if zenohd is None:
        pytest.skip(why)
    sdir = tmp_path / "site"
    site_cmd("init", str(sdir), "--password-auth")
    site = site_mod.load_site(sdir)
    good, bad = add_worker(site, "good"), add_worker(site, "bad")
    site_cmd("revoke", str(sdir), "bad")
    router, coord, admin, rep = hs071_through_router(procs, tmp_path, site_mod.load_site(sdir), zenohd=zenohd)
    try:
        assert isinstance(asks_run(site_mod.session_settings(good, "worker"), rep), m.RunInfo)
        for label, st in [("revoked worker", site_mod.session_settings(bad, "worker")),
                          ("wrong password", _settings(good, "worker", "z" * 48)),
                          ("no password", _settings(good, "worker", None))]:
            got = asks_run(st, rep)
            assert isinstance(got, Exception) and "Unable to connect" in str(got), (label, got)
        w = procs.start("good", "worker", "--connect", rep, "--site", str(good.dir), "--id", "good")
        assert wait_exit(coord, timeout=180, procs=procs) == 0, procs.logs()
    finally:
        admin.close()
    assert read_result(tmp_path / "run")["x_sha256"] == secure_reference["x_sha256"]
    w.send_signal(signal.SIGTERM)
    assert wait_exit(w, procs=procs) == 0, procs.logs()
    router.send_signal(signal.SIGINT)  # zenohd stops on SIGINT
    assert wait_exit(router, procs=procs) in (0, -signal.SIGINT), procs.logs()


def test_the_certificate_not_the_payload_says_which_worker_answered(tmp_path, procs, secure_reference):
    """Worker identity from the authenticated session: each worker certificate may use only
    the keys with its own credential name (the access control), so the key a query came on
    says which certificate sent it. A session of certificate b cannot use a's keys at all
    (nothing answers), and a result for a's lease sent on b's own key, with a's real lease
    token, is refused and counted; status shows each worker's credential; a's result on its
    own key is taken, and the run ends with the reference bits."""
    site = load_new_site(tmp_path / "site")
    a, b = add_worker(site, "a"), add_worker(site, "b")
    assert a.worker_credential() == "a.1" and b.worker_credential() == "b.1"
    ep = f"tls/127.0.0.1:{free_port()}"
    cfg = write_hs071_config(tmp_path / "run.toml", batch_size=1, lease_timeout_s=30.0)
    coord = procs.start("coord", "coordinator", "--config", str(cfg), "--run-dir", str(tmp_path / "run"),
                        "--listen", ep, "--site", str(site.dir))
    admin = wait_for(lambda: try_or_none(lambda: Peer(site, "admin", ep)), "an admin session", procs=procs)
    pa, pb = Peer(a, "worker", ep), Peer(b, "worker", ep)
    try:
        rid = wait_for(lambda: (d := admin.status()) and d["state"] == "waiting" and d["run_id"],
                       "state waiting", procs=procs)
        ka, kb = secrets.token_hex(16), secrets.token_hex(16)
        ia, ib = keys.worker_identity("wa", ka), keys.worker_identity("wb", kb)
        pa.session.token(keys.worker_token(rid, ia, "a.1"))
        pb.session.token(keys.worker_token(rid, ib, "b.1"))
        pb.session.token(keys.worker_token(rid, keys.worker_identity("posing", kb), "a.1"))  # denied
        req_a = m.LeaseRequest(numerics=fingerprint(), run_id=rid, worker_id="wa", host="ha", max_jobs=1, worker_key=ka)
        lease = wait_for(lambda: isinstance(r := pa.ask(keys.lease(rid, "a.1"), req_a), m.Lease) and r,
                         "a lease for a", procs=procs)
        assert lease.worker == keys.bound_identity("a.1", ia)
        # b on a's keys: the access control drops it, nothing answers
        req_b = m.LeaseRequest(numerics=fingerprint(), run_id=rid, worker_id="wb", host="hb", max_jobs=1, worker_key=kb)
        assert pb.ask(keys.lease(rid, "a.1"), req_b, 2.0) is None
        job = lease.jobs[0]
        res = m.ResultMsg(run_id=rid, batch_id=lease.batch_id, index=job.index, worker_id="wa",
                          cost=0.0, eq=np.zeros(1), ineq=np.zeros(1), ok=True, reason="", cpu_s=0.0,
                          token=lease.token)
        assert pb.ask(keys.result(rid, "a.1"), res, 2.0) is None
        # a's real token on b's own key: refused, counted
        rep = pb.ask(keys.result(rid, "b.1"), res)
        assert isinstance(rep, m.ErrorReply) and "another worker credential" in rep.reason, rep
        doc = admin.status()
        assert doc["refused"].get("result_wrong_credential") == 1, doc["refused"]
        by_id = {w["id"]: w for w in doc["workers"]}
        assert by_id["wa"]["credential"] == "a.1" and by_id["wb"]["credential"] == "b.1"
        assert "posing" not in by_id  # its token under a's name never reached the coordinator
        # a hands its lease back the honest way (a worker error requeues the job), then a real
        # worker with a's certificate serves the run to its end
        rep = pa.ask(keys.result(rid, "a.1"), dataclasses.replace(res, ok=False, reason=m.WORKER_ERROR + "test"))
        assert isinstance(rep, m.Ack), rep
        w = procs.start("worker-a", "worker", "--connect", ep, "--site", str(a.dir), "--id", "real-a")
        assert wait_exit(coord, timeout=180, procs=procs) == 0, procs.logs()
    finally:
        for p in (admin, pa, pb):
            p.close()
    assert read_result(tmp_path / "run")["x_sha256"] == secure_reference["x_sha256"]
    w.send_signal(signal.SIGTERM)
    assert wait_exit(w, procs=procs) == 0, procs.logs()
