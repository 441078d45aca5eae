"""A service that does not stop after SIGTERM says where it hangs and exits; SIGUSR1 shows its
stacks without stopping it.

CI once saw a worker still running 120 s after SIGTERM with nothing in its log (its main loop
never reached its stop check). Now protocol.session.StopFlag arms faulthandler's watchdog on
the first signal: after grace_s it prints every thread's stack and exits 1. Each case runs in
its own interpreter (signals and faulthandler are per process); the SIGUSR1 case is a real
`gaitopt worker`.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

from tests.helpers_proc import GAITOPT, REPO, free_port

PROGRAM = textwrap.dedent("""
    import sys, time
    from protocol.session import StopFlag
    stop = StopFlag(grace_s=float(sys.argv[1]))
    print("ready", flush=True)

    def stuck_in_a_call_that_ignores_the_flag():
        t = time.monotonic()
        while time.monotonic() - t < 60:
            time.sleep(0.05)

    if sys.argv[2] == "hang":
        stop.wait(60)
        stuck_in_a_call_that_ignores_the_flag()
    elif sys.argv[2] == "spin":  # the signal lands while wait() holds the Event's own lock
        t = time.monotonic()
        while not stop.wait(0) and time.monotonic() - t < 60:
            pass
        print("stopped by", stop.signal_name, flush=True)
    else:
        stop.wait(60)
        print("stopped by", stop.signal_name, flush=True)
""")


def _start(*args: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", PROGRAM, *args], cwd=str(REPO),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    return p


def _finish(p: subprocess.Popen, timeout: float = 30) -> tuple[str, str]:
    try:
        return p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()


def test_a_process_that_hangs_after_sigterm_prints_its_stacks_and_exits_1():
    p = _start("1.0", "hang")
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    out, err = _finish(p)
    took = time.monotonic() - t0
    assert p.returncode == 1, (p.returncode, err[-2000:])
    assert took < 20, took  # 1 s of grace, not the 60 s the loop would take
    assert "stuck_in_a_call_that_ignores_the_flag" in err, err[-2000:]  # where it hung


def test_a_process_that_stops_in_time_exits_0_without_a_dump():
    p = _start("30.0", "stop")
    p.send_signal(signal.SIGTERM)
    out, err = _finish(p)
    assert p.returncode == 0, (p.returncode, err[-2000:])
    assert "stopped by SIGTERM" in out
    assert "Thread" not in err and "Timeout" not in err, err[-2000:]


def test_sigterm_during_wait_never_deadlocks_the_handler():
    """A handler that set the Event itself deadlocked when the signal came while wait() held
    the Event's lock: 8 of 20 processes spinning on wait(0) hung (the review's measurement).
    Each of these must stop by its flag, well before its watchdog (30 s)."""
    procs = [_start("30.0", "spin") for _ in range(12)]
    for p in procs:
        time.sleep(0.05)  # let it spin
        p.send_signal(signal.SIGTERM)
    for p in procs:
        out, err = _finish(p)
        assert p.returncode == 0 and "stopped by SIGTERM" in out, (p.returncode, out, err[-2000:])


def test_sigusr1_prints_a_workers_stacks_and_it_carries_on(tmp_path):
    log = tmp_path / "w.log"
    with open(log, "wb") as fh:  # no coordinator: the worker retries its connection meanwhile
        p = subprocess.Popen([str(GAITOPT), "worker", "--connect", f"tcp/127.0.0.1:{free_port()}",
                              "--id", "w0"], stdout=fh, stderr=subprocess.STDOUT, cwd=str(REPO),
                             env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        deadline = time.monotonic() + 60  # its second failed connection is logged, after
        while "cannot connect" not in log.read_text(errors="replace") and time.monotonic() < deadline:
            time.sleep(0.1)  # the signal handlers were installed (run_worker: StopFlag first)
        os.kill(p.pid, signal.SIGUSR1)
        deadline = time.monotonic() + 20
        while "most recent call first" not in log.read_text(errors="replace") and time.monotonic() < deadline:
            time.sleep(0.1)
        text = log.read_text(errors="replace")
        assert "most recent call first" in text and "worker/service.py" in text, text[-3000:]
        assert p.poll() is None, text[-3000:]  # still running
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=60) == 0, log.read_text(errors="replace")[-3000:]
    finally:
        if p.poll() is None:
            p.kill()
