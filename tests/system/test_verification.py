"""Redundant evaluation against a lying worker with a valid certificate, and its one-worker
case; real processes and sessions. (Split from test_security.py.)"""
from __future__ import annotations

import secrets
import signal
import subprocess

import numpy as np
import pytest

from helpers_proc import GAITOPT, free_port, read_result, wait_exit, wait_for
from model.numerics import fingerprint
from protocol import keys
from protocol import messages as m
from protocol import site as site_mod
from secure_peers import Peer, try_or_none

SHARED = "shared"  # the credential of the site's shared worker certificate (protocol/keys.py)

pytestmark = pytest.mark.slow


def _verify_config(path, fraction: float, wait_s: float):
    path.write_text('problem = "hs071"\n\n[server]\nbatch_size = 1\nlease_timeout_s = 30.0\n'
                    f"verify_fraction = {fraction}\nverify_wait_s = {wait_s}\n")
    return path

class Liar:
    """A peer with a valid worker certificate that answers every job it is leased with cost
    0 and zero constraints (the issue's attack 1), until it is refused."""

    def __init__(self, site, endpoint: str, run_id: str, cred: str = SHARED):
        import threading
        self.peer = Peer(site, "worker", endpoint)
        self.cred = cred
        self.key = secrets.token_hex(16)
        self.identity = keys.worker_identity("liar", self.key)
        self.peer.session.token(keys.worker_token(run_id, self.identity, cred))
        self.rid, self.lies, self.refusal = run_id, 0, ""
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self):
        req = m.LeaseRequest(numerics=fingerprint(), run_id=self.rid, worker_id="liar", host="h", max_jobs=8, worker_key=self.key)
        while not self.stop.is_set():
            rep = self.peer.ask(keys.lease(self.rid, self.cred), req)
            if isinstance(rep, m.ErrorReply):
                self.refusal = rep.reason
                return
            if not isinstance(rep, m.Lease):
                self.stop.wait(0.05)
                continue
            for job in rep.jobs:
                ack = self.peer.ask(keys.result(self.rid, self.cred), m.ResultMsg(
                    run_id=self.rid, batch_id=rep.batch_id, index=job.index, worker_id="liar",
                    cost=0.0, eq=np.zeros(1), ineq=np.zeros(1), ok=True, reason="", cpu_s=0.0,
                    token=rep.token))
                self.lies += isinstance(ack, m.Ack)

    def close(self):
        self.stop.set()
        self.thread.join(timeout=30)
        self.peer.close()

def test_a_lying_worker_is_caught_by_redundant_evaluation(tmp_path, procs, site, secure_reference):
    """Attack 1 by an insider with a valid worker certificate: with verify_fraction = 1 its
    answers are contradicted by two honest workers, it is barred, and the run ends with the
    reference bits."""
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    s = ["--site", str(site.dir)]
    # the liar holds a certificate of its own (its host's); the honest workers the shared one
    out = subprocess.run([str(GAITOPT), "site", "add-worker", str(site.dir), "liar"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    liar_site = site_mod.load_site(site.dir / "workers" / "liar")
    coord = procs.start("coord", "coordinator", "--config", str(_verify_config(tmp_path / "v.toml", 1.0, 60.0)),
                        "--run-dir", str(tmp_path / "run"), "--listen", ep, *s)
    admin = wait_for(lambda: try_or_none(lambda: Peer(site, "admin", ep)), "an admin session", procs=procs)
    liar = again = None
    try:
        rid = wait_for(lambda: (d := admin.status()) and d["state"] == "waiting" and d["run_id"],
                       "state waiting", procs=procs)
        liar = Liar(liar_site, ep, rid, cred="liar.1")
        wait_for(lambda: liar.lies > 0, "the liar's first lie", procs=procs)
        workers = [procs.start(f"w{i}", "worker", "--connect", ep, "--id", f"w{i}", *s) for i in range(2)]
        wait_for(lambda: "barred" in liar.refusal, "the liar barred", timeout=120, procs=procs)
        # the same certificate in a new process (a new key, a new identity): refused at once
        again = Liar(liar_site, ep, rid, cred="liar.1")
        wait_for(lambda: "barred" in again.refusal, "the liar's second process refused", procs=procs)
        assert again.lies == 0
        assert wait_exit(coord, procs=procs) == 0, procs.logs()
    finally:
        admin.close()
        for p in (liar, again):
            if p is not None:
                p.close()
    res = read_result(tmp_path / "run")
    assert res["x_sha256"] == secure_reference["x_sha256"]
    ver = res["server"]["verification"]
    # the liar's identity, and its certificate: every later session of it is refused too
    assert ver["barred_workers"] == [keys.bound_identity("liar.1", liar.identity), "credential:liar.1"], ver
    assert ver["mismatches"] >= 1 and ver["verified_jobs"] > 0
    assert "barred" in liar.refusal
    for w in workers:
        w.send_signal(signal.SIGTERM)
        assert wait_exit(w, procs=procs) == 0

def test_verification_with_one_worker_keeps_the_bits(tmp_path, procs, secure_reference):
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
    assert res["x_sha256"] == secure_reference["x_sha256"]
    ver = res["server"]["verification"]
    assert ver["unverified_jobs"] > 0 and ver["barred_workers"] == [] and ver["mismatches"] == 0
