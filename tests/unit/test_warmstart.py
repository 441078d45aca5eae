"""Warm start from an interrupted run (coordinator.warmstart.load_x0 on a run dir with
checkpoints but no result.json): the newest usable checkpoint's current iterate, exactly."""
from __future__ import annotations

import numpy as np
import pytest

from coordinator import checkpoint as ck
from coordinator import sqp as opt
from coordinator.warmstart import load_x0
from model.configtools import ConfigError
from model.lsq import LsqConfig, LsqSphere


def _advance(p, st, batches):
    for _ in range(batches):
        b = opt.ask(st)
        st = opt.tell(st, [opt.EvalResult.from_evaluation(p.evaluate(r.point(b.base_x)))
                           for r in b.requests])
    return st


def test_interrupted_run_dir_gives_its_latest_iterate(tmp_path):
    p = LsqSphere(LsqConfig(n=6))
    cfg = opt.OptConfig(hessian="gauss_newton")
    st = opt.init(p.spec, cfg)
    early = _advance(p, st, 3)
    late = _advance(p, early, 4)
    assert late.iteration > early.iteration and not np.array_equal(late.x, early.x)
    ck.save_checkpoint(tmp_path, early)
    ck.save_checkpoint(tmp_path, late)
    x, info = load_x0(tmp_path, p.spec)
    assert x.tobytes() == np.asarray(late.x).tobytes()
    assert info["iterations"] == late.iteration and "interrupted" in info["status"]
    # a corrupt newest checkpoint falls back to the one before it
    newest = ck.list_checkpoints(tmp_path)[0]
    newest.write_bytes(newest.read_bytes()[:-5])
    x, _ = load_x0(tmp_path, p.spec)
    assert x.tobytes() == np.asarray(early.x).tobytes()
    # another problem's checkpoint is refused, naming the file and both problems
    other = LsqSphere(LsqConfig(n=7))
    with pytest.raises(ConfigError, match="n = 6.*n = 7"):
        load_x0(tmp_path, other.spec)
