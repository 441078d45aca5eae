"""`gaitopt fdcheck`: the step band and the Jacobian's singular values on a short gait problem."""
from __future__ import annotations

import json

import numpy as np
import pytest

from deploy.cli import main as gaitopt_main
from model.diagnose import constraint_jacobian, singular_values, step_band
from model.problem import GaitConfig, GaitProblem


def test_band_and_svd_on_a_short_problem(tmp_path, capsys):
    prob = GaitProblem(GaitConfig(duration_s=0.12, nodes=4, velocity_constraint_scale=3.0))
    try:
        x = prob.spec.x0.copy()
        rep = step_band(prob, x, [0, 5, prob.spec.n - 1], steps=(1e-2, 1e-3, 1e-4, 1e-5))
        J = constraint_jacobian(prob, x, 1e-4)
    finally:
        prob.close()
    for c in rep["columns"]:
        assert len(c["rel_to_next"]) == 3 and len(c["in_band"]) == 4
    # the Jacobian is in the paper's units (terminal_eq undoes the problem's rate scaling)
    assert J.shape == (90, prob.spec.n) and np.all(np.isfinite(J))
    sv = singular_values(J, 3.0)
    a, b = sv["paper_units"], sv["rates_over_3"]
    assert len(a["singular_values"]) == min(J.shape) and a["max"] >= a["min"] > 0
    assert b["row_norm_by_kind"]["qd"][1] == pytest.approx(a["row_norm_by_kind"]["qd"][1] / 3.0)
    assert b["row_norm_by_kind"]["q"] == a["row_norm_by_kind"]["q"]
    cfg = tmp_path / "c.toml"
    cfg.write_text('problem = "gait"\n[gait]\nduration_s = 0.12\nnodes = 4\n')
    assert gaitopt_main(["fdcheck", "--config", str(cfg), "--k", "2", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert len(doc["band"]["columns"]) == 2 and "svd" not in doc
    assert doc["band"]["steps"][-1] == 1e-8
