"""Staged runs through real processes (coordinator + workers over Zenoh on 127.0.0.1): the
Gauss-Newton option on a problem with residuals (lsq_sphere, known answer) reproduces its
x_sha256 with 1 and 2 workers and across a kill -9 / --resume, and a second stage warm-started
from the first (`x0_from`) records where it started and reaches the same answer."""
from __future__ import annotations

import json
import signal

import numpy as np
import pytest

from helpers_proc import free_port, read_result, wait_exit, wait_for

pytestmark = pytest.mark.slow

CONFIG = """problem = "lsq_sphere"
{x0}
[optimizer]
hessian = "gauss_newton"
max_iterations = 60
central = true
fd_step = 1e-6
tol_feasibility = 1e-8
[server]
batch_size = 3
[lsq_sphere]
n = 12
spread = {spread}
weight = 5.0
"""


def _write(tmp_path, name, spread=0.5, x0=""):
    p = tmp_path / name
    p.write_text(CONFIG.format(spread=spread, x0=x0))
    return p


def _run(procs, cfg, run_dir, n_workers, tag, *extra):
    port = free_port()
    coord = procs.start(f"c{tag}", "coordinator", "--run-dir", str(run_dir), "--listen",
                        f"tcp/127.0.0.1:{port}", "--config", str(cfg), *extra)
    ws = [procs.start(f"w{tag}{i}", "worker", "--connect", f"tcp/127.0.0.1:{port}", "--id",
                      f"w{tag}{i}") for i in range(n_workers)]
    return coord, ws, port


def _finish(procs, coord, ws):
    assert wait_exit(coord, procs=procs) == 0, procs.logs()
    for w in ws:
        w.send_signal(signal.SIGTERM)
    for w in ws:
        wait_exit(w, procs=procs)


def _kill_after_checkpoints(procs, coord, run_dir, n):
    """kill -9 the coordinator once run_dir holds n checkpoints."""
    ck_dir = run_dir / "checkpoints"
    wait_for(lambda: len(list(ck_dir.glob("*.bin"))) >= n if ck_dir.is_dir() else False,
             f"{n} checkpoint(s) in {run_dir.name}", timeout=120, procs=procs)
    coord.send_signal(signal.SIGKILL)
    coord.wait()


def test_gauss_newton_stages_through_workers(tmp_path, procs):
    from model.lsq import LsqConfig, LsqSphere
    x_star, f_star = LsqSphere(LsqConfig(n=12, spread=0.5, weight=5.0)).solution()
    cfg = _write(tmp_path, "gn.toml")
    c, ws, _ = _run(procs, cfg, tmp_path / "one", 1, "a")
    _finish(procs, c, ws)
    one = read_result(tmp_path / "one")
    assert one["success"], one["message"]
    np.testing.assert_allclose(one["x"], x_star, atol=1e-6)
    assert one["cost"] == pytest.approx(f_star, rel=1e-8)

    # two workers, killed coordinator (kill -9 after a few checkpoints) and --resume
    c, ws, port = _run(procs, cfg, tmp_path / "two", 2, "b")
    _kill_after_checkpoints(procs, c, tmp_path / "two", 2)
    c2 = procs.start("cb2", "coordinator", "--run-dir", str(tmp_path / "two"), "--listen",
                     f"tcp/127.0.0.1:{port}", "--resume")
    _finish(procs, c2, ws)
    two = read_result(tmp_path / "two")
    assert two["x_sha256"] == one["x_sha256"]

    # stage 2: another problem (other residual scales), warm-started from stage 1's result via the config's x0_from
    cfg2 = _write(tmp_path, "gn2.toml", spread=0.25, x0='x0_from = "one/result.json"')
    c, ws, _ = _run(procs, cfg2, tmp_path / "stage2", 1, "c")
    _finish(procs, c, ws)
    rec = json.loads((tmp_path / "stage2" / "x0.json").read_text())
    assert rec["source"] == str((tmp_path / "one" / "result.json").resolve())
    assert rec["x_sha256"] == one["x_sha256"]
    assert np.load(tmp_path / "stage2" / "x0.npy").tolist() == one["x"]
    assert 'x0_from = "' in (tmp_path / "stage2" / "config.toml").read_text()
    s2 = read_result(tmp_path / "stage2")
    x2, f2 = LsqSphere(LsqConfig(n=12, spread=0.25, weight=5.0)).solution()
    assert s2["success"] and s2["iterations"] > 0 and s2["cost"] == pytest.approx(f2, rel=1e-8)
    np.testing.assert_allclose(s2["x"], x2, atol=1e-6)

    # the same stage from --x0-from on the command line gives the same bits, also when it is
    # killed and resumed with its --config but without repeating --x0-from (the run's start
    # stands); a different --x0-from on resume is refused, naming the key
    gn3 = _write(tmp_path, "gn3.toml", spread=0.25)
    c, ws, port = _run(procs, gn3, tmp_path / "stage2b", 2, "d", "--x0-from", str(tmp_path / "one"))
    _kill_after_checkpoints(procs, c, tmp_path / "stage2b", 1)
    other = procs.start("cd3", "coordinator", "--run-dir", str(tmp_path / "stage2b"), "--listen",
                        f"tcp/127.0.0.1:{port}", "--config", str(gn3), "--resume", "--x0-from",
                        str(tmp_path / "two"))
    assert wait_exit(other, procs=procs) != 0
    assert "conflicting config" in procs.logs() and "x0_from: run has" in procs.logs()
    c2 = procs.start("cd2", "coordinator", "--run-dir", str(tmp_path / "stage2b"), "--listen",
                     f"tcp/127.0.0.1:{port}", "--config", str(gn3), "--resume")
    _finish(procs, c2, ws)
    assert read_result(tmp_path / "stage2b")["x_sha256"] == s2["x_sha256"]


def test_a_stopped_run_extended_on_resume_is_the_longer_run(tmp_path, procs):
    """`--max-iterations 3` stops a run at its iteration 3; `--resume --max-iterations 60` (a
    coordinator with 2 other workers, no --config) takes it on from there to the x_sha256 of a
    run started with 60, records the new limit in the frozen config.toml, and says so."""
    cfg = _write(tmp_path, "gn.toml")
    c, ws, _ = _run(procs, cfg, tmp_path / "straight", 1, "s")
    _finish(procs, c, ws)
    straight = read_result(tmp_path / "straight")
    assert straight["success"] and straight["iterations"] > 3
    run = tmp_path / "ext"
    c, ws, port = _run(procs, cfg, run, 1, "x", "--max-iterations", "3")
    _finish(procs, c, ws)
    short = read_result(run)
    assert short["status"] == "stopped" and short["iterations"] == 3 and not short["success"]
    assert "max_iterations = 3" in (run / "config.toml").read_text()
    c2 = procs.start("cx2", "coordinator", "--run-dir", str(run), "--listen", f"tcp/127.0.0.1:{port}",
                     "--resume", "--max-iterations", "60")
    ws2 = [procs.start(f"wx2{i}", "worker", "--connect", f"tcp/127.0.0.1:{port}", "--id", f"wx2{i}")
           for i in range(2)]
    _finish(procs, c2, ws2)
    longer = read_result(run)
    assert longer["success"] and longer["x_sha256"] == straight["x_sha256"]
    assert longer["iterations"] == straight["iterations"] and longer["evaluations"] == straight["evaluations"]
    assert "max_iterations = 60" in (run / "config.toml").read_text()
    assert "max_iterations 3 -> 60: the run stopped at iteration 3 goes on" in procs.log_of(c2)
    # a restart with a file of a lower limit (a service's original file) keeps the run's 60
    low = tmp_path / "low.toml"
    low.write_text(cfg.read_text().replace("max_iterations = 60", "max_iterations = 3"))
    c3 = procs.start("cx3", "coordinator", "--run-dir", str(run), "--listen", f"tcp/127.0.0.1:{port}",
                     "--resume", "--config", str(low))
    assert wait_exit(c3, procs=procs) == 0, procs.log_of(c3)
    assert "max_iterations = 60" in (run / "config.toml").read_text()
    assert read_result(run)["x_sha256"] == straight["x_sha256"]


def test_x0_from_is_checked(tmp_path, procs):
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros(3))
    c, ws, _ = _run(procs, _write(tmp_path, "b.toml"), tmp_path / "r", 0, "e", "--x0-from", str(bad))
    assert wait_exit(c, procs=procs) != 0
    assert "needs 12" in procs.log_of(c)


@pytest.fixture(scope="module")
def solved_chain(tmp_path_factory):
    """deploy/walking/chain.sh under `gaitopt solve` (one worker) on two small stages and a
    NAME:CONFIG repeat: (base dir, env, command, first call's result, x_sha256 per stage as
    first written). Shared by the script test and the services test (the reference bits)."""
    import os
    import subprocess

    from helpers_proc import REPO
    root = tmp_path_factory.mktemp("chain")
    cdir = root / "stages"
    cdir.mkdir()
    _write(cdir, "s1.toml", spread=0.5)
    _write(cdir, "s2.toml", spread=0.25)
    env = dict(os.environ, CONFIG_DIR=str(cdir), STAGES="s1 s2 again:s2", X0="none")
    base = root / "chain"
    cmd = [str(REPO / "deploy" / "walking" / "chain.sh"), str(base), "--", "--workers", "1", "--quiet"]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    sha = {s: read_result(base / s)["x_sha256"] for s in ("s1", "s2", "again")
           if (base / s / "result.json").exists()}
    return {"base": base, "env": env, "cmd": cmd, "first": out, "sha": sha}


def test_chain_script_runs_skips_and_resumes(solved_chain):
    """deploy/walking/chain.sh on two small stages: runs both (the second warm-started from the
    first), then a second call skips them; a stage with config.toml but no result.json is
    resumed."""
    import shutil
    import subprocess

    base, env, cmd, out = (solved_chain[k] for k in ("base", "env", "cmd", "first"))
    assert out.returncode == 0, out.stderr[-3000:]
    r1, r2 = read_result(base / "s1"), read_result(base / "s2")
    assert r1["success"] and r2["success"]
    assert json.loads((base / "s2" / "x0.json").read_text())["x_sha256"] == r1["x_sha256"]
    # NAME:CONFIG: s2's config once more, in its own run dir, from s2's result
    again = read_result(base / "again")
    assert again["success"] and json.loads((base / "again" / "x0.json").read_text())["x_sha256"] == r2["x_sha256"]
    assert "spread = 0.25" in (base / "again" / "config.toml").read_text()  # s2's problem
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stderr.count("skipped") == 3, out.stderr[-3000:]
    # an interrupted stage: drop its result (the checkpoints stay) and run the chain again
    (base / "s2" / "result.json").unlink()
    shutil.rmtree(base / "s2" / "checkpoints")
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "resuming" in out.stderr, out.stderr[-3000:]
    assert read_result(base / "s2")["x_sha256"] == solved_chain["sha"]["s2"]


def test_chain_as_services_gives_the_same_bits(tmp_path, procs, solved_chain):
    """RUNNER=coordinator: each stage is the coordinator service alone, and one worker service
    (2 processes, started before the chain) serves both stages' runs in turn; the stages end
    with the same x_sha256 as the same chain under `gaitopt solve` (determinism across the
    two ways of running it; solved_chain's first call). A RUNNER that is neither is refused by
    name."""
    import subprocess

    assert solved_chain["first"].returncode == 0, solved_chain["first"].stderr[-3000:]
    script = solved_chain["cmd"][0]
    env = dict(solved_chain["env"], STAGES="s1 s2")
    port = free_port()
    worker = procs.start("wsvc", "worker", "--connect", f"tcp/127.0.0.1:{port}", "--processes", "2",
                         "--id", "svc")
    base = tmp_path / "services"
    out = subprocess.run([script, str(base), "--", "--listen", f"tcp/127.0.0.1:{port}"],
                         env=dict(env, RUNNER="coordinator"), capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:] + procs.logs()
    for s in ("s1", "s2"):
        assert read_result(base / s)["x_sha256"] == solved_chain["sha"][s], s
    log = procs.log_of(worker)
    assert log.count("serving run s1-") >= 1 and log.count("serving run s2-") >= 1, log
    worker.send_signal(signal.SIGTERM)
    assert wait_exit(worker, procs=procs) == 0, procs.logs()
    bad = subprocess.run([script, str(tmp_path / "bad")], env=dict(env, RUNNER="slurm"),
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "RUNNER must be solve or coordinator, got 'slurm'" in bad.stderr


GAIT_TRACKING = """problem = "gait"
[optimizer]
hessian = "gauss_newton"
lm_initial = 1.0
max_iterations = 2
max_step = 0.05
[server]
batch_size = 8
lease_timeout_s = 300.0
[gait]
duration_s = 0.12
nodes = 4
tracking_weight = 1.0
predictive_weight = 0.0
tracking_samples = 3
velocity_constraint_scale = 3.0
"""


def test_gait_tracking_stage_through_workers_equals_serial(tmp_path, procs):
    """A tracking stage with the Gauss-Newton Hessian on the (shortened) gait problem: the
    coordinator and 2 workers (snapshot restarts, residuals over the wire) give bit for bit the
    iterate of a serial loop that re-simulates every point in full."""
    import hashlib

    from coordinator.runconfig import load_run_config, problem_section
    from model.registry import make_problem
    path = tmp_path / "track.toml"
    path.write_text(GAIT_TRACKING)
    c, ws, _ = _run(procs, path, tmp_path / "run", 2, "g")
    _finish(procs, c, ws)
    res = read_result(tmp_path / "run")
    cfg = load_run_config(path)
    prob = make_problem("gait", problem_section(cfg))
    try:
        assert prob.spec.n_res == 3 * 13
        st = opt_run(prob, cfg.optimizer)
    finally:
        prob.close()
    x = st.x
    assert res["iterations"] == st.iteration == 2 and res["evaluations"] == st.evaluations
    assert res["x_sha256"] == hashlib.sha256(np.ascontiguousarray(x, dtype="<f8").tobytes()).hexdigest()
    assert np.any(st.jac_res != 0) and st.res_weight > 0


def opt_run(prob, config, x0=None):
    """The serial ask/tell loop, every point re-simulated in full (the reference for a run)."""
    from coordinator import sqp as opt
    st = opt.init(prob.spec, config, x0)
    while (batch := opt.ask(st)) is not None:
        st = opt.tell(st, [opt.EvalResult.from_evaluation(prob.evaluate(r.point(batch.base_x)))
                           for r in batch.requests])
    return st


GAIT_SHOOTING = """problem = "gait"
[optimizer]
hessian = "gauss_newton"
lm_initial = 1.0
max_iterations = 2
max_step = 0.05
broyden_steps = 1
[server]
batch_size = 8
lease_timeout_s = 300.0
[gait]
duration_s = 0.12
nodes = 4
feasibility_weight = 0.01
predictive_weight = 0.0
velocity_constraint_scale = 3.0
shooting_nodes = [1]
"""


def test_multiple_shooting_stage_from_controls_through_workers_equals_serial(tmp_path, procs):
    """A multiple-shooting feasibility stage (shortened gait, one boundary) warm-started from a
    controls file: the coordinator lifts the controls to the stage's variables (x0.json says
    so), 2 workers evaluate with segment restarts, and the iterate is bit for bit that of a
    serial loop of full evaluations from the same lift; the next single-shooting stage takes
    the controls at the head of its result."""
    import hashlib

    from coordinator.runconfig import load_run_config, problem_section
    from model.multishoot import STATE_SIZE
    from model.registry import make_problem
    path = tmp_path / "ms.toml"
    path.write_text(GAIT_SHOOTING)
    cfg = load_run_config(path)
    prob = make_problem("gait", problem_section(cfg))
    n_controls = prob.n_controls
    controls = np.clip(np.random.default_rng(5).uniform(0.0, 0.3, n_controls), 0.0, 1.0)
    np.save(tmp_path / "controls.npy", controls)
    c, ws, _ = _run(procs, path, tmp_path / "run", 2, "m", "--x0-from", str(tmp_path / "controls.npy"))
    _finish(procs, c, ws)
    res = read_result(tmp_path / "run")
    rec = json.loads((tmp_path / "run" / "x0.json").read_text())
    assert rec["lifted_from_n"] == n_controls
    try:
        x0 = prob.lift(controls)
        assert np.array_equal(np.load(tmp_path / "run" / "x0.npy"), x0)
        st = opt_run(prob, cfg.optimizer, x0)
    finally:
        prob.close()
    assert len(res["x"]) == n_controls + STATE_SIZE
    assert res["iterations"] == st.iteration == 2 and res["evaluations"] == st.evaluations
    assert res["x_sha256"] == hashlib.sha256(np.ascontiguousarray(st.x, dtype="<f8").tobytes()).hexdigest()
    assert not np.array_equal(st.x, x0)  # it moved

    # the single-shooting stage after it starts from the controls at the head of that result
    single = tmp_path / "ss.toml"
    single.write_text(GAIT_SHOOTING.replace("shooting_nodes = [1]\n", "").replace("max_iterations = 2", "max_iterations = 1"))
    c, ws, _ = _run(procs, single, tmp_path / "ss", 1, "n", "--x0-from", str(tmp_path / "run"))
    _finish(procs, c, ws)
    assert np.array_equal(np.load(tmp_path / "ss" / "x0.npy"), np.asarray(res["x"])[:n_controls])
    assert read_result(tmp_path / "ss")["iterations"] == 1
