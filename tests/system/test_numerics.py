"""A run leases only to workers of one floating-point environment (model/numerics.py), through
real processes on loopback: a worker whose glibc is told to ignore FMA (GLIBC_TUNABLES, so its
libm gives other bits) is refused by name, the run ends on the reference bits with the matching
worker, and the digest is in result.json; with [server] mixed_numerics it may take jobs. The
digest itself: the same in every process of one environment, another one under the tunable."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest

from helpers_proc import REPO, free_port, read_result, wait_exit, wait_for
from hs071_runs import hs071_config, start_coordinator, start_worker

pytestmark = pytest.mark.slow

NO_FMA = {"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-FMA"}


def _has_fma() -> bool:
    try:
        return " fma " in open("/proc/cpuinfo").read().replace("\n", " ")
    except OSError:
        return False


needs_fma = pytest.mark.skipif(not _has_fma(), reason="this CPU has no FMA (glibc then uses its "
                                                      "plain libm already: no second environment)")


def _digest(env_extra: dict | None = None) -> str:
    out = subprocess.run([sys.executable, "-m", "model.numerics"], cwd=str(REPO), capture_output=True,
                         text=True, timeout=300, env=dict(os.environ, **(env_extra or {})))
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def _start_odd(procs, port):
    """A worker whose glibc ignores FMA: another floating-point environment on this host."""
    return procs.start("odd", "worker", "--connect", f"tcp/127.0.0.1:{port}", "--id", "odd",
                       extra_env=NO_FMA)


def _finish(procs, coord, workers, run_dir) -> dict:
    """The run's end (exit 0), then SIGTERM to the workers (exit 0): its result.json."""
    assert wait_exit(coord, procs=procs) == 0, procs.logs()
    for w in workers:
        w.send_signal(signal.SIGTERM)
    for w in workers:
        assert wait_exit(w, procs=procs) == 0, procs.logs()
    return read_result(run_dir)


@needs_fma
def test_digest_names_the_environment():
    from model.numerics import fingerprint
    here = fingerprint()
    assert len(here) == 16 and here == fingerprint() == _digest()
    assert _digest(NO_FMA) != here


@needs_fma
def test_a_worker_of_other_numerics_is_refused(tmp_path, procs, reference):
    from model.numerics import fingerprint
    port = free_port()
    run_dir = tmp_path / "run"
    # --eval-delay (timing, not numbers): the run lasts long enough for the odd worker to ask
    coord = start_coordinator(procs, "coord", run_dir, port, *hs071_config(tmp_path), "--eval-delay", "0.1")
    good = start_worker(procs, "good", port)
    # the first worker to ask sets the run's digest: let the matching one be first
    wait_for(lambda: (run_dir / "numerics.json").exists(), "numerics.json", procs=procs)
    odd = _start_odd(procs, port)
    wait_for(lambda: "numerics mismatch" in procs.log_of(odd), "the odd worker refused", procs=procs)
    assert coord.poll() is None, "the run ended before the odd worker asked"
    res = _finish(procs, coord, (good, odd), run_dir)
    assert res["x_sha256"] == reference["x_sha256"]
    assert res["numerics"] == fingerprint()
    assert json.loads((run_dir / "numerics.json").read_text())["numerics"] == fingerprint()
    assert res["server"]["refused"].get("numerics", 0) >= 1
    log = procs.log_of(odd)
    assert f"lease refused: numerics mismatch: this worker's floating-point environment {_digest(NO_FMA)} " \
           f"differs from the run's {fingerprint()}" in log, log
    assert log.count("numerics mismatch") == 1, log  # said once per run
    assert "; 0 jobs accepted" in log, log


@needs_fma
def test_mixed_numerics_lets_it_work(tmp_path, procs):
    port = free_port()
    run_dir = tmp_path / "run"
    cfg = hs071_config(tmp_path, extra="")
    text = open(cfg[1]).read() + "mixed_numerics = true\n"
    open(cfg[1], "w").write(text)
    coord = start_coordinator(procs, "coord", run_dir, port, *cfg)
    odd = _start_odd(procs, port)
    wait_for(lambda: (run_dir / "numerics.json").exists(), "numerics.json", procs=procs)
    good = start_worker(procs, "good", port)
    res = _finish(procs, coord, (good, odd), run_dir)
    assert res["success"] and res["server"]["refused"].get("numerics", 0) == 0
    assert res["numerics"] == _digest(NO_FMA)  # the first worker's
    assert "numerics mismatch" not in procs.log_of(good)


def test_a_corrupt_numerics_record_is_refused_by_name(tmp_path):
    from coordinator.jobserver import load_numerics
    p = tmp_path / "numerics.json"
    assert load_numerics(p) is None
    p.write_text('{"numerics": "74c2043434a4ddef"}')
    assert load_numerics(p) == "74c2043434a4ddef"
    for bad in ("{", "[1]", '{"numerics": 3}', '{"numerics": ""}', '{"numerics": "abc"}',
                '{"numerics": "74C2043434A4DDEF"}', '{"numerics": "74c2043434a4ddef\\n[coordinator] x"}'):
        p.write_text(bad)
        with pytest.raises(ValueError, match="numerics.json"):
            load_numerics(p)


_COST = ("import numpy as np; from model.problem import GaitConfig, GaitProblem; "
         "print(repr(GaitProblem(GaitConfig()).evaluate(np.load('results/walking/controls.npy')).cost))")


@needs_fma
def test_a_rollout_s_bits_follow_the_digest():
    """Why the gate: the published controls' 0.56 s rollout gives the same bits in another
    process of this environment and other bits where glibc ignores FMA (the digest differs)."""
    def cost(env_extra=None):
        out = subprocess.run([sys.executable, "-c", _COST], cwd=str(REPO), capture_output=True, text=True,
                             timeout=300, env=dict(os.environ, **(env_extra or {})))
        assert out.returncode == 0, out.stderr
        return float(out.stdout.strip().splitlines()[-1])
    here, again, other = cost(), cost(), cost(NO_FMA)
    assert here == again
    assert other != here and abs(other - here) < 1e-9 * here  # the last bits only


def test_the_run_digest_is_set_once_and_checked(tmp_path):
    """The lease gate's logic (coordinator/leasing.py), on a bare object: the first valid digest
    becomes the run's (numerics.json written), the same digest passes, another is refused with
    both named, mixed_numerics lets it pass, and a malformed one (empty, not hex, too long) is
    refused without being logged or recorded."""
    from types import SimpleNamespace

    from coordinator.leasing import LeasingServer
    from coordinator.status import Status
    from protocol import messages as m
    logged = []
    srv = LeasingServer()
    srv.status = Status(run_id="r", problem="hs071")
    srv.s = SimpleNamespace(numerics_path=tmp_path / "numerics.json", mixed_numerics=False)
    srv.log = logged.append
    for bad in ("", "xyz", "ABCDEF0123456789", "a" * 65, "0123456789abcdef\nforged line"):
        why = srv._numerics_refusal("w", bad)
        assert why.startswith(m.NUMERICS_MISMATCH + "LeaseRequest.numerics: "), why
    assert srv.status.numerics is None and not (tmp_path / "numerics.json").exists() and not logged
    assert srv._numerics_refusal("w1", "0123456789abcdef") == ""
    assert json.loads((tmp_path / "numerics.json").read_text())["numerics"] == "0123456789abcdef"
    assert srv._numerics_refusal("w2", "0123456789abcdef") == ""
    why = srv._numerics_refusal("w3", "fedcba9876543210")
    assert why.startswith(m.NUMERICS_MISMATCH) and "fedcba9876543210" in why and "0123456789abcdef" in why
    srv.s.mixed_numerics = True
    assert srv._numerics_refusal("w3", "fedcba9876543210") == ""
    assert srv.status.numerics == "0123456789abcdef" and len(logged) == 1
