"""Local worker processes: spawn them (never fork: a child forked after a zenoh session
exists hangs), keep them alive (a child that died is replaced within a budget), stop them
(SIGTERM, then kill), and run a pool of them as one command (`gaitopt worker --processes N`).
Each child runs ``worker.service.run_worker`` with its own session; the parent opens none."""
from __future__ import annotations

import os
import sys
import time

from protocol.session import StopFlag

from .service import STOP_GRACE_S, WorkerConfig, run_worker


def _die_with_parent() -> None:
    """Linux: SIGTERM this process when its parent dies (a kill -9 of `solve` or of a pool
    must not leave orphan workers retrying for ever). Best effort elsewhere."""
    import ctypes
    import signal
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG = 1 (prctl(2))
    except (OSError, AttributeError):
        pass

def _child_main(config: WorkerConfig, problem_factory, parent_pid: int) -> int:
    _die_with_parent()
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        return 0
    return run_worker(config, problem_factory)

def _spawn_one(config: WorkerConfig, worker_id: str, problem_factory):
    import multiprocessing as mp

    cfg = WorkerConfig(**{**config.__dict__, "worker_id": worker_id})
    p = mp.get_context("spawn").Process(target=_child_main, args=(cfg, problem_factory, os.getpid()),
                                        name=cfg.worker_id)
    p.start()
    return p

def spawn_workers(config: WorkerConfig, processes: int, problem_factory=None) -> list:
    """Start ``processes`` worker processes with the "spawn" method (never fork: a child
    forked after a zenoh session exists hangs); ids are <worker_id>-<i>."""
    return [_spawn_one(config, f"{config.worker_id}-{i}", problem_factory) for i in range(processes)]

class Supervisor:
    """Keeps ``processes`` local workers alive: a child that died (kill -9, a crash) is
    replaced by a new one with a fresh id, up to ``restarts`` replacements in all."""

    def __init__(self, config: WorkerConfig, processes: int, problem_factory=None,
                 restarts: int | None = None, log=None):
        self.config, self.factory = config, problem_factory
        self.children = spawn_workers(config, processes, problem_factory)
        self.budget = 4 * processes if restarts is None else restarts
        self.replaced = 0
        self.log = log or (lambda text: print(text, file=sys.stderr, flush=True))

    def check(self) -> int:
        """Replace dead children (within the budget); returns how many were replaced now."""
        n = 0
        for i, p in enumerate(self.children):
            if p.is_alive() or self.replaced >= self.budget:
                continue
            self.replaced += 1
            wid = f"{self.config.worker_id}-{i}r{self.replaced}"
            self.log(f"[supervisor] worker {p.name} exited (code {p.exitcode}); starting {wid}")
            self.children[i] = _spawn_one(self.config, wid, self.factory)
            n += 1
        return n

    def stop(self) -> None:
        stop_workers(self.children)

def stop_workers(children: list, timeout: float = 30.0) -> None:
    """SIGTERM every child, wait up to ``timeout`` s, then kill what is left (after SIGUSR1:
    each prints its stacks first, so a child that hung says where)."""
    import signal

    for p in children:
        if p.is_alive() and p.pid:
            try:
                os.kill(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    end = time.monotonic() + timeout
    for p in children:
        p.join(timeout=max(0.1, end - time.monotonic()))
    hung = [p for p in children if p.is_alive()]
    for p in hung:
        try:
            os.kill(p.pid, signal.SIGUSR1)
        except ProcessLookupError:
            pass
    if hung:
        time.sleep(1.0)
    for p in hung:
        if p.is_alive():
            p.kill()
            p.join(timeout=5)

def run_pool(config: WorkerConfig, processes: int, problem_factory=None) -> int:
    """Run ``processes`` workers, each a spawned process with its own session (the parent
    opens no zenoh session). SIGTERM/SIGINT are passed on; 0 if every child exits 0."""
    if processes <= 1:
        return run_worker(config, problem_factory)
    stop = StopFlag(grace_s=STOP_GRACE_S)
    sup = Supervisor(config, processes, problem_factory)
    try:
        while not stop.wait(0.5):
            sup.check()
            if not any(p.is_alive() for p in sup.children):
                break
    finally:
        sup.stop()
    return 0 if all(p.exitcode == 0 for p in sup.children) else 1
