"""`gaitopt coordinator`, `status`, `router`, `problems`."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    """Add the coordinator's commands to the `gaitopt` parser."""
    p = sub.add_parser("coordinator", help="run (or resume) an optimization and serve its jobs",
                       description="Peer session listening on its own endpoint; workers connect "
                                   "to it (no router needed) and pull leases.")
    p.add_argument("--config", type=Path, help="run config TOML (see deploy/*.toml)")
    p.add_argument("--problem", help="problem name (default config for it), see `gaitopt problems`")
    p.add_argument("--run-dir", type=Path, required=True, help="run directory (config.toml, "
                   "checkpoints, journal, iteration log, result.json)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 for other hosts "
                        "(repeatable; default: the config's [server] listen, tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="zenoh router/peer endpoint to connect to as well (repeatable)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --run-dir from its latest valid checkpoint")
    p.add_argument("--start-or-resume", action="store_true",
                   help="for services and batch jobs: --resume when --run-dir already holds a "
                        "run (its config.toml), else start it from --config/--problem (a "
                        "resumed run's --config must agree with the frozen one)")
    p.add_argument("--eval-delay", type=float, metavar="S",
                   help="hs071 only: artificial delay per evaluation, s (timing, not numbers)")
    p.add_argument("--x0-from", metavar="PATH", help="start from another run's result.json "
                   "(or RUN_DIR, or a .npy of the controls); overrides the config's x0_from")
    p.add_argument("--max-iterations", type=int, metavar="N", help="override [optimizer] "
                   "max_iterations; with --resume, a run that stopped at its old limit goes on "
                   "to N (the same steps as a run started with N)")
    _security_args(p)
    p.set_defaults(func=_coordinator)

    s = sub.add_parser("status", help="print the status of a running coordinator")
    s.add_argument("--connect", default="tcp/127.0.0.1:7447", metavar="ENDPOINT",
                   help="coordinator or router endpoint (default tcp/127.0.0.1:7447)")
    s.add_argument("--run", metavar="RUN_ID", help="a particular run (default: whichever answers)")
    s.add_argument("--json", action="store_true", help="print the status document as JSON")
    s.add_argument("--timeout", type=float, default=5.0, metavar="S", help="query timeout, s")
    _security_args(s, role="admin")
    s.set_defaults(func=_status)

    r = sub.add_parser("router", help="a zenoh router in Python (when zenohd is not at hand)",
                       description="Routes between coordinators and workers of several sites; "
                                   "they --connect to it. Runs until SIGTERM/SIGINT (exit 0).")
    r.add_argument("--config", type=Path, metavar="FILE",
                   help="a zenohd config file (JSON5/YAML, e.g. deploy/zenohd/zenohd.json5): "
                        "the same router settings zenohd would use; --listen/--connect "
                        "replace its endpoints")
    r.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; default tcp/0.0.0.0:7447, or the "
                        "config file's)")
    r.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="other routers to connect to (repeatable)")
    _security_args(r, role="router")
    r.set_defaults(func=_router)

    pr = sub.add_parser("problems", help="list the problems a worker can evaluate")
    pr.set_defaults(func=_problems)

    lg = sub.add_parser("ledger", help="what runs cost: CPU-hours, wall, workers, iterations, "
                                       "rollouts, where the CPU went",
                        description="Read from the runs' iteration logs and result.json files "
                                    "(running runs included). A directory of runs (a chain's "
                                    "BASE_DIR, e.g. runs/walking) is listed in the order its "
                                    "runs started, with the total.")
    lg.add_argument("paths", nargs="+", type=Path, metavar="RUN_DIR_OR_BASE_DIR")
    lg.add_argument("--json", action="store_true", help="print the ledger as JSON")
    lg.set_defaults(func=_ledger)


def _security_args(p: argparse.ArgumentParser, role: str = "coordinator") -> None:
    p.add_argument("--site", type=Path, metavar="DIR",
                   help=f"site directory (`gaitopt site init`): TLS with the {role} certificate "
                        "and access control; endpoints must then be tls/ (default $GAITOPT_SITE)")
    p.add_argument("--insecure", action="store_true",
                   help="allow plain tcp/ endpoints on non-loopback addresses (unauthenticated)")


def _coordinator(args: argparse.Namespace) -> int:
    from model.configtools import ConfigError

    from .service import CoordinatorOptions, RunFailed, run_coordinator
    resume = args.resume
    if args.start_or_resume:
        if args.resume:
            raise ConfigError("give --resume or --start-or-resume, not both")
        resume = (args.run_dir / "config.toml").exists()
        print(f"[coordinator] --start-or-resume: {'resuming the run in' if resume else 'starting a new run in'} "
              f"{args.run_dir}", file=sys.stderr, flush=True)
    opts = CoordinatorOptions(run_dir=args.run_dir, config=args.config, problem=args.problem,
                              listen=tuple(args.listen or ()), connect=tuple(args.connect or ()),
                              resume=resume, eval_delay_s=args.eval_delay,
                              x0_from=args.x0_from, max_iterations=args.max_iterations,
                              site=args.site, insecure=args.insecure)
    try:
        return run_coordinator(opts)
    except RunFailed as exc:
        print(f"gaitopt coordinator: {exc}", file=sys.stderr)
        return 1


def fetch_status(connect: str, run: str | None = None, timeout: float = 5.0, site_dir=None,
                 insecure: bool = False) -> tuple[dict | None, str]:
    """(status document, "") from the coordinator reachable at ``connect``, or (None, reason);
    with a site, over TLS with the admin certificate."""
    from protocol import keys
    from protocol import site as site_mod
    site = site_mod.resolve(site_dir)
    try:
        session = site_mod.open_role_session("admin", "client", connect=(connect,), site=site,
                                             insecure=insecure,
                                             warn=lambda t: print(t, file=sys.stderr))
    except site_mod.SiteError:
        raise
    except Exception as exc:  # unreachable endpoint
        return None, f"cannot connect to {connect}: {exc}"
    with session:
        key = keys.status(run) if run else keys.STATUS_ANY
        rep = session.request(key, b"", timeout)
    if rep.data is None:
        return None, f"no status from {connect}: {rep.reason}"
    try:
        return json.loads(rep.data), ""
    except ValueError as exc:
        return None, f"status reply from {connect} is not JSON: {exc}"


def _status(args: argparse.Namespace) -> int:
    from .status import format_table
    doc, why = fetch_status(args.connect, args.run, args.timeout, args.site, args.insecure)
    if doc is None:
        print(f"gaitopt status: {why}", file=sys.stderr)
        return 1
    print(json.dumps(doc, indent=1) if args.json else format_table(doc))
    return 0


def _ledger(args: argparse.Namespace) -> int:
    from model.configtools import ConfigError

    from . import ledger
    try:
        doc = ledger.ledger(ledger.read_runs(args.paths))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    print(json.dumps(doc, indent=1) if args.json else ledger.format_ledger(doc))
    return 0


def _router(args: argparse.Namespace) -> int:
    from model.configtools import ConfigError
    from protocol import site as site_mod
    from protocol.session import StopFlag
    from protocol.transport import open_router_from_file, router_config_from_file
    stop = StopFlag()
    site = site_mod.resolve(args.site)
    connect = tuple(args.connect or ())
    if args.config is not None:
        if not args.config.is_file():
            raise ConfigError(f"router config {args.config} does not exist")
        # with a site, its TLS and the router's access control go into the file's settings
        # (a site's own zenohd.json5 holds the same already)
        settings = site_mod.session_settings(site, "router") if site is not None else None
        try:
            conf = router_config_from_file(args.config, tuple(args.listen or ()), connect, settings)
        except Exception as exc:  # zenoh names the bad key and the ones it expected
            raise ConfigError(f"router config {args.config}: {exc}") from None

        def endpoints(key: str) -> tuple:
            eps = json.loads(conf.get_json(key))
            if isinstance(eps, dict):  # per-mode form {router: [...], peer: [...]}
                eps = eps.get("router", ())
            return tuple(eps or ())
        listen = endpoints("listen/endpoints")
        # the same endpoint policy as without a file: plain tcp on a network address only
        # with --insecure, tls only with a site
        for text in site_mod.check_endpoints(listen + endpoints("connect/endpoints"), site, args.insecure):
            print(text, file=sys.stderr)
    else:
        listen = tuple(args.listen or ((f"{'tls' if site else 'tcp'}/0.0.0.0:7447"),))
    try:
        if args.config is not None:
            session = open_router_from_file(args.config, tuple(args.listen or ()), connect, settings)
        else:
            session = site_mod.open_role_session("router", "router", listen, connect,
                                                 site, args.insecure,
                                                 warn=lambda t: print(t, file=sys.stderr))
    except site_mod.SiteError:
        raise
    except Exception as exc:
        print(f"gaitopt router: cannot start on {', '.join(listen)}: {exc}", file=sys.stderr)
        return 1
    with session:
        print(f"[router] routing on {', '.join(listen)} (zid {session.zid})", file=sys.stderr, flush=True)
        while not stop.wait(1.0):
            pass
    return 0


def _problems(args: argparse.Namespace) -> int:
    from model.registry import PROBLEMS
    for name in sorted(PROBLEMS):
        print(f"{name:<8} {PROBLEMS[name]}")
    return 0
