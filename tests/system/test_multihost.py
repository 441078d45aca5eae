"""Several hosts on one machine: network namespaces joined by veth links (tests/system/netns_hosts.py).

The "hub" host runs the router (once zenohd with deploy/zenohd/zenohd.json5, skipped with
the reason when zenohd is not installed; once `gaitopt router --config` with the same file,
the fallback that always runs) and the coordinator; hosts a and
b each run `gaitopt worker --processes 2` connecting to the hub's address on their link. The
hs071 solve runs end to end while host b's link is cut (link down) and restored: the result
must have the same x_sha256 as a plain loopback run, and b's workers must rejoin and get work.
Progress is watched the way an administrator would: `gaitopt status --json` run on the hub.
Every link is the secured default, not plain TCP: a site made by `gaitopt site init` with the
hub's link addresses, TLS with mutual certificates and access control on the router (the
site's own zenohd.json5, which both routers read), the coordinator, the workers and status.

Skipped (with the kernel's words) only where network namespaces cannot be made.
"""
from __future__ import annotations

import json
import signal
import subprocess
import time

import pytest

from helpers_proc import GAITOPT, Procs, free_port, init_site, read_result, wait_exit, wait_for, write_hs071_config
from netns_hosts import Hosts, NetnsUnavailable
from zenohd_bin import find_zenohd

pytestmark = pytest.mark.slow

ROUTER_PORT = 7447  # the shipped config's port; each hub namespace has its own port space


@pytest.fixture
def hosts():
    h = Hosts(("a", "b"))
    try:
        h.create()
    except NetnsUnavailable as exc:
        pytest.skip(f"no network namespaces here, so no multi-host test: {exc}")
    yield h
    h.destroy()


def _loopback_reference(tmp_path, procs: Procs, cfg) -> str:
    """x_sha256 of the same config solved on loopback by 1 coordinator + 2 workers."""
    port = free_port()
    coord = procs.start("ref-coord", "coordinator", "--run-dir", str(tmp_path / "ref"),
                        "--config", str(cfg), "--listen", f"tcp/127.0.0.1:{port}")
    ws = [procs.start(f"ref-w{i}", "worker", "--connect", f"tcp/127.0.0.1:{port}") for i in range(2)]
    assert wait_exit(coord, procs=procs) == 0, procs.logs()
    for w in ws:
        w.send_signal(signal.SIGTERM)
    for w in ws:
        wait_exit(w, procs=procs)
    return read_result(tmp_path / "ref")["x_sha256"]


def _start_router(procs: Procs, hosts: Hosts, kind: str, site) -> str:
    """The router in the hub namespace, from the site's zenohd config (TLS on tls/[::]:7447,
    the router's access control; what `gaitopt site init` writes and
    deploy/zenohd/zenohd-secure.json5 ships); returns which one."""
    hub = tuple(hosts.exec_prefix(hosts.hub))
    config = site / "zenohd.json5"
    if kind == "zenohd":
        zenohd, why = find_zenohd()
        if zenohd is None:
            pytest.skip(f"{why} (the Python-router case of this test ran instead)")
        procs.start("router", "-c", str(config), prefix=hub, program=zenohd)
        return f"zenohd ({zenohd})"
    procs.start("router", "router", "--config", str(config), "--site", str(site), prefix=hub)
    return "gaitopt router --config --site (Python)"


def _hub_status(hosts: Hosts, site) -> dict | None:
    """`gaitopt status --json` run on the hub host, through the router (admin certificate)."""
    out = subprocess.run([*hosts.exec_prefix(hosts.hub), str(GAITOPT), "status", "--json",
                          "--site", str(site),
                          "--connect", f"tls/127.0.0.1:{ROUTER_PORT}", "--timeout", "3"],
                         capture_output=True, text=True, timeout=60)
    if out.returncode != 0:
        return None
    return json.loads(out.stdout)


def _workers_of(doc: dict, host: str) -> list[dict]:
    return [w for w in doc["workers"] if w["id"].startswith(f"host{host}-")]


@pytest.mark.parametrize("router_kind", ["zenohd", "python"])
def test_two_worker_hosts_and_a_cut_link(tmp_path, procs, hosts, router_kind):
    cfg = write_hs071_config(tmp_path / "run.toml", lease_timeout_s=30.0, batch_size=1)
    # the router's certificate must carry the addresses the workers dial
    site = init_site(tmp_path / "site", *(hosts.hub_addr(w) for w in ("a", "b")))
    s = ("--site", str(site))
    router = _start_router(procs, hosts, router_kind, site)
    reference = _loopback_reference(tmp_path, procs, cfg)
    hub = tuple(hosts.exec_prefix(hosts.hub))
    run_dir = tmp_path / "run"
    # the coordinator connects to the router on its own host; it also listens (loopback only,
    # not the router's port) as the default coordinator does
    coord = procs.start("coord", "coordinator", "--run-dir", str(run_dir), "--config", str(cfg),
                        "--connect", f"tls/127.0.0.1:{ROUTER_PORT}",
                        "--listen", f"tls/127.0.0.1:{ROUTER_PORT + 1}", "--eval-delay", "0.4", *s,
                        prefix=hub)
    for w in ("a", "b"):
        procs.start(f"workers-{w}", "worker", "--connect", f"tls/{hosts.hub_addr(w)}:{ROUTER_PORT}",
                    "--processes", "2", "--id", f"host{w}", *s, prefix=tuple(hosts.exec_prefix(hosts.hosts[w])))

    def status_when(cond, what, timeout=120.0):
        def check():
            doc = _hub_status(hosts, site)
            return doc if doc is not None and cond(doc) else None
        return wait_for(check, f"{what} (router: {router})", timeout=timeout, procs=procs, interval=0.5)

    both = status_when(lambda d: all(len(_workers_of(d, h)) == 2 and sum(w["jobs_done"] for w in _workers_of(d, h)) > 0
                                     for h in ("a", "b")), "jobs done by both worker hosts")
    assert both["state"] == "running", both

    t_cut = time.monotonic()
    hosts.link("b", up=False)
    cut = status_when(lambda d: all(not w["alive"] for w in _workers_of(d, "b")),
                      "host b's workers declared lost after its link went down", timeout=30.0)
    detect_s = time.monotonic() - t_cut
    assert cut["lost_workers"] >= 2, cut
    b_done_at_cut = sum(w["jobs_done"] for w in _workers_of(cut, "b"))
    # the run goes on with host a alone
    status_when(lambda d: d["evaluations"] >= cut["evaluations"] + 4 or d["state"] != "running",
                "progress on host a alone while b is cut off", timeout=60.0)
    assert coord.poll() is None, "the run ended before the link came back: make it longer\n" + procs.logs()

    t_up = time.monotonic()
    hosts.link("b", up=True)
    status_when(lambda d: all(w["alive"] for w in _workers_of(d, "b"))
                and sum(w["jobs_done"] for w in _workers_of(d, "b")) > b_done_at_cut,
                "host b's workers back and doing jobs after the link came up", timeout=60.0)
    rejoin_s = time.monotonic() - t_up

    assert wait_exit(coord, timeout=180, procs=procs) == 0, procs.logs()
    res = read_result(run_dir)
    assert res["success"] is True
    assert res["x_sha256"] == reference, (res["x_sha256"], reference)
    refused = res["server"]["refused"]
    # Honest workers never lack a key or a batch's token. The only refusals allowed: host b's
    # two worker processes, cut off while holding a lease, may each deliver its results once
    # after the link is back, when the run is two or more batches further and that lease's
    # token is forgotten (the coordinator keeps the tokens of this batch and the one before;
    # the jobs were redone by host a, so nothing is lost).
    assert not {"batch_without_lease", "bad_worker_key"} & set(refused), refused
    assert refused.get("result_without_lease", 0) <= 2, refused
    for line in procs.log_of(coord).splitlines():
        if "rejected message" in line:
            assert "/result/shared: " in line and "not the token of any lease" in line, line
    assert "access control on" in procs.log_of(coord)
    print(f"\n[multihost] router {router}; link down -> b lost in {detect_s:.1f} s; "
          f"link up -> b working again in {rejoin_s:.1f} s; x_sha256 {res['x_sha256'][:16]} = loopback")
