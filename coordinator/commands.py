"""`gaitopt coordinator`, `status`, `solve`, `problems`, `bench gradient|dispatch`."""
from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the coordinator's commands to the `gaitopt` parser."""


def register_bench(bench_sub: argparse._SubParsersAction) -> None:
    """Add `bench gradient` and `bench dispatch`."""
