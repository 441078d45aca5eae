"""Fixtures shared by system tests, each made once per session: the hs071 reference run of
test_system.py / test_faults.py, and the site and plain-TCP reference of the secured runs
(test_security.py, test_verification.py)."""
from __future__ import annotations

import pytest

from helpers_proc import Procs
from hs071_runs import hs071_config, run_hs071
from secure_peers import load_new_site


@pytest.fixture(scope="session")
def site(tmp_path_factory):
    """A site (`gaitopt site init`): the private CA and every role's certificate."""
    return load_new_site(tmp_path_factory.mktemp("site") / "site")


@pytest.fixture(scope="session")
def secure_reference(tmp_path_factory):
    """Plain TCP on loopback, 1 coordinator + 2 workers: the bits every secured run must give."""
    tmp = tmp_path_factory.mktemp("ref")
    procs = Procs(tmp / "logs")
    try:
        return run_hs071(tmp, procs, 2, "ref", hs071_config(tmp, "ref.toml"))
    finally:
        procs.kill_all()


@pytest.fixture(scope="session")
def reference(tmp_path_factory):
    """1 coordinator + 2 workers, no delay: the result every other run must reproduce."""
    tmp = tmp_path_factory.mktemp("reference")
    procs = Procs(tmp / "logs")
    try:
        res = run_hs071(tmp, procs, 2, "ref", hs071_config(tmp))
    finally:
        procs.kill_all()
    res["run_dir"] = str(tmp / "run-ref")
    return res
