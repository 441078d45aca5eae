"""Process helpers for the system tests: start real `gaitopt` processes, wait on conditions
(never fixed sleeps), query status over Zenoh, and kill everything in teardown."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
GAITOPT = REPO / ".venv" / "bin" / "gaitopt"
DEADLINE_S = 120.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _default_signals() -> None:
    """In the child: SIGINT and SIGQUIT back to their default action. Why: a test run started
    in the background by a non-interactive shell (`cmd &`) has them ignored, and an ignored
    disposition is inherited through exec: zenohd, which has no handler and is stopped with
    SIGINT, then never stopped (test_zenohd failed so in two fresh-clone runs of .ci/run)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGQUIT, signal.SIG_DFL)


class Procs:
    """Started processes, each with its output in a log file; ``kill_all`` in teardown."""

    def __init__(self, log_dir: Path):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: list[tuple[str, subprocess.Popen, Path]] = []

    def start(self, name: str, *args: str, prefix: tuple[str, ...] = (),
              program: str | None = None, extra_env: dict | None = None,
              cwd: str | os.PathLike | None = None) -> subprocess.Popen:
        """Start ``program`` (default: .venv/bin/gaitopt) with ``args``; ``prefix`` goes before
        it (e.g. ``ip netns exec NS``, which execs the program: same pid); ``cwd`` defaults to
        the checkout (a service user may not be able to enter it: pass its own directory)."""
        log = self.log_dir / f"{name}.log"
        fh = open(log, "ab")
        env = dict(os.environ, PYTHONUNBUFFERED="1", **(extra_env or {}))
        p = subprocess.Popen([*prefix, program or str(GAITOPT), *args], stdout=fh, stderr=subprocess.STDOUT,
                             cwd=str(cwd or REPO), env=env, start_new_session=True,
                             preexec_fn=_default_signals)
        fh.close()
        self.procs.append((name, p, log))
        return p

    def log_of(self, p: subprocess.Popen) -> str:
        for _, q, log in self.procs:
            if q is p:
                return log.read_text(errors="replace")
        return ""

    def logs(self) -> str:
        return "\n".join(f"----- {n} (rc={p.poll()})\n{log.read_text(errors='replace')[-3000:]}"
                         for n, p, log in self.procs)

    def kill_all(self) -> None:
        """SIGKILL every started process and its process group (each was started as a
        session leader, so spawned children such as `solve`'s or `--processes`' workers
        go too)."""
        for _, p, _ in self.procs:
            for sig in (signal.SIGCONT, signal.SIGKILL):
                try:
                    os.killpg(p.pid, sig)
                except (ProcessLookupError, PermissionError):
                    pass
        for _, p, _ in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass


def wait_for(cond, what: str, timeout: float = DEADLINE_S, procs: Procs | None = None,
             interval: float = 0.1):
    """Poll ``cond()`` until it returns a truthy value (returned); AssertionError naming
    ``what`` (with the process logs) after ``timeout`` s."""
    end = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}\n"
                                 + (procs.logs() if procs else ""))
        time.sleep(interval)


def wait_exit(p: subprocess.Popen, timeout: float = DEADLINE_S, procs: Procs | None = None) -> int:
    try:
        return p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        if any(str(a).endswith("/gaitopt") for a in p.args):
            # gaitopt's services print every thread's stack on SIGUSR1 (the process group:
            # `solve`'s and `--processes`' children too; each was started as a session leader)
            try:
                os.killpg(p.pid, signal.SIGUSR1)
            except (ProcessLookupError, PermissionError):
                pass
            time.sleep(2.0)
        raise AssertionError(f"process {p.args} did not exit in {timeout} s\n"
                             + (procs.logs() if procs else "")) from None


class StatusClient:
    """A zenoh client session of the test process, to query a coordinator's status."""

    def __init__(self, endpoint: str, site_dir: Path | None = None):
        """``site_dir``: a site (gaitopt site init) whose admin certificate the session shows
        (TLS endpoints); None: plain TCP."""
        from protocol.transport import open_session
        self.endpoint = endpoint
        self.session = None
        self._open = open_session
        self.settings = None
        if site_dir is not None:
            from protocol import site as site_mod
            self.settings = site_mod.session_settings(site_mod.load_site(site_dir), "admin")

    def _ensure(self) -> bool:
        if self.session is None:
            try:
                self.session = self._open("client", connect=(self.endpoint,), settings=self.settings)
            except Exception:
                return False
        return True

    def status(self, timeout: float = 3.0) -> dict | None:
        from protocol import keys
        if not self._ensure():
            return None
        rep = self.session.request(keys.STATUS_ANY, b"", timeout)
        return json.loads(rep.data) if rep.data is not None else None

    def request(self, key: str, payload: bytes, timeout: float = 3.0):
        if not self._ensure():
            return None
        return self.session.request(key, payload, timeout)

    def close(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None


def init_site(path: Path, *hosts: str) -> Path:
    """`gaitopt site init PATH --host H...` (a private CA and every role's certificate)."""
    args = [str(GAITOPT), "site", "init", str(path)]
    for h in hosts:
        args += ["--host", h]
    out = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return path


def read_result(run_dir: Path) -> dict:
    return json.loads((Path(run_dir) / "result.json").read_text())


def write_hs071_config(path: Path, lease_timeout_s: float = 30.0, batch_size: int = 1,
                       extra: str = "") -> Path:
    """A run config for hs071 (the [server] keys per coordinator/runconfig.py)."""
    path.write_text(
        'problem = "hs071"\n'
        f"{extra}"
        "\n[server]\n"
        f"lease_timeout_s = {lease_timeout_s}\n"
        f"batch_size = {batch_size}\n")
    return path
