"""coordinator.profile: per-phase sums of an iteration log, by hand."""
from __future__ import annotations

import pytest

from coordinator.profile import profile


def test_sums_by_phase_and_shares_by_hand():
    rows = [
        {"batch_phase": "gradient", "jobs": 10, "restored": 2, "serve_s": 4.0, "worker_cpu_s": 7.2,
         "tell_s": 0.5, "tell_cpu_s": 0.4, "checkpoint_s": 0.1},
        {"batch_phase": "line_search", "jobs": 4, "restored": 0, "serve_s": 1.0, "worker_cpu_s": 2.0,
         "tell_s": 0.3, "tell_cpu_s": 0.3, "checkpoint_s": 0.1},
        {"batch_phase": "gradient", "jobs": 10, "serve_s": 3.0, "worker_cpu_s": 8.0,
         "tell_s": 0.5, "tell_cpu_s": 0.5, "checkpoint_s": 0.0},
        {"batch_phase": "gradient", "jobs": 10},  # a row from before the time fields existed
    ]
    p = profile(rows)
    g, ls, tot = p["by_phase"]["gradient"], p["by_phase"]["line_search"], p["total"]
    assert g["batches"] == 3 and g["jobs"] == 30 and g["restored"] == 2
    assert g["serve_s"] == 7.0 and g["worker_cpu_s"] == pytest.approx(15.2)
    assert g["worker_cpu_per_job_s"] == pytest.approx(15.2 / 28)
    assert ls["worker_cpu_per_job_s"] == 0.5
    assert tot["jobs"] == 34 and tot["tell_s"] == pytest.approx(1.3)
    # (tell 1.3 + checkpoint 0.2) / (serve 8 + 1.3 + 0.2)
    assert p["coordinator_share"] == pytest.approx(1.5 / 9.5)


def test_empty_log():
    p = profile([])
    assert p["by_phase"] == {} and p["total"]["jobs"] == 0 and p["coordinator_share"] is None
    assert p["total"]["worker_cpu_per_job_s"] is None
