"""coordinator.ledger: a run's and a pipeline's cost from iteration rows (hand-made rows, the
sums worked by hand in the comments)."""
from __future__ import annotations

import json

import pytest

from coordinator import ledger


def _row(t, phase, jobs, worker_cpu_s, tell_cpu_s, it, evals, workers=2, serve_s=10.0, tell_s=2.0,
         checkpoint_s=0.5, cost=1.0, restored=0):
    return {"time": t, "batch_phase": phase, "jobs": jobs, "restored": restored,
            "serve_s": serve_s, "worker_cpu_s": worker_cpu_s, "tell_s": tell_s,
            "tell_cpu_s": tell_cpu_s, "checkpoint_s": checkpoint_s, "iteration": it,
            "evaluations": evals, "workers": workers, "cost": cost, "max_violation": 0.1}


ROWS = [_row(1000.0, "gradient", 811, 3600.0, 360.0, 1, 811),
        _row(1100.0, "line_search", 4, 900.0, 360.0, 1, 815, workers=1),
        _row(9100.0, "gradient", 811, 1800.0, 360.0, 2, 1626, cost=0.5)]  # resumed 8000 s later


def test_run_ledger_sums_cpu_and_wall_and_takes_counts_from_the_last_row():
    r = ledger.run_ledger("s1", ROWS, None)
    # CPU: workers 3600 + 900 + 1800 = 6300 s = 1.75 h; tell 3 x 360 s = 0.3 h
    assert r["worker_cpu_h"] == pytest.approx(1.75)
    assert r["coordinator_tell_cpu_h"] == pytest.approx(0.3)
    assert r["cpu_h"] == pytest.approx(2.05)
    assert r["share_gradient_rollouts"] == pytest.approx(5400 / 7380)
    assert r["share_other_rollouts"] == pytest.approx(900 / 7380)
    assert r["share_tell"] == pytest.approx(1080 / 7380)
    # active wall: 3 x (10 + 2 + 0.5) s, the 8000 s pause left out; span includes it
    assert r["active_wall_h"] == pytest.approx(37.5 / 3600)
    assert r["span_h"] == pytest.approx(8100 / 3600)
    assert (r["iterations"], r["rollouts"], r["workers_max"], r["batches"]) == (2, 1626, 2, 3)
    assert r["state"] == "unfinished" and r["cost"] == 0.5
    # worker CPU per rollout run: 6300 s / 1626 jobs
    assert r["worker_cpu_per_rollout_ms"] == pytest.approx(1e3 * 6300 / 1626)


def test_state_and_end_point_come_from_result_json():
    done = {"success": True, "status": "converged", "cost": 0.25, "max_violation": 0.0, "message": "m"}
    assert ledger.run_ledger("a", ROWS, done)["state"] == "converged"
    assert ledger.run_ledger("a", ROWS, done)["cost"] == 0.25
    stopped = {"success": False, "status": "stopped", "cost": 0.4}
    assert ledger.run_ledger("a", ROWS, stopped)["state"] == "stopped"
    empty = ledger.run_ledger("b", [], None)
    assert empty["state"] == "not started" and empty["cpu_h"] == 0 and empty["share_tell"] is None


def test_ledger_totals_and_lists_the_unfinished():
    a = ledger.run_ledger("a", ROWS, {"success": True, "cost": 0.25})
    b = ledger.run_ledger("b", ROWS[:1], None)
    doc = ledger.ledger([a, b])
    t = doc["total"]
    assert t["cpu_h"] == pytest.approx(2.05 + 1.1)  # b: 3600 + 360 s
    assert t["rollouts"] == 1626 + 811 and t["iterations"] == 3 and t["runs"] == 2
    assert t["unfinished"] == ["b"]
    text = ledger.format_ledger(doc)
    assert text.splitlines()[1].startswith("a ") and "unfinished: b" in text
    json.dumps(doc)  # JSON-ready
    assert t["runs_without_cpu"] == [] and "*" not in text


def test_rows_without_cpu_fields_are_flagged_not_counted_as_zero_silently():
    old = [{"time": 1.0, "batch_phase": "gradient", "jobs": 811, "iteration": 1, "evaluations": 811}]
    r = ledger.run_ledger("old", old, None)
    assert r["batches_without_cpu"] == 1 and r["cpu_h"] == 0
    doc = ledger.ledger([r])
    assert doc["total"]["runs_without_cpu"] == ["old"]
    assert "CPU not recorded for some batches" in ledger.format_ledger(doc)


def test_bad_paths_and_a_corrupt_result_are_named(tmp_path):
    with pytest.raises(ValueError, match="no such directory"):
        ledger.read_runs([tmp_path / "missing"])
    with pytest.raises(ValueError, match="neither a run directory"):
        ledger.read_runs([tmp_path])
    run = tmp_path / "r"
    run.mkdir()
    (run / "config.toml").write_text('problem = "hs071"\n')
    (run / "result.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"result.json: not a JSON result"):
        ledger.read_runs([tmp_path])


def test_an_unreadable_log_a_non_object_result_and_a_run_named_twice(tmp_path):
    run = tmp_path / "r"
    run.mkdir()
    (run / "config.toml").write_text('problem = "hs071"\n')
    (run / "iterations.mcap").write_bytes(b"\x89MC")  # cut inside the magic bytes
    r = ledger.read_run(run)
    assert r["state"] == "not started" and "iterations.mcap" in r["log_error"]
    assert "iteration log not read" in ledger.format_ledger(ledger.ledger([r]))
    assert [r["path"] for r in ledger.read_runs([run, tmp_path, run])] == [str(run)]
    (run / "result.json").write_text("[]")
    with pytest.raises(ValueError, match="not an object"):
        ledger.read_run(run)
