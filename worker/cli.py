"""`gaitopt worker --connect tcp/HOST:PORT [--processes N] [--id NAME]`."""
from __future__ import annotations

import argparse
import os
import socket


def register(sub: argparse._SubParsersAction) -> None:
    """Add the worker's commands to the `gaitopt` parser."""
    p = sub.add_parser("worker", help="run a stateless worker that pulls jobs from a coordinator",
                       description="Connect to a coordinator (or a zenoh router), find its run, "
                                   "and evaluate leased jobs until SIGTERM/SIGINT (exit 0).")
    p.add_argument("--connect", action="append", required=True, metavar="ENDPOINT",
                   help="zenoh endpoint of the coordinator or a router, e.g. tcp/127.0.0.1:7447 "
                        "(repeatable)")
    p.add_argument("--processes", type=int, default=1, metavar="N",
                   help="number of worker processes (spawned, each with its own session; "
                        "default 1; 0 = one per CPU this process may run on)")
    p.add_argument("--id", default=None, metavar="NAME",
                   help="worker id (default host-pid; with --processes N, NAME-0 .. NAME-N-1)")
    p.add_argument("--max-jobs", type=int, default=64, metavar="K",
                   help="jobs asked per lease (the coordinator caps it at its batch_size; default 64)")
    p.add_argument("--reopen-after", type=float, default=60.0, metavar="S",
                   help="reopen the zenoh session after S seconds of queries that ran into their "
                        "10 s timeout unanswered (a wedged transport never recovers by itself; "
                        "default 60, 0 = never, else >= 10)")
    p.add_argument("--verbose", action="store_true", help="log connection attempts and shutdown")
    p.add_argument("--site", default=None, metavar="DIR",
                   help="site directory (`gaitopt site init`): TLS with the worker certificate "
                        "and access control; endpoints must then be tls/ (default $GAITOPT_SITE)")
    p.add_argument("--insecure", action="store_true",
                   help="allow plain tcp/ endpoints on non-loopback addresses (unauthenticated)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from model.configtools import ConfigError
    from protocol import keys
    from worker.pool import run_pool
    from worker.service import WorkerConfig, default_worker_id

    if args.processes == 0:  # one per usable CPU (honours taskset, cgroup cpusets, Slurm)
        args.processes = len(os.sched_getaffinity(0))
    if args.processes < 1:
        raise ConfigError(f"--processes must be >= 1 (or 0 = one per CPU), got {args.processes}")
    if args.max_jobs < 1:
        raise ConfigError(f"--max-jobs must be >= 1, got {args.max_jobs}")
    wid = args.id or default_worker_id()
    try:
        keys.check_id(wid, "--id")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    from protocol import site as site_mod
    site = site_mod.resolve(args.site)  # a bad site or endpoint fails here, before any spawn
    if site is not None:
        site.check("worker")
    site_mod.check_endpoints(tuple(args.connect), site, args.insecure)
    try:
        cfg = WorkerConfig(connect=tuple(args.connect), worker_id=wid, host=socket.gethostname(),
                           max_jobs=args.max_jobs, verbose=args.verbose, reopen_after_s=args.reopen_after,
                           site=str(site.dir) if site else "", insecure=args.insecure)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return run_pool(cfg, args.processes)
