"""`gaitopt worker`."""
from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the worker's commands to the `gaitopt` parser."""
