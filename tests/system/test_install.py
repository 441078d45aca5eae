"""deploy/install.sh for real (as root), into temporary directories with a throw-away user:
install (user, dirs, code copy, venv from PyPI, units), run the installed coordinator and
worker units' command lines as that user, stop the coordinator (SIGTERM, as `systemctl stop`),
run install.sh again (the upgrade: code replaced, venv upgraded, units rewritten, run and
config kept), start the coordinator again: it resumes and ends with the x_sha256 of an
uninterrupted run. Then `install.sh --uninstall --purge` removes all of it.

It needs root (it adds a system user) and pip's access to PyPI (it builds a venv).
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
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

pytestmark = pytest.mark.slow
INSTALL = REPO / "deploy" / "install.sh"


@pytest.fixture
def installed(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("deploy/install.sh adds a system user and must run as root")
    for tool in ("runuser", "setpriv", "useradd"):  # util-linux, passwd: in every Debian
        if shutil.which(tool) is None:
            pytest.skip(f"no {tool} on this machine (Debian packages util-linux, passwd)")
    user = f"gtotest{os.getpid() % 100000}"
    # not under pytest's 0700 tmp dirs: the service user must reach its own directories
    root = Path(tempfile.mkdtemp(prefix="gaitopt-install-test-"))
    os.chmod(root, 0o755)
    args = ["--prefix", str(root / "opt"), "--state-dir", str(root / "state"),
            "--cache-dir", str(root / "cache"), "--etc-dir", str(root / "etc"),
            "--unit-dir", str(root / "units"), "--user", user]

    def run(*extra: str) -> subprocess.CompletedProcess:
        out = subprocess.run([str(INSTALL), *extra, *args], capture_output=True, text=True, timeout=900)
        assert out.returncode == 0, out.stdout + out.stderr
        return out

    try:
        yield run, root, user
    finally:
        subprocess.run([str(INSTALL), "--uninstall", "--purge", *args], capture_output=True, timeout=120)
        subprocess.run(["userdel", user], capture_output=True)
        shutil.rmtree(root, ignore_errors=True)


def test_install_run_upgrade_resume_uninstall(tmp_path, procs, installed):
    run, root, user = installed
    # the admin copied the site's files to ETC/site first (README "Site administration")
    (root / "etc").mkdir()
    site = init_site(root / "etc" / "site")
    out = run("--coordinator", "--worker", "127.0.0.1")
    assert "1. users" in out.stderr and "5. systemd units" in out.stderr
    assert f"site {site}: owned by {user}" in out.stderr
    assert all(p.owner() == user for p in site.iterdir())  # the service user reads its key
    gaitopt = root / "opt" / ".venv" / "bin" / "gaitopt"
    assert gaitopt.exists() and (root / "opt" / "src" / "pyproject.toml").exists()
    assert not (root / "opt" / "src" / ".venv").exists()  # the checkout's venv is not copied
    assert (root / "etc" / "run.toml").exists()  # from deploy/quick.toml
    cfg = write_hs071_config(root / "etc" / "run.toml", batch_size=1)  # the admin edits it
    port = free_port()
    (root / "etc" / "coordinator.env").write_text(
        f"GAITOPT_COORDINATOR_ARGS=--listen tls/127.0.0.1:{port} --eval-delay 0.1\n")
    (root / "etc" / "worker.env").write_text(f"GAITOPT_PORT={port}\nGAITOPT_PROCESSES=2\n")

    units = root / "units"
    coord_argv, coord_env = exec_start(unit_service(units / "gaitopt-coordinator.service"))
    worker_argv, worker_env = exec_start(unit_service(units / "gaitopt-worker@.service"), "127.0.0.1")
    assert coord_argv[0] == str(gaitopt) and worker_argv[0] == str(gaitopt)
    assert f"User={user}" in (units / "gaitopt-coordinator.service").read_text()
    as_user = ("setpriv", f"--reuid={user}", f"--regid={user}", "--init-groups")  # execs: same pid, signals reach it

    # the reference: the same config, uninterrupted, by the checkout's own gaitopt
    ref = procs.start("ref", "solve", "--config", str(cfg), "--workers", "2",
                      "--run-dir", str(tmp_path / "ref"), "--quiet")
    assert wait_exit(ref, procs=procs) == 0, procs.logs()

    # as systemd does, in the unit's WorkingDirectory: the service user cannot enter the
    # checkout when it lies under a 0700 directory (a fresh clone in a mkdtemp dir: the
    # workers' spawned processes chdir to their parent's cwd and died of EACCES)
    workdir = unit_service(units / "gaitopt-coordinator.service")["WorkingDirectory"][0]

    def start(name, argv, env):
        return procs.start(name, *argv[1:], program=argv[0], prefix=as_user, extra_env=env, cwd=workdir)

    coord = start("coord-1", coord_argv, coord_env)
    workers = start("workers", worker_argv, worker_env)
    client = StatusClient(f"tls/127.0.0.1:{port}", site)  # status: the admin certificate
    try:
        wait_for(lambda: (lambda d: d is not None and d["iteration"] >= 2)(client.status()),
                 "iteration 2 of the installed service", procs=procs)
    finally:
        client.close()
    coord.send_signal(signal.SIGTERM)  # systemctl stop gaitopt-coordinator 'gaitopt-worker@*'
    workers.send_signal(signal.SIGTERM)
    wait_exit(coord, timeout=30, procs=procs)
    assert wait_exit(workers, procs=procs) == 0, procs.logs()
    run_dir = root / "state" / "run"
    assert not (run_dir / "result.json").exists() and list((run_dir / "checkpoints").glob("ckpt-*"))
    assert os.stat(run_dir).st_uid != 0  # written by the service user

    out = run("--coordinator", "--worker", "127.0.0.1")  # the upgrade
    assert "wrote" not in out.stderr  # an existing run.toml is kept
    assert "problem = \"hs071\"" in (root / "etc" / "run.toml").read_text()

    again = start("coord-2", coord_argv, coord_env)  # systemctl start: resumes
    workers = start("workers-2", worker_argv, worker_env)
    assert wait_exit(again, procs=procs) == 0, procs.logs()
    assert "resuming from" in procs.log_of(again) and "access control on" in procs.log_of(again)
    assert read_result(run_dir)["x_sha256"] == read_result(tmp_path / "ref")["x_sha256"]
    workers.send_signal(signal.SIGTERM)
    assert wait_exit(workers, procs=procs) == 0, procs.logs()

    out = subprocess.run([str(INSTALL), "--uninstall", "--purge", "--prefix", str(root / "opt"),
                          "--state-dir", str(root / "state"), "--cache-dir", str(root / "cache"),
                          "--etc-dir", str(root / "etc"), "--unit-dir", str(units), "--user", user],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert not (root / "opt").exists() and not run_dir.exists() and not list(units.glob("*.service"))
    assert subprocess.run(["getent", "passwd", user], capture_output=True).returncode != 0
