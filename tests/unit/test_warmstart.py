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


def test_lift_gets_the_source_runs_shooting_nodes(tmp_path):
    """A source run's [gait] shooting_nodes (its config.toml) tells the lift how its x is laid
    out; a bad value there is a ConfigError naming the file."""
    import json
    from types import SimpleNamespace
    spec = SimpleNamespace(name="gait", n=5)
    src = tmp_path / "src"
    src.mkdir()
    (src / "result.json").write_text(json.dumps({"problem": "gait", "x": [0.5, 0.25, 0.0]}))
    (src / "config.toml").write_text('problem = "gait"\n[gait]\nshooting_nodes = [3, 9]\n')
    seen = []

    def lift(x, nodes):
        seen.append((x.tolist(), nodes))
        return np.concatenate([x, [1.0, 2.0]])

    x, info = load_x0(src, spec, lift)
    assert seen == [([0.5, 0.25, 0.0], (3, 9))] and x.tolist() == [0.5, 0.25, 0.0, 1.0, 2.0]
    assert info["lifted_from_n"] == 3 and info["lifted_from_shooting_nodes"] == [3, 9]
    (src / "config.toml").write_text('[gait]\nshooting_nodes = "seven"\n')
    with pytest.raises(ConfigError, match="config.toml.*shooting_nodes"):
        load_x0(src, spec, lift)
    # without a config beside it (a bare .npy), the x is taken as single shooting's layout
    np.save(tmp_path / "c.npy", np.array([0.1, 0.2, 0.3]))
    seen.clear()
    load_x0(tmp_path / "c.npy", spec, lift)
    assert seen[0][1] == ()
