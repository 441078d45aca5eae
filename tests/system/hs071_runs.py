"""Helpers of the hs071 system tests (test_system.py, test_faults.py): start a coordinator and
workers on loopback, wait on status, write a config, run a whole run. (Moved from
test_system.py.)"""
from __future__ import annotations

import signal

from helpers_proc import Procs, StatusClient, free_port, read_result, wait_exit, wait_for, write_hs071_config

#: status fields every status document holds
REQUIRED = ("run_id", "problem", "state", "iteration", "cost", "max_violation", "step",
            "best_cost", "jobs", "evals_per_s", "workers", "checkpoint", "eta_s",
            "rejected_messages")


def _link(site) -> tuple[str, list[str]]:
    """(protocol, site arguments): TLS with the site's certificates, else plain TCP."""
    return ("tls", ["--site", str(site.dir)]) if site is not None else ("tcp", [])


def start_coordinator(procs: Procs, name: str, run_dir, port: int, *extra: str, site=None):
    proto, site_args = _link(site)
    return procs.start(name, "coordinator", "--run-dir", str(run_dir),
                       "--listen", f"{proto}/127.0.0.1:{port}", *extra, *site_args)

def start_worker(procs: Procs, name: str, port: int, *extra: str, site=None):
    proto, site_args = _link(site)
    return procs.start(name, "worker", "--connect", f"{proto}/127.0.0.1:{port}", "--id", name, *extra,
                       *site_args)

def status_until(client: StatusClient, cond, what: str, procs: Procs, timeout: float = 120.0):
    def check():
        doc = client.status()
        return doc if doc is not None and cond(doc) else None
    return wait_for(check, what, timeout=timeout, procs=procs)

def hs071_config(tmp_path, name: str = "run.toml", **kw) -> tuple[str, str]:
    """("--config", path) of an hs071 run config; one job per lease by default, so every
    worker gets a share of hs071's 4-5 job batches."""
    kw.setdefault("batch_size", 1)
    return "--config", str(write_hs071_config(tmp_path / name, **kw))

def run_hs071(tmp_path, procs: Procs, n_workers: int, tag: str, config_args=(), pool: bool = False,
              site=None) -> dict:
    """A whole run in tmp_path/run-<tag>, its result.json; ``pool``: one `worker --processes N`
    instead of N worker commands; ``site``: over TLS with the site's certificates."""
    port = free_port()
    run_dir = tmp_path / f"run-{tag}"
    coord = start_coordinator(procs, f"coord-{tag}", run_dir, port, *config_args, site=site)
    if pool:
        workers = [start_worker(procs, f"pool{tag}", port, "--processes", str(n_workers), site=site)]
    else:
        workers = [start_worker(procs, f"w{tag}{i}", port, site=site) for i in range(n_workers)]
    assert wait_exit(coord, procs=procs) == 0, procs.logs()
    for w in workers:  # SIGTERM: a worker finishes or hands back its job and exits 0
        w.send_signal(signal.SIGTERM)
    for w in workers:
        assert wait_exit(w, procs=procs) == 0, procs.logs()
    return read_result(run_dir)
