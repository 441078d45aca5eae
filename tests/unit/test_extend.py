"""Extending a run past max_iterations (sqp.extend; `--resume --max-iterations N`): a run stopped
by the limit and extended takes the steps of a run started with the larger limit, bit for bit,
including across a checkpoint; other states only take the new limit; a stop recorded without
its phase (an older checkpoint) is refused with the reason."""
from __future__ import annotations

import dataclasses
import json
import struct

import pytest

from coordinator import checkpoint as ck
from coordinator import sqp as opt
from model.hs071 import HS071
from model.lsq import LsqConfig, LsqSphere
from test_checkpoint import same_state


def drive(st: opt.OptState, problem, max_batches: int = 3000) -> opt.OptState:
    """Evaluate batches serially until the run ends."""
    for _ in range(max_batches):
        b = opt.ask(st)
        if b is None:
            return st
        st = opt.tell(st, [opt.EvalResult.from_evaluation(problem.evaluate(r.point(b.base_x)))
                           for r in b.requests])
    raise AssertionError("optimizer did not finish")


HS = opt.OptConfig(max_iterations=200, tol_optimality=1e-6, tol_feasibility=1e-8, central=True,
                   fd_step=1e-6)
CASES = {
    "hs071 bfgs": (HS071, HS),
    # a stop can fall inside a stretch of Broyden steps: it must keep the Broyden direction
    "hs071 bfgs + broyden": (HS071, dataclasses.replace(HS, broyden_steps=2)),
    "lsq gauss-newton + broyden": (lambda: LsqSphere(LsqConfig(n=12, spread=0.5, weight=5.0)),
                                   opt.OptConfig(hessian="gauss_newton", max_iterations=60, central=True,
                                                 fd_step=1e-6, tol_feasibility=1e-8, broyden_steps=3)),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_stopped_and_extended_is_the_longer_run_bit_for_bit(case):
    make, cfg = CASES[case]
    p = make()
    straight = drive(opt.init(p.spec, cfg), p)
    assert straight.status == "converged", straight.message
    assert straight.iteration >= 4
    # 0: stopped right after the first gradient (its direction kept); the others after a step
    for k in (0, 1, 2, straight.iteration // 2, straight.iteration - 1):
        stopped = drive(opt.init(p.spec, dataclasses.replace(cfg, max_iterations=k)), p)
        assert stopped.status == "stopped" and stopped.reason == "max_iterations" and stopped.iteration == k
        assert stopped.stopped_phase in ("gradient", "line_search", "restore"), stopped.stopped_phase
        assert not opt.result(stopped).success
        # through a checkpoint, as `--resume --max-iterations` does it
        back, _ = ck.decode_state(ck.encode_state(stopped), "stopped.bin")
        going = opt.extend(back, cfg.max_iterations)
        assert going.status == "running" and going.phase == stopped.stopped_phase and going.stopped_phase == ""
        same_state(drive(going, p), straight)


def test_extend_leaves_other_states_ended_or_running():
    p = HS071()
    done = drive(opt.init(p.spec, HS), p)
    assert done.status == "converged"
    again = opt.extend(done, 500)
    assert again.status == "converged" and again.config.max_iterations == 500 and opt.ask(again) is None
    # a limit not beyond the stop: still stopped (with the new limit recorded)
    stopped = drive(opt.init(p.spec, dataclasses.replace(HS, max_iterations=3)), p)
    same = opt.extend(stopped, 3)
    assert same.status == "stopped" and opt.ask(same) is None
    # a running state takes the lower limit and stops at it
    st = opt.init(p.spec, HS)
    for _ in range(6):
        b = opt.ask(st)
        st = opt.tell(st, [opt.EvalResult.from_evaluation(p.evaluate(r.point(b.base_x))) for r in b.requests])
    lowered = drive(opt.extend(st, st.iteration + 1), p)
    assert lowered.status == "stopped" and lowered.iteration == st.iteration + 1
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="max_iterations must be an integer >= 0"):
            opt.extend(stopped, bad)


def _as_version_7(state: opt.OptState) -> bytes:
    data = ck.encode_state(state)
    (hlen,) = struct.unpack("<Q", data[8:16])
    header = json.loads(data[16:16 + hlen])
    header["version"] = 7
    del header["fields"]["stopped_phase"]
    return ck._pack(header, data[16 + hlen:-32])


def test_version_7_stops_are_migrated_where_the_phase_is_known():
    """Format 7 did not keep the phase: a stop right after an accepted step (every perturbation
    of the next gradient still to do) goes on with that gradient; a stop right after a gradient
    (its direction lost) is refused with the reason, not guessed."""
    p = HS071()
    after_step = drive(opt.init(p.spec, dataclasses.replace(HS, max_iterations=3)), p)
    assert after_step.stopped_phase == "gradient"
    back, _ = ck.decode_state(_as_version_7(after_step), "v7.bin")
    assert back.stopped_phase == "gradient"
    same_state(drive(opt.extend(back, HS.max_iterations), p), drive(opt.init(p.spec, HS), p))
    after_gradient = drive(opt.init(p.spec, dataclasses.replace(HS, max_iterations=0)), p)
    assert after_gradient.stopped_phase == "line_search"
    back, _ = ck.decode_state(_as_version_7(after_gradient), "v7.bin")
    assert back.stopped_phase == ""
    with pytest.raises(ValueError, match="does not record the phase"):
        opt.extend(back, 10)
    running = opt.init(p.spec, HS)
    back, _ = ck.decode_state(_as_version_7(running), "v7.bin")
    assert back.stopped_phase == "" and back.status == "running"
    same_state(back, running)
