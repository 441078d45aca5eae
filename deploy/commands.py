"""`gaitopt solve` and `gaitopt bench gradient|dispatch`: the commands that need a
coordinator and workers together (moved from coordinator/commands.py)."""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    """Add `solve` to the `gaitopt` parser."""
    so = sub.add_parser("solve", help="embedded coordinator + N local workers (no router)")
    so.add_argument("--config", type=Path, help="run config TOML")
    so.add_argument("--problem", help="problem name (default config for it)")
    so.add_argument("--workers", type=int, default=os.cpu_count() or 1, metavar="N",
                    help=f"local worker processes (default os.cpu_count() = {os.cpu_count()})")
    so.add_argument("--run-dir", type=Path, help="run directory (default runs/<problem>-<time>)")
    so.add_argument("--resume", action="store_true", help="continue the run in --run-dir")
    so.add_argument("--eval-delay", type=float, metavar="S", help="hs071 only: delay per evaluation, s")
    so.add_argument("--listen", metavar="ENDPOINT",
                    help="coordinator endpoint (default: a free port on 127.0.0.1)")
    so.add_argument("--quiet", action="store_true", help="no progress lines")
    so.add_argument("--x0-from", metavar="PATH", help="start from another run's result.json "
                    "(or RUN_DIR, or a .npy of the controls); overrides the config's x0_from")
    so.add_argument("--max-iterations", type=int, metavar="N", help="override [optimizer] "
                    "max_iterations; with --resume, a run that stopped at its old limit goes on to N")
    so.set_defaults(func=_solve)


def register_bench(bench_sub: argparse._SubParsersAction) -> None:
    """Add `bench gradient` and `bench dispatch`."""
    d = bench_sub.add_parser("dispatch", help="job server throughput with a no-physics problem")
    d.add_argument("--workers", type=int, default=2, metavar="N")
    d.add_argument("--jobs", type=int, default=2000, metavar="K", help="jobs per timed batch")
    d.add_argument("--rounds", type=int, default=3, help="timed batches (best is reported)")
    d.add_argument("--batch-size", type=int, default=None,
                   help="jobs per lease (default: a run's default batch_size, 8)")
    d.add_argument("--json", action="store_true")
    d.set_defaults(func=_bench_dispatch)
    g = bench_sub.add_parser("gradient", help="one gait gradient (811 evaluations): N workers vs 1")
    g.add_argument("--workers", type=int, default=os.cpu_count() or 1, metavar="N")
    g.add_argument("--perturbations", type=int, default=None, metavar="K",
                   help="perturbations to evaluate (default: all 810 variables)")
    g.add_argument("--batch-size", type=int, default=None,
                   help="jobs per lease (default: a run's default batch_size, 8)")
    g.add_argument("--json", action="store_true")
    g.set_defaults(func=_bench_gradient)


def _solve(args: argparse.Namespace) -> int:
    import time

    from coordinator.service import RunFailed
    from model.configtools import ConfigError

    from .local import solve
    if args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    run_dir = args.run_dir
    if run_dir is None:
        if args.resume:
            raise ConfigError("--resume needs --run-dir")
        name = args.problem or (args.config.stem if args.config else "run")
        run_dir = Path("runs") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        return solve(args.config, args.problem, args.workers, run_dir, args.eval_delay,
                     resume=args.resume, quiet=args.quiet, listen=args.listen,
                     x0_from=args.x0_from, max_iterations=args.max_iterations)
    except RunFailed as exc:
        print(f"gaitopt solve: {exc}", file=sys.stderr)
        return 1


def _bench_dispatch(args: argparse.Namespace) -> int:
    from .bench import dispatch, print_result
    print_result(dispatch(args.workers, args.jobs, args.rounds, args.batch_size), args.json)
    return 0


def _bench_gradient(args: argparse.Namespace) -> int:
    from .bench import gradient, print_result
    print_result(gradient(args.workers, args.perturbations, args.batch_size), args.json)
    return 0
