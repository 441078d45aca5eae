"""The shipped router config (deploy/zenohd/zenohd.json5) and the routers that read it.

- zenoh's own 1.x config schema accepts every key of the file (checked by the Python
  binding, which validates the same struct zenohd does); a misspelt key is refused with a
  clear error by `gaitopt router --config` (and, when it is installed, by zenohd);
- a solve through zenohd (when installed; the skip says how to build it) and through the
  Python router, both with the shipped file, ends with the same x_sha256 as without a router.
"""
from __future__ import annotations

import signal
import subprocess

import pytest

from helpers_proc import GAITOPT, Procs, free_port, read_result, wait_exit, write_hs071_config
from zenohd_bin import ZENOHD_CONFIG, find_zenohd

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    """A plain `gaitopt solve` of hs071: its config and x_sha256, for the routed runs."""
    tmp = tmp_path_factory.mktemp("ref")
    cfg = write_hs071_config(tmp / "run.toml", batch_size=1)
    out = subprocess.run([str(GAITOPT), "solve", "--config", str(cfg), "--workers", "2",
                          "--run-dir", str(tmp / "run"), "--quiet"], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    return cfg, read_result(tmp / "run")["x_sha256"]


SECURE_CONFIG = ZENOHD_CONFIG.parent / "zenohd-secure.json5"


@pytest.mark.parametrize("path", [ZENOHD_CONFIG, SECURE_CONFIG], ids=lambda p: p.name)
def test_shipped_configs_pass_zenoh_schema(path):
    """Both shipped router configs: the plain one (a trusted network, --insecure clients) and
    the secure one (TLS + router access control for the site in /etc/gaitopt/site, what
    deploy/install.sh --router installs) agree on the link settings."""
    import json

    from protocol.transport import router_config_from_file
    conf = router_config_from_file(str(path))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 2000  # = DEFAULT_LEASE_MS
    assert json.loads(conf.get_json("transport/link/tx/keep_alive")) == 4
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert "rest" not in (json.loads(conf.get_json("plugins")) or {})
    if path == SECURE_CONFIG:
        assert json.loads(conf.get_json("access_control/enabled")) is True
        assert all(e.startswith("tls/") for e in json.loads(conf.get_json("listen/endpoints")))


def test_router_refuses_plain_tcp_on_a_network_address_without_insecure(tmp_path):
    """The shipped plain config listens on tcp/[::]:7447: the Python router refuses it
    unless --insecure says so (or --listen gives loopback / a site's tls/)."""
    out = subprocess.run([str(GAITOPT), "router", "--config", str(ZENOHD_CONFIG)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--insecure" in out.stderr, out


def test_misspelt_key_is_refused(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text(ZENOHD_CONFIG.read_text().replace("keep_alive:", "keepalive:"))
    out = subprocess.run([str(GAITOPT), "router", "--config", str(bad), "--listen",
                          f"tcp/127.0.0.1:{free_port()}"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out
    assert "keepalive" in out.stderr and "keep_alive" in out.stderr, out.stderr  # names both
    peer = tmp_path / "peer.json5"
    peer.write_text(ZENOHD_CONFIG.read_text().replace('mode: "router"', 'mode: "peer"'))
    out = subprocess.run([str(GAITOPT), "router", "--config", str(peer)], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and "router" in out.stderr, out.stderr
    zenohd, _ = find_zenohd()
    if zenohd:  # zenohd refuses it too (it panics with a non-zero exit)
        out = subprocess.run([zenohd, "-c", str(bad), "-l", f"tcp/127.0.0.1:{free_port()}"],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode != 0 and "keepalive" in out.stdout + out.stderr


def _solve_through(procs: Procs, tmp_path, cfg, router_argv: list[str], program: str | None) -> dict:
    rport = int(router_argv[-1].rsplit(":", 1)[1])
    router = procs.start("router", *router_argv, program=program)
    coord = procs.start("coord", "coordinator", "--run-dir", str(tmp_path / "run"), "--config", str(cfg),
                        "--connect", f"tcp/127.0.0.1:{rport}", "--listen", f"tcp/127.0.0.1:{free_port()}")
    workers = [procs.start(f"w{i}", "worker", "--connect", f"tcp/127.0.0.1:{rport}", "--id", f"w{i}")
               for i in range(2)]
    assert wait_exit(coord, procs=procs) == 0, procs.logs()
    for p in workers:
        p.send_signal(signal.SIGTERM)
    # zenohd stops on SIGINT (upstream's unit: KillSignal=SIGINT), gaitopt router on SIGTERM
    router.send_signal(signal.SIGINT if program else signal.SIGTERM)
    for p in workers:
        assert wait_exit(p, procs=procs) == 0, procs.logs()
    # zenohd dies of the SIGINT (no handler; systemd counts its KillSignal as a clean stop)
    assert wait_exit(router, procs=procs) in ((0, -signal.SIGINT) if program else (0,)), procs.logs()
    return read_result(tmp_path / "run")


def test_solve_through_zenohd(tmp_path, procs, solved):
    zenohd, why = find_zenohd()
    if zenohd is None:
        pytest.skip(why + " (the Python-router test below covers the fallback)")
    cfg, ref = solved
    res = _solve_through(procs, tmp_path, cfg,
                         ["-c", str(ZENOHD_CONFIG), "-l", f"tcp/127.0.0.1:{free_port()}"], zenohd)
    assert res["x_sha256"] == ref
    assert "Zenoh can be reached at: tcp/127.0.0.1" in procs.logs()  # zenohd's own log line


def test_solve_through_python_router_with_the_same_config(tmp_path, procs, solved):
    cfg, ref = solved
    res = _solve_through(procs, tmp_path, cfg, ["router", "--config", str(ZENOHD_CONFIG),
                                                 "--listen", f"tcp/127.0.0.1:{free_port()}"], None)
    assert res["x_sha256"] == ref
