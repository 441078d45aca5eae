"""A process that exits with zenoh pump threads still blocked in recv() exits cleanly.

Before protocol.transport closed open sessions at exit, such a process died with SIGABRT
("FATAL: exception not rethrown": the daemon thread was ended by pthread_exit inside a pyo3
call), 3 times out of 3 here with a session left open; CI saw it once after a finished solve.
Real zenoh sessions on loopback, each in its own interpreter (the failure is at its exit).
"""
from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from tests.helpers_proc import REPO

PROGRAM = textwrap.dedent("""
    import queue, sys, time
    from protocol.transport import open_session
    s = open_session("peer", listen=("tcp/127.0.0.1:0",))
    inbox = queue.Queue()
    s.serve("gaitopt/test/exit", "run", inbox)
    s.watch_liveliness("gaitopt/test/live/*", "live", inbox)
    tok = s.token("gaitopt/test/live/me")
    deadline = time.monotonic() + 10
    while inbox.empty() and time.monotonic() < deadline:  # our own token's PUT: pumps are in recv
        time.sleep(0.01)
    assert not inbox.empty(), "the liveliness pump never delivered our own token"
    if sys.argv[1] == "close":
        s.close()
        print("alive after close:", s.threads_alive, flush=True)
    elif sys.argv[1] == "raise":
        raise SystemExit(3)  # an error path that never reaches close()
    # "open": fall off the end with the session open and both pumps blocked in recv()
""")


@pytest.mark.parametrize("how, code", [("open", 0), ("raise", 3), ("close", 0)])
def test_exit_with_pumps_blocked_in_zenoh(how, code):
    p = subprocess.run([sys.executable, "-c", PROGRAM, how], cwd=str(REPO), capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == code, (p.returncode, p.stderr[-2000:])
    assert "FATAL" not in p.stderr, p.stderr[-2000:]
    if how == "close":
        assert "alive after close: 0" in p.stdout, p.stdout
