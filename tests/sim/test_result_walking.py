"""The committed walking results (results/walking, what `deploy/walking/chain.sh` gave from
scratch, and results/walking-staged, a better optimum from a longer stage-by-stage path; issue
8) still hold with the current model:
its 810 controls, simulated in single shooting on the paper's problem (the default [gait]
config), meet every one of the 90 terminal constraints within the tolerances (0.5 deg, 0.05
rad/s, 0.01; the run held them within half of that plus 1e-4), give the cost result.json
reports (rel 1e-9: the rollout is deterministic) and the numbers simulate.json holds, and the
run said success only with a stationarity test named. Where this host's floating-point
environment is the run's (result.json "numerics", model/numerics.py), the cost must be the
very same bits. A model change that breaks the result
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
    from model.numerics import fingerprint
    if r.get("numerics") == fingerprint():  # the run's floating-point environment: its very bits
        assert ev.cost == r["cost"]
    sim = json.loads((out / "simulate.json").read_text())
    assert sim["cost"] == pytest.approx(ev.cost, rel=1e-9)
    gait = tomllib.loads((out / "config.toml").read_text())["gait"]
    # the paper's problem: no tracking, no residual weights, one segment, the band form only
    assert gait.get("tracking_weight", 0.0) == 0.0 and gait.get("feasibility_weight", 0.0) == 0.0
    assert not gait.get("shooting_nodes") and gait["nodes"] == 15 and gait["duration_s"] == 0.56
    assert 0 < gait["terminal_band"] <= 0.5


def test_publish_writes_what_results_walking_holds(tmp_path):
    """deploy/walking/publish.sh on a finished final stage (here results/walking's own config
    and result, in a chain base dir of one run) writes the same controls, a simulate.json with
    the run's cost, the report with the same walk check, and the base dir's ledger; a run
    without result.json is refused by name."""
    import shutil
    import subprocess
    src = RESULTS / "walking"
    run = tmp_path / "base" / "08r_reset_final"
    run.mkdir(parents=True)
    for f in ("config.toml", "result.json"):
        shutil.copy(src / f, run / f)
    script = str(RESULTS.parent / "deploy" / "walking" / "publish.sh")
    out = tmp_path / "out"
    p = subprocess.run([script, str(run), str(out)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert np.load(out / "controls.npy").tobytes() == np.load(src / "controls.npy").tobytes()
    r = json.loads((src / "result.json").read_text())
    assert json.loads((out / "simulate.json").read_text())["cost"] == pytest.approx(r["cost"], rel=1e-9)
    walk = json.loads((out / "report" / "walk_check.json").read_text())
    assert walk["walks"] is True
    committed = json.loads((src / "report" / "walk_check.json").read_text())["criteria"]
    assert [(c["name"], c["ok"]) for c in walk["criteria"]] == [(c["name"], c["ok"]) for c in committed]
    # the same to rounding (the committed report was recorded on another machine)
    assert [c["value"] for c in walk["criteria"]] == pytest.approx([c["value"] for c in committed], rel=1e-9)
    ledger = json.loads((out / "ledger.json").read_text())
    assert [x["name"] for x in ledger["runs"]] == ["08r_reset_final"]
    assert "08r_reset_final" in (out / "ledger.txt").read_text()
    (tmp_path / "unfinished").mkdir()
    p = subprocess.run([script, str(tmp_path / "unfinished"), str(tmp_path / "o2")],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 2 and "unfinished/result.json missing (run not finished)" in p.stderr
