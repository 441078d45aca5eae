"""Profile the coordinator's share of one gradient step: where `opt.tell` spends its time.

    .venv/bin/python -m deploy.profile_tell RUN_DIR [--top N]

Loads RUN_DIR's newest checkpoint, advances it (in-process, serial evaluations) to the next
finite-difference gradient batch, evaluates that batch's perturbations, then runs `opt.tell`
on them under cProfile and prints the wall time and the top N entries by cumulative time. A
finished run is continued past its max_iterations for this (nothing is written). Measured on
the main job's run: 1.16 s per gradient tell, 95 % of it in the QP (issue 9 note).
"""
from __future__ import annotations

import argparse
import cProfile
import dataclasses
import pstats
import time

from coordinator import checkpoint as ck
from coordinator import sqp as opt
from model.configtools import load_toml
from model.registry import make_problem


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--top", type=int, default=15)
    a = ap.parse_args(argv)
    st = ck.load_latest(a.run_dir).state
    # a finished run ended right after accepting its last step: its next phase is a gradient
    phase = opt.Phase.GRADIENT if st.phase == opt.Phase.DONE else st.phase
    st = dataclasses.replace(st, status=opt.Status.RUNNING, phase=phase,
                             config=dataclasses.replace(st.config, max_iterations=st.iteration + 10))
    data = load_toml(f"{a.run_dir}/config.toml")
    problem = make_problem(data.get("problem", st.problem), data.get(st.problem, {}))

    def evaluate(batch):
        return [opt.EvalResult.from_evaluation(problem.evaluate(r.point(batch.base_x)))
                for r in batch.requests]
    batch = opt.ask(st)
    while batch is not None and batch.phase != "gradient":
        st = opt.tell(st, evaluate(batch))
        batch = opt.ask(st)
    if batch is None:
        print("the run has no further gradient batch")
        return 1
    results = evaluate(batch)
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    opt.tell(st, results)
    prof.disable()
    print(f"gradient tell of {len(results)} results: {time.perf_counter() - t0:.3f} s wall")
    pstats.Stats(prof).sort_stats("cumulative").print_stats(a.top)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
