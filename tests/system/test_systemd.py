"""The systemd units: rendered by deploy/install.sh --units-only (with this checkout's venv and
temporary state/config directories), checked by `systemd-analyze verify` (which also checks
that every ExecStart binary exists; no warning is accepted), and then their ExecStart lines
run as real processes the way systemd would expand them (Environment=, EnvironmentFile=, %i,
%l, $VAR and ${VAR}): a coordinator started, stopped with SIGTERM (systemctl stop), started
again (an upgrade's restart) resumes and ends with the reference x_sha256.

No systemd runs as PID 1 in these machines' containers, so units are not started by systemd
itself here: that is the one thing not exercised.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
from pathlib import Path

import pytest

from helpers_proc import (
    REPO,
    StatusClient,
    free_port,
    init_site,
    read_result,
    wait_exit,
    wait_for,
    write_hs071_config,
)
from unit_exec import exec_start, unit_service
from zenohd_bin import find_zenohd

ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(
    ANALYZE is None, reason="systemd-analyze not installed (Debian package `systemd`; "
                            "deploy/test.sh installs it when run as root)")


def _render(tmp_path: Path, zenohd: str | None = None) -> tuple[Path, Path, Path]:
    units, etc, state = tmp_path / "units", tmp_path / "etc", tmp_path / "state"
    for d in (etc, state, tmp_path / "cache"):
        d.mkdir(parents=True, exist_ok=True)
    args = [str(REPO / "deploy" / "install.sh"), "--units-only", str(units), "--prefix", str(REPO),
            "--state-dir", str(state), "--etc-dir", str(etc), "--cache-dir", str(tmp_path / "cache")]
    if zenohd:
        args += ["--zenohd-bin", zenohd]
    out = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return units, etc, state


def _verify(*paths: Path) -> subprocess.CompletedProcess:
    return subprocess.run([ANALYZE, "verify", *map(str, paths)], capture_output=True, text=True,
                          timeout=120, env=dict(os.environ, SYSTEMD_LOG_LEVEL="notice"))


@needs_analyze
def test_gaitopt_units_verify_cleanly(tmp_path):
    units, _, _ = _render(tmp_path)
    inst = units / "gaitopt-worker@127.0.0.1.service"  # an instance of the template
    inst.symlink_to("gaitopt-worker@.service")
    out = _verify(units / "gaitopt-coordinator.service", inst)
    assert out.returncode == 0 and out.stdout + out.stderr == "", out.stdout + out.stderr


@needs_analyze
def test_zenohd_unit_verifies_cleanly(tmp_path):
    zenohd, why = find_zenohd()
    if zenohd is None:  # verify checks that ExecStart's binary exists
        pytest.skip(why)
    units, _, _ = _render(tmp_path, zenohd)
    out = _verify(units / "zenohd.service")
    assert out.returncode == 0 and out.stdout + out.stderr == "", out.stdout + out.stderr


@needs_analyze
def test_verify_catches_a_broken_unit(tmp_path):
    """The check above can fail: a misspelt key and a missing binary are both reported."""
    units, _, _ = _render(tmp_path)
    text = (units / "gaitopt-coordinator.service").read_text()
    bad = tmp_path / "bad" / "gaitopt-coordinator.service"
    bad.parent.mkdir()
    bad.write_text(text.replace("KillSignal=", "KillSignl=").replace(
        str(REPO / ".venv" / "bin" / "gaitopt"), str(tmp_path / "no-such-gaitopt")))
    out = _verify(bad)
    said = out.stdout + out.stderr
    assert "KillSignl" in said and "no-such-gaitopt" in said, said


def test_units_default_to_the_site_and_tls():
    """As shipped, the units speak TLS with the site in /etc/gaitopt/site; plain TCP is only
    an opt-in of the env files (--insecure), never the default."""
    units = REPO / "deploy" / "systemd"
    coord = unit_service(units / "gaitopt-coordinator.service")
    worker = unit_service(units / "gaitopt-worker@.service")
    for svc in (coord, worker):
        assert "GAITOPT_SITE=/etc/gaitopt/site" in svc["Environment"]
        assert "--insecure" not in " ".join(svc["Environment"] + svc["ExecStart"])
    assert '"GAITOPT_COORDINATOR_ARGS=--listen tls/0.0.0.0:7447"' in coord["Environment"]
    argv, _ = exec_start(worker, "coord.example.org")
    assert "tls/coord.example.org:7447" in argv, argv


def test_units_command_lines_start_stop_and_resume(tmp_path, procs):
    port = free_port()
    units, etc, state = _render(tmp_path)
    site = init_site(etc / "site")  # where the rendered units look for it (GAITOPT_SITE)
    write_hs071_config(etc / "run.toml", batch_size=1)
    # the admin's overrides, as the unit comments say (loopback and a free port for the test)
    (etc / "coordinator.env").write_text(
        f"# test\nGAITOPT_COORDINATOR_ARGS=--listen tls/127.0.0.1:{port} --eval-delay 0.1\n")
    (etc / "worker.env").write_text(f"GAITOPT_PORT={port}\nGAITOPT_PROCESSES=0\n")

    coord_argv, coord_env = exec_start(unit_service(units / "gaitopt-coordinator.service"))
    worker_argv, worker_env = exec_start(unit_service(units / "gaitopt-worker@.service"), "127.0.0.1")
    assert coord_argv[0] == str(REPO / ".venv" / "bin" / "gaitopt")
    assert f"tls/127.0.0.1:{port}" in worker_argv and "--processes" in worker_argv
    assert coord_env["GAITOPT_SITE"] == worker_env["GAITOPT_SITE"] == str(site)

    def start(name, argv, env):  # the unit's environment, as systemd passes it
        return procs.start(name, *argv[1:], program=argv[0], extra_env=env)

    # first start: a new run (the reference for this config: 2 workers, no interruption)
    ref_state = tmp_path / "ref"
    ref = procs.start("ref", "solve", "--config", str(etc / "run.toml"), "--workers", "2",
                      "--run-dir", str(ref_state), "--quiet")
    assert wait_exit(ref, procs=procs) == 0, procs.logs()

    coord = start("coord-1", coord_argv, coord_env)
    workers = start("workers", worker_argv, worker_env)
    client = StatusClient(f"tls/127.0.0.1:{port}", site)  # status needs the admin certificate
    try:
        wait_for(lambda: (lambda d: d is not None and d["iteration"] >= 2)(client.status()),
                 "iteration 2 of the unit-started run", procs=procs)
    finally:
        client.close()
    coord.send_signal(signal.SIGTERM)  # systemctl stop
    assert wait_exit(coord, timeout=30, procs=procs) in (0, 1)
    assert not (state / "run" / "result.json").exists()
    assert "starting a new run" in procs.log_of(coord)

    # (an upgrade would run deploy/install.sh here) systemctl start: the same ExecStart resumes
    again = start("coord-2", coord_argv, coord_env)
    assert wait_exit(again, procs=procs) == 0, procs.logs()
    log = procs.log_of(again)
    assert "resuming the run in" in log and "resuming from" in log, log
    assert read_result(state / "run")["x_sha256"] == read_result(ref_state)["x_sha256"]
    assert "access control on" in log  # the unit's run was the secured one
    assert workers.poll() is None  # the workers carried on across the coordinator's restart
    workers.send_signal(signal.SIGTERM)
    assert wait_exit(workers, procs=procs) == 0
