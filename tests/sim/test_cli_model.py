"""Black-box checks of the model's commands through the installed `gaitopt` console script."""
import json
import subprocess

import numpy as np

from helpers_proc import GAITOPT

SHORT = '[gait]\nduration_s = 0.12\nnodes = 4\n'


def _run(*args, timeout=300):
    return subprocess.run([GAITOPT, *args], capture_output=True, text=True, timeout=timeout)


def test_model_info_json():
    out = _run("model", "info", "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert (d["dof"], d["muscles"], d["controls"], d["constraints"]) == (23, 54, 810, 90)
    assert abs(d["mass_kg"] - 75.1646) < 1e-9
    assert d["coordinates"][0] == "pelvis_tilt" and len(d["coordinates"]) == 23
    assert d["muscle_names"][0] == "ILPSO_r" and d["muscle_set"].startswith("anderson-pandy-2001") and len(d["muscle_names"]) == 54
    assert len(d["control_names"]) == 810 and d["control_names"][-1] == "a0[INTOBL_l]"


def _short_run(tmp_path):
    """(config path, controls x) of the short problem, the controls saved as tmp_path/x.npy."""
    cfg = tmp_path / "short.toml"
    cfg.write_text(SHORT)
    info = json.loads(_run("model", "info", "--config", str(cfg), "--json").stdout)
    x = np.full(info["controls"], 0.1)
    np.save(tmp_path / "x.npy", x)
    return cfg, x


def test_simulate_json_fields_and_controls_file(tmp_path):
    cfg, _ = _short_run(tmp_path)
    out = _run("simulate", "--config", str(cfg), "--controls", str(tmp_path / "x.npy"), "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    for key in ("cost", "constraint_norm", "constraints", "metabolic", "distance_m", "speed_m_s", "fell", "reason"):
        assert key in d, key
    assert len(d["constraints"]) == 90
    m = d["metabolic"]
    parts = sum(m[k] for k in ("basal", "activation", "maintenance", "shortening", "work"))
    assert abs(parts - m["total"]) < 1e-9 * abs(m["total"])
    assert np.linalg.norm(d["constraints"]) == np.float64(d["constraint_norm"])
    assert abs(d["speed_m_s"] - d["distance_m"] / 0.12) < 1e-12


def test_simulate_rejects_bad_controls(tmp_path):
    np.save(tmp_path / "short.npy", np.zeros(5))
    out = _run("simulate", "--controls", str(tmp_path / "short.npy"), "--json")
    assert out.returncode == 2
    assert "short.npy" in out.stderr and "(810,)" in out.stderr
    bad = np.full(810, 0.5)
    bad[17] = 1.5
    np.save(tmp_path / "range.npy", bad)
    out = _run("simulate", "--controls", str(tmp_path / "range.npy"))
    assert out.returncode == 2 and "index 17" in out.stderr


def test_bench_rollout_json(tmp_path):
    cfg = tmp_path / "short.toml"
    cfg.write_text(SHORT)
    out = _run("bench", "rollout", "--config", str(cfg), "--repeats", "1", "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["rollout_cpu_ms"] > 0 and d["restart_cpu_ms"] > 0 and d["realtime_factor"] > 0
    assert d["steps"] == 120
    # the engine floor is measured in the same run, over as many steps as the rollout has
    assert d["engine_floor_ms"] > 0 and d["engine_floor_ms_min"] <= d["engine_floor_ms"]
    assert abs(d["floor_ratio"] - d["rollout_cpu_ms"] / d["engine_floor_ms"]) < 1e-9 * d["floor_ratio"]
    prof = d["profile_us_per_step"]
    assert prof["engine"] == "capi"  # the default engine: one compiled call per stretch of steps
    for key in ("kernel_us", "engine_bare_us", "engine_io_us", "total_us"):
        assert key in prof, key
    assert prof["steps"] == 120 and prof["kernel_us"] > 0 and prof["engine_bare_us"] > 0
    # the parts are measured separately, so they need not add up exactly, but the engine alone
    # cannot cost more than the whole step
    assert prof["engine_bare_us"] < prof["total_us"]


def test_bench_rollout_peer_opensim(tmp_path):
    """--peer opensim times OpenSim in the same run when the optional extra is installed, and
    says how to install it otherwise (exit 0 either way: the rollout figures are still good)."""
    cfg = tmp_path / "short.toml"
    cfg.write_text(SHORT)
    out = _run("bench", "rollout", "--config", str(cfg), "--repeats", "1", "--json", "--peer", "opensim")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)  # stdout is only the JSON (OpenSim's own log is silenced)
    peer = d["peer"]
    if "cpu_s" in peer:
        assert peer["cpu_s"] > 0 and abs(peer["final_time_s"] - 0.12) < 1e-9 and peer["engine"] == "opensim"
        assert abs(d["peer_ratio"] - 1e3 * peer["cpu_s"] / d["rollout_cpu_ms"]) < 1e-9 * d["peer_ratio"]
    else:
        assert "pip install 'gaitopt[peer]'" in peer["error"] and "gaitopt[peer]" in out.stderr


def test_model_muscles_json():
    out = _run("model", "muscles", "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    rows = {r["name"]: r for r in d["actuators"]}
    assert len(rows) == 54 and d["muscle_set"].startswith("anderson-pandy-2001")
    for side in ("r", "l"):
        for ev in ("PFEV", "DFEV"):  # every evertor everts (r on subtalar < 0)
            assert rows[f"{ev}_{side}"]["moment_arms_m"][f"subtalar_angle_{side}"] < 0
        assert rows[f"FDH_{side}"]["coordinates"] == [f"mtp_angle_{side}"]
        assert rows[f"EDH_{side}"]["moment_arms_m"][f"mtp_angle_{side}"] > 0
    assert rows["HAMS_r"]["members"] == ["semimem_r", "semiten_r", "bifemlh_r"]
    assert rows["HAMS_r"]["fmax_n"] == 1288.0 + 410.0 + 896.0
    assert rows["PFIN_l"]["members"][1] == "flex_dig_l (hindfoot)"


def test_model_guess_writes_controls_simulate_accepts(tmp_path):
    out = _run("model", "guess", "--out", str(tmp_path / "g.npy"), "--samples", "15", "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    x = np.load(tmp_path / "g.npy")
    assert x.shape == (810,) and d["samples"] == 15 and d["replay"]["ok"]
    sim = _run("simulate", "--controls", str(tmp_path / "g.npy"), "--json")
    assert json.loads(sim.stdout)["cost"] == d["replay"]["cost"]  # the same controls, the same bits



def test_simulate_stability_reports_each_foot_and_the_half_step(tmp_path):
    from model.problem import GaitConfig, GaitProblem
    cfg, x = _short_run(tmp_path)
    out = _run("simulate", "--config", str(cfg), "--controls", str(tmp_path / "x.npy"), "--json", "--stability")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    st = d["stability"]
    assert set(st["feet"]) == {"right", "left"} and st["cost"] == d["cost"]
    assert st["samples"] == 24  # every 5 ms of 0.12 s
    for r in st["feet"].values():
        assert r["max_rho"] >= 1.0 - 1e-9 and 0.0 <= r["unstable_fraction"] <= 1.0 and 0.0 <= r["at_s"] < 0.12
    # the half step: the same controls at dt / 2, as a direct evaluation gives them
    half = GaitProblem(GaitConfig(duration_s=0.12, nodes=4, dt_s=0.0005))
    try:
        assert st["half_step"]["dt_s"] == 0.0005 and st["half_step"]["cost"] == half.evaluate(x).cost
    finally:
        half.close()
    text = _run("simulate", "--config", str(cfg), "--controls", str(tmp_path / "x.npy"), "--stability")
    assert "right foot: largest spectral radius" in text.stdout and "at dt = 0.0005 s: cost" in text.stdout
