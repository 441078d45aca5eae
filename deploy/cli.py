"""The `gaitopt` console script: one argparse front for every package's commands.

Each package contributes its subcommands through a ``register(subparsers)`` function; this
module only assembles them and maps errors to exit codes (2 for bad input or config).
"""
from __future__ import annotations

import argparse
import sys

from model.configtools import ConfigError
from protocol.site import SiteError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gaitopt", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    from coordinator import commands as coordinator_cli
    from model.io import cli as model_cli
    from model.io import output_cli
    from protocol import site_cli
    from worker import cli as worker_cli

    from . import commands as deploy_cli
    from . import fdcheck
    for mod in (model_cli, output_cli, fdcheck, worker_cli, coordinator_cli, deploy_cli, site_cli):
        mod.register(sub)
    bench = sub.add_parser("bench", help="speed benchmarks (CPU time and throughput)")
    bench_sub = bench.add_subparsers(dest="bench", required=True, metavar="BENCH")
    model_cli.register_bench(bench_sub)
    deploy_cli.register_bench(bench_sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except (ConfigError, SiteError) as exc:  # bad input: the message says what and where
        print(f"gaitopt: config error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `gaitopt ... | head`: the reader left; not an error of ours
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
