"""What the tests share. The suite is split by what a test needs:

- ``unit/``: pure logic and file formats, in-process, seconds;
- ``sim/``: the PyBullet model (rollouts, recordings, reports), in-process or one `gaitopt`
  process, tens of seconds;
- ``system/``: real services: coordinator and worker processes over Zenoh, routers, network
  namespaces, systemd units, the installer, Slurm.

``tests/`` itself is on sys.path (pyproject: ``pythonpath``), so every test imports the process
helpers as ``helpers_proc``; helpers only system tests use (netns, unit files, zenohd) live in
``system/``.
"""
from __future__ import annotations

import pytest

from helpers_proc import Procs


@pytest.fixture
def procs(tmp_path):
    """Processes started by a test (logs in tmp_path/logs); every one and its process group
    is killed in teardown, whatever the test did."""
    p = Procs(tmp_path / "logs")
    yield p
    p.kill_all()
