"""`gaitopt inspect`, `gaitopt export`, `gaitopt report`."""
from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the output commands to the `gaitopt` parser."""
