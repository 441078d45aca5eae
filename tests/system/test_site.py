"""The site's files and rules, without a run: `gaitopt site init` (key modes, certificates,
refusing to overwrite), the endpoint policy, the access-control tables, the shipped secure
zenohd config, and the status's bound on tracked workers. (Split from test_security.py.)"""
from __future__ import annotations

import json
import os
import stat
import subprocess

import pytest

from helpers_proc import GAITOPT
from protocol import site as site_mod
from secure_peers import load_new_site

pytestmark = pytest.mark.slow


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
    bad = load_new_site(tmp_path / "loose")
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

def test_shipped_secure_zenohd_config_is_the_generated_one():
    """deploy/zenohd/zenohd-secure.json5 must not drift from what `site init` writes."""
    from pathlib import Path

    from protocol.site_cli import zenohd_text
    shipped = Path(__file__).resolve().parents[2] / "deploy" / "zenohd" / "zenohd-secure.json5"
    assert shipped.read_text() == zenohd_text(Path("/etc/gaitopt/site"))

def test_add_worker_and_revoke(tmp_path):
    """`gaitopt site add-worker DIR NAME`: its own certificate (CN gaitopt-worker-NAME.1) in
    DIR/workers/NAME/ (mode 700, files 600, a site of its own), recorded in workers.toml and
    admitted by the coordinator's and the router's access control (zenohd.json5 too);
    `site revoke` takes it out again; --rotate issues NAME.2 and revokes NAME.1."""
    from protocol import credentials as cr
    site = load_new_site(tmp_path / "site")
    d = str(site.dir)

    def run(*args):
        return subprocess.run([str(GAITOPT), "site", *args], capture_output=True, text=True, timeout=120)

    assert run("add-worker", d, "node1").returncode == 0
    w = site.dir / "workers" / "node1"
    assert stat.S_IMODE(os.stat(w).st_mode) == 0o700
    assert stat.S_IMODE(os.stat(site.dir / "workers").st_mode) == 0o700
    assert sorted(p.name for p in w.iterdir()) == ["ca.pem", "site.toml", "worker.key", "worker.pem"]
    assert all(stat.S_IMODE(os.stat(p).st_mode) == 0o600 for p in w.iterdir())
    subj = subprocess.run(["openssl", "x509", "-in", str(w / "worker.pem"), "-noout", "-subject"],
                          capture_output=True, text=True, check=True).stdout
    assert "gaitopt-worker-node1.1" in subj
    ok = subprocess.run(["openssl", "verify", "-CAfile", str(site.dir / "ca.pem"), str(w / "worker.pem")],
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    site_mod.session_settings(site_mod.load_site(w), "worker")  # a usable worker site

    def admitted(role="coordinator"):
        s = site_mod.load_site(site.dir)
        acl = site_mod.session_settings(s, role)["access_control"]
        return [cn for x in acl["subjects"] if x["id"].startswith("worker-") for cn in x["cert_common_names"]]

    def zenohd_admitted():
        zd = (site.dir / "zenohd.json5").read_text()
        acl = json.loads(zd[zd.index("{"):])["access_control"]
        return [cn for x in acl["subjects"] if x["id"].startswith("worker-") for cn in x["cert_common_names"]]

    assert admitted() == admitted("router") == zenohd_admitted() == ["gaitopt-worker", "gaitopt-worker-node1.1"]
    again = run("add-worker", d, "node1")
    assert again.returncode == 2 and "--rotate" in again.stderr
    assert run("add-worker", d, "node1", "--rotate").returncode == 0
    assert admitted() == zenohd_admitted() == ["gaitopt-worker", "gaitopt-worker-node1.2"]
    for bad in ("Node1", "shared", "a/b"):
        out = run("add-worker", d, bad)
        assert out.returncode == 2 and "not a worker name" in out.stderr, out.stderr
    assert run("add-worker", d, "node2").returncode == 0
    out = run("revoke", d, "node1", "--reason", "lost")
    assert out.returncode == 0 and "revoked node1 (gaitopt-worker-node1.2" in out.stdout
    assert run("revoke", d, "shared").returncode == 0
    assert admitted() == admitted("router") == zenohd_admitted() == ["gaitopt-worker-node2.1"]
    out = run("revoke", d, "node1")
    assert out.returncode == 2 and "was revoked at" in out.stderr
    out = run("revoke", d, "nobody")
    assert out.returncode == 2 and "no valid credential named 'nobody'" in out.stderr
    assert run("revoke", d, "node2").returncode == 0
    acl = site_mod.session_settings(site_mod.load_site(site.dir), "coordinator")["access_control"]
    assert "worker" not in {x["id"] for x in acl["subjects"]}  # nobody left: no worker subject at all
    reg = site_mod.load_site(site.dir).registry
    assert [(c.common_name, c.reason) for c in reg.credentials if c.revoked] == [
        ("gaitopt-worker", ""), ("gaitopt-worker-node1.1", "rotated"), ("gaitopt-worker-node1.2", "lost"),
        ("gaitopt-worker-node2.1", "")]
    assert stat.S_IMODE(os.stat(site.dir / cr.REGISTRY_FILE).st_mode) == 0o600
    listing = run("check", d).stdout
    assert "REVOKED" in listing and "admitted by the access control: none" in listing
    # a corrupt workers.toml stops everything that loads the site, naming the file
    (site.dir / cr.REGISTRY_FILE).write_text("format = 1\n[[worker]]\nname = \"x\"\n")
    out = subprocess.run([str(GAITOPT), "coordinator", "--problem", "hs071", "--run-dir", str(tmp_path / "r"),
                          "--site", d, "--listen", "tls/127.0.0.1:1"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "workers.toml: worker[0] (x): the key common_name is missing" in out.stderr
    # without the CA key (kept offline) nothing can be issued
    (site.dir / "ca.key").rename(tmp_path / "ca.key")
    (site.dir / cr.REGISTRY_FILE).unlink()
    out = run("add-worker", d, "node3")
    assert out.returncode == 2 and "ca.key is not there" in out.stderr
