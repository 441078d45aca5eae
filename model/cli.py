"""`gaitopt model info`, `gaitopt simulate` and `gaitopt bench rollout`."""
from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the model's commands to the `gaitopt` parser."""


def register_bench(bench_sub: argparse._SubParsersAction) -> None:
    """Add `bench rollout`."""
