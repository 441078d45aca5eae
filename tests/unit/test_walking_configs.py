"""Every stage config of the walking chain (deploy/walking/*.toml) loads, validates and gives a
problem of the expected shape, and the chain's default stages all exist: a typo in a stage
config would otherwise surface only hours into a chain run."""
import re
from pathlib import Path

import pytest

from coordinator.runconfig import load_run_config, problem_section
from model.registry import problem_spec

WALKING = Path(__file__).resolve().parents[2] / "deploy" / "walking"
CONFIGS = sorted(WALKING.glob("*.toml"))


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_stage_config_loads(path):
    cfg = load_run_config(path)
    spec = problem_spec(cfg.problem, problem_section(cfg))
    section = problem_section(cfg)
    boundaries = len(section.get("shooting_nodes", ()))
    assert spec.n == 810 + 173 * boundaries
    if section.get("feasibility_weight", 0) > 0:
        tracked = (len(section["tracking_coordinates"]) * section.get("tracking_samples", 14)
                   if section.get("tracking_weight", 0) > 0 else 0)
        assert spec.n_res == 90 + 173 * boundaries + tracked and spec.n_eq == 0
    elif section.get("tracking_weight", 0) == 0 and not section.get("terminal_band", 0):
        assert spec.n_eq == 90 + 173 * boundaries


def test_default_chain_stages_exist():
    text = (WALKING / "chain.sh").read_text()
    default = re.search(r'stages="\$\{STAGES:-([^}]*)\}"', text).group(1).split()
    assert default[-1].split(":")[1] == "08r_reset_final"  # it ends on the paper's problem
    for entry in default:
        conf = entry.split(":")[1] if ":" in entry else entry
        assert (WALKING / f"{conf}.toml").is_file(), entry


def test_final_stage_is_the_papers_problem():
    """The chain's last stage changes nothing of the paper's problem but the form of its
    terminal constraints (|c_i| <= band x tolerance, band < 1): no tracking, no residual
    weights, no shooting segments, the paper's cost weights, nodes and duration."""
    from model.configtools import from_mapping
    from model.problem import GaitConfig
    text = (WALKING / "chain.sh").read_text()
    last = re.search(r'stages="\$\{STAGES:-([^}]*)\}"', text).group(1).split()[-1].split(":")[1]
    cfg = load_run_config(WALKING / f"{last}.toml")
    gait = from_mapping(GaitConfig, problem_section(cfg), "final stage [gait]")
    default = GaitConfig()
    for f in GaitConfig.__dataclass_fields__:
        if f != "terminal_band":
            assert getattr(gait, f) == getattr(default, f), f
    assert 0 < gait.terminal_band < 1
    assert default.nodes == 15 and default.duration_s == 0.56 and default.ligament_weight == 0.001


def test_the_broyden_final_stages_change_only_the_optimizer():
    """08g / 08h / 08j / 08m / 08p / 08r differ from 06j_band_final in [optimizer] keys only (Broyden steps, the
    first BFGS scaling, the trust box rule): the problem they solve is the same."""
    base = load_run_config(WALKING / "06j_band_final.toml")
    for name, extra in (("08g_broyden_final", {"broyden_steps", "bfgs_scaling"}),
                        ("08h_broyden10_final", {"broyden_steps", "bfgs_scaling"}),
                        ("08j_keep_final", {"broyden_steps", "bfgs_scaling", "radius_keep"}),
                        ("08m_hold_final", {"broyden_steps", "bfgs_scaling", "radius_keep", "qp_hold_bounds",
                                            "stall_window"}),
                        ("08p_reuse_final", {"broyden_steps", "bfgs_scaling", "radius_keep", "qp_hold_bounds",
                                             "stall_window", "fd_reuse_held"}),
                        ("08r_reset_final", {"broyden_steps", "bfgs_scaling", "radius_keep", "qp_hold_bounds",
                                             "stall_window", "bfgs_reset_below"})):
        cfg = load_run_config(WALKING / f"{name}.toml")
        assert problem_section(cfg) == problem_section(base), name
        assert cfg.problem == base.problem and cfg.seed == base.seed, name
        a, b = vars(base.optimizer), vars(cfg.optimizer)
        assert {k for k in a if a[k] != b[k]} == extra, name
        # a stall window that spans as many gradients as 06j's: 20 x (1 + Broyden steps)
        if name in ("08m_hold_final", "08p_reuse_final", "08r_reset_final"):
            assert b["stall_window"] >= a["stall_window"] * (1 + b["broyden_steps"])


def test_chain_skips_a_retry_of_a_stage_that_succeeded(tmp_path):
    """STAGES="a:s b:s:retry": a finished with success, so b (a retry) is skipped without
    running anything (a plain NAME:CONFIG repeat runs: tests/system/test_stages.py)."""
    import json
    import subprocess
    conf = tmp_path / "conf"
    conf.mkdir()
    (conf / "s.toml").write_text('problem = "hs071"\n')
    base = tmp_path / "runs"
    (base / "a").mkdir(parents=True)
    (base / "a" / "result.json").write_text(json.dumps({"success": True}))
    env = {**__import__("os").environ, "STAGES": "a:s b:s:retry", "CONFIG_DIR": str(conf), "X0": "none"}
    out = subprocess.run(["bash", str(WALKING / "chain.sh"), str(base)], env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "chain: a done" in out.stderr and "chain: b skipped (retry): " in out.stderr
    assert not (base / "b").exists()


def test_chain_says_when_a_stage_ended_without_success(tmp_path):
    """A stage whose result.json says success false (02_polish that missed its target, say) is
    named with its message; one that succeeded is not."""
    import json
    import subprocess
    conf = tmp_path / "conf"
    conf.mkdir()
    (conf / "s.toml").write_text('problem = "hs071"\n')
    base = tmp_path / "runs"
    for name, ok in (("a", False), ("b", True)):
        (base / name).mkdir(parents=True)
        (base / name / "result.json").write_text(json.dumps(
            {"success": ok, "message": f"iteration 16: line search found no acceptable point ({name})"}))
    env = {**__import__("os").environ, "STAGES": "a:s b:s", "CONFIG_DIR": str(conf), "X0": "none"}
    out = subprocess.run(["bash", str(WALKING / "chain.sh"), str(base)], env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert ("chain: a ended without success (iteration 16: line search found no acceptable point "
            "(a)); the chain goes on from its end") in out.stderr, out.stderr
    assert "chain: b ended without success" not in out.stderr, out.stderr


def test_published_result_is_the_chains_default_run():
    """results/walking is what chain.sh's default stages give (issue 8: one documented command
    reproduces it): its ledger names the default stages in order, every one that is not a
    retry and any retry (which runs only after a stage without success), and its frozen run
    config is the config of the stage that ran last as it is now, but for where it started.
    An edit of that stage's config, or of the default list, that the published result did not
    come from fails here. (The earlier stages' frozen configs were not kept with the result.)"""
    import dataclasses
    import json
    text = (WALKING / "chain.sh").read_text()
    default = re.search(r'stages="\$\{STAGES:-([^}]*)\}"', text).group(1).split()
    out = WALKING.parents[1] / "results" / "walking"
    ran = [r["name"] for r in json.loads((out / "ledger.json").read_text())["runs"]]
    expected = iter(default)
    for got in ran:  # the defaults in order; only a retry may be left out
        entry = next(expected)
        while entry.endswith(":retry") and entry.split(":")[0] != got:
            entry = next(expected)
        assert entry.split(":")[0] == got, (got, entry)
    assert all(e.endswith(":retry") for e in expected), "a default stage did not run"
    final = next(e for e in default if e.split(":")[0] == ran[-1])
    conf = final.split(":")[1] if ":" in final else final
    published = load_run_config(out / "config.toml")
    now = load_run_config(WALKING / f"{conf}.toml")
    assert dataclasses.replace(published, x0_from=now.x0_from) == now
    assert published.x0_from.endswith(f"/{ran[-2]}/result.json")


def test_chain_makes_its_guess_on_the_first_stages_model(tmp_path):
    """X0=guess (the default): BASE_DIR/guess.npy is `gaitopt model guess` on the first stage's
    config, so a [gait.contact] table there shapes the starting point too; the default chain's
    first stage (01_track) gives the same bytes as a guess without a config, as it always had."""
    import json
    import subprocess

    from helpers_proc import GAITOPT
    conf = tmp_path / "conf"
    conf.mkdir()
    (conf / "s.toml").write_text('problem = "gait"\n[gait]\n[gait.contact]\nb_max = 200.0\n')
    base = tmp_path / "runs"
    (base / "a").mkdir(parents=True)
    (base / "a" / "result.json").write_text(json.dumps({"success": True}))  # the stage is skipped
    env = {**__import__("os").environ, "STAGES": "a:s", "CONFIG_DIR": str(conf)}
    env.pop("X0", None)
    out = subprocess.run(["bash", str(WALKING / "chain.sh"), str(base)], env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    for name, extra in (("soft", ["--config", str(conf / "s.toml")]), ("default", []),
                        ("track", ["--config", str(WALKING / "01_track.toml")])):
        r = subprocess.run([GAITOPT, "model", "guess", *extra, "--out", str(tmp_path / f"{name}.npy")],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
    made = (base / "guess.npy").read_bytes()
    assert made == (tmp_path / "soft.npy").read_bytes() != (tmp_path / "default.npy").read_bytes()
    assert (tmp_path / "track.npy").read_bytes() == (tmp_path / "default.npy").read_bytes()


def test_chain_checks_each_gait_stages_contact_step(tmp_path):
    """After a gait stage, chain.sh reports the explicit contact step's stability along its x
    (`gaitopt simulate --stability` on the stage's config and result.json, kept in
    stability.json): the published controls on their own model are stable (largest spectral
    radius 1.0000, tests/sim/test_contact_stability.py); with b_max = 530 N s/m they pass an
    unstable step early in the first stance (that test: 1.30 per step at t = 50 ms, predicted and
    measured), and the chain warns, naming the foot, the radius and the time the tool found.
    At b_max = 150 a radius a hair above 1 for a moment is reported with the most a
    perturbation could grow there (well under the warning's 10x). A stage of another problem
    is not checked, nor a multiple-shooting one (its x holds states too), which the chain says."""
    import json
    import subprocess

    import numpy as np
    root = WALKING.parents[1]
    x = np.load(root / "results" / "walking" / "controls.npy").tolist()
    published = (root / "results" / "walking" / "config.toml").read_text()
    conf = tmp_path / "conf"
    conf.mkdir()
    (conf / "s.toml").write_text('problem = "gait"\n')
    base = tmp_path / "runs"
    shooting = published.replace("shooting_nodes = []", "shooting_nodes = [4, 7, 10]", 1)
    assert shooting != published
    for name, extra in (("soft", ""), ("stiff", "\n[gait.contact]\nb_max = 530.0\n"), ("other", None),
                        ("shoot", ""), ("mild", "\n[gait.contact]\nb_max = 150.0\n")):
        (base / name).mkdir(parents=True)
        (base / name / "result.json").write_text(json.dumps({"success": True, "x": x}))
        (base / name / "config.toml").write_text('problem = "hs071"\n' if extra is None else
                                                 (shooting if name == "shoot" else published) + extra)
    env = {**__import__("os").environ, "STAGES": "soft:s stiff:s other:s shoot:s mild:s", "CONFIG_DIR": str(conf),
           "X0": "none"}
    out = subprocess.run(["bash", str(WALKING / "chain.sh"), str(base)], env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "chain: soft: contact step stable along its x (largest spectral radius 1.0000)" in out.stderr, out.stderr
    warn = re.search(r"chain: WARNING: stiff's x passes through an unstable explicit contact step "
                     r"\((\w+) foot: spectral radius ([\d.]+) at t = ([\d.]+) s", out.stderr)
    assert warn, out.stderr
    feet = json.loads((base / "stiff" / "stability.json").read_text())["stability"]["feet"]
    r = feet[warn.group(1)]  # the line says what the tool found for that foot
    assert r["max_growth_per_s"] > 0 and f"{r['max_rho']:.3f}" == warn.group(2) > "1.0", (r, warn.group(0))
    assert f"{r['at_s']:.3f}" == warn.group(3) and r["at_s"] < 0.1, (r, warn.group(0))  # in the first stance
    assert "chain: other:" not in out.stderr and "WARNING: other" not in out.stderr, out.stderr
    for name in ("soft", "stiff"):
        assert json.loads((base / name / "stability.json").read_text())["stability"]["feet"]
    assert not (base / "other" / "stability.json").exists()
    assert "chain: shoot: contact step not checked (a multiple-shooting stage" in out.stderr, out.stderr
    # b_max 150: the left foot's radius is a hair above 1 for a moment (1.0027 at 0.415 s, 3/s:
    # session 12): a perturbation could grow by a few per mille there, no warning
    mild = re.search(r"chain: mild: contact step stable along its x \(largest spectral radius ([\d.]+); "
                     r"briefly above 1 on the (\w+) foot at t = ([\d.]+) s, where a perturbation grows "
                     r"([\d.]+)x at most\)", out.stderr)
    assert mild, out.stderr
    assert 1.0 < float(mild.group(1)) < 1.01 and 1.0 <= float(mild.group(4)) < 1.1, mild.group(0)
    assert "WARNING: mild" not in out.stderr
    again = subprocess.run(["bash", str(WALKING / "chain.sh"), str(base)], env=env,  # kept: not recomputed
                           capture_output=True, text=True, timeout=120)
    assert warn.group(0) in again.stderr
