"""The committed walking results (results/walking, what `deploy/walking/chain.sh` gave from
scratch, and results/walking-staged, a better optimum from a longer stage-by-stage path; issue
8) still hold with the current model:
its 810 controls, simulated in single shooting on the paper's problem (the default [gait]
config), meet every one of the 90 terminal constraints within the tolerances (0.5 deg, 0.05
rad/s, 0.01; the run held them within half of that plus 1e-4), give the cost result.json
reports (rel 1e-9: the rollout is deterministic) and the numbers simulate.json holds, and the
run said success only with a stationarity test named. A model change that breaks the result
fails here instead of silently."""
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from model.problem import GaitConfig, GaitProblem
from model.symmetry import constraint_names
from model.terminal import check

RESULTS = Path(__file__).resolve().parents[2] / "results"


@pytest.fixture(scope="module", params=["walking", "walking-staged"])
def rollout(request):
    out = RESULTS / request.param
    p = GaitProblem(GaitConfig())
    x = np.load(out / "controls.npy")
    assert x.shape == (810,) and x.dtype == np.float64
    ev = p.evaluate(x)
    yield p, x, ev, out
    p.close()


def test_committed_controls_meet_the_terminal_constraints(rollout):
    p, _, ev, _ = rollout
    assert ev.ok, ev.reason
    chk = check(constraint_names(), p.terminal_eq(ev.eq))
    assert chk.met, chk.summary()
    assert max(r.ratio for r in chk.rows) <= 0.52, chk.summary()


def test_committed_result_is_a_converged_success_and_reproduces(rollout):
    _, x, ev, out = rollout
    r = json.loads((out / "result.json").read_text())
    assert r["success"] is True and r["status"] == "converged"
    assert r["stationarity"]["test"] in ("stall", "kkt", "kkt_relative", "poll")
    assert r["stationarity"]["value"] <= r["stationarity"]["limit"]
    assert np.asarray(r["x"], dtype=np.float64)[:810].tobytes() == x.tobytes()
    assert ev.cost == pytest.approx(r["cost"], rel=1e-9)
    sim = json.loads((out / "simulate.json").read_text())
    assert sim["cost"] == pytest.approx(ev.cost, rel=1e-9)
    gait = tomllib.loads((out / "config.toml").read_text())["gait"]
    # the paper's problem: no tracking, no residual weights, one segment, the band form only
    assert gait.get("tracking_weight", 0.0) == 0.0 and gait.get("feasibility_weight", 0.0) == 0.0
    assert not gait.get("shooting_nodes") and gait["nodes"] == 15 and gait["duration_s"] == 0.56
    assert 0 < gait["terminal_band"] <= 0.5
