"""`gaitopt solve`: an embedded coordinator plus N local worker processes, no router.

The workers are spawned BEFORE the coordinator opens its zenoh session (and with "spawn",
never fork), connect to the coordinator's loopback endpoint as clients and are stopped
(SIGTERM, then kill) whatever happens.
"""
from __future__ import annotations

import os
import socket
import sys
import time
from pathlib import Path

from coordinator.service import CoordinatorOptions, run_coordinator
from protocol.session import StopFlag


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def progress_line(row: dict) -> str:
    """One line per optimizer batch for the terminal."""
    return (f"iter {row.get('iteration', 0):4d}  batch {row.get('batch', 0):5d}  "
            f"{row.get('phase', ''):<11}  cost {_fmt(row.get('cost'), '.10g')}  "
            f"viol {_fmt(row.get('max_violation'), '.2e')}  step {_fmt(row.get('step'), '.2e')}  "
            f"evals {row.get('evaluations', 0)}  {row.get('evals_per_s', 0.0):.1f}/s  "
            f"workers {row.get('workers', 0)}")


def solve(config: Path | None, problem: str | None, workers: int, run_dir: Path,
          eval_delay_s: float | None = None, resume: bool = False, quiet: bool = False,
          listen: str | None = None, x0_from: str | None = None,
          max_iterations: int | None = None) -> int:
    """Run one optimization with ``workers`` local workers; the coordinator's exit code.
    ``listen``: the coordinator's endpoint (default: a free loopback port, so several solves
    can run side by side); the workers connect to it."""
    import threading

    from worker.pool import Supervisor
    from worker.service import WorkerConfig

    stop = StopFlag()
    endpoint = listen or f"tcp/127.0.0.1:{free_port()}"
    connect = endpoint.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")
    if not quiet:
        print(f"coordinator on {endpoint}; watch it with: gaitopt status --connect {connect}",
              flush=True)
    wcfg = WorkerConfig(connect=(connect,), worker_id=f"solve{os.getpid()}",
                        host=socket.gethostname())
    sup = Supervisor(wcfg, workers)
    done = threading.Event()

    def supervise() -> None:  # a worker killed or crashed is replaced (within a budget)
        while not done.wait(0.5):
            sup.check()

    watcher = threading.Thread(target=supervise, name="supervise-workers", daemon=True)
    watcher.start()
    t0 = time.monotonic()

    def show(row: dict) -> None:
        if not quiet:
            print(progress_line(row), flush=True)

    try:
        rc = run_coordinator(CoordinatorOptions(run_dir=run_dir, config=config, problem=problem,
                                                listen=(endpoint,), resume=resume,
                                                eval_delay_s=eval_delay_s, x0_from=x0_from,
                                                max_iterations=max_iterations),
                             stop=stop, on_iteration=show)
    finally:
        done.set()
        watcher.join(timeout=5)
        sup.stop()
    if rc == 0 and not quiet:
        print(f"result: {run_dir / 'result.json'}  ({time.monotonic() - t0:.1f} s, "
              f"{workers} workers)", flush=True)
    if rc == 0:
        # The coordinator never simulates; solve (a local front for both services) records
        # the result's trajectory for Foxglove, `gaitopt report` and `gaitopt export`.
        from model.io.record_run import git_commit, record_run
        out = record_run(run_dir, git_commit())
        if out is not None and not quiet:
            print(f"trajectory: {out}  (gaitopt report {run_dir}; gaitopt export {run_dir} "
                  f"--format opensim OUT)", flush=True)
    elif rc != 0:
        print(f"gaitopt solve: coordinator exited with {rc}", file=sys.stderr)
    return rc
