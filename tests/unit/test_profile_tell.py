"""deploy/profile_tell.py on a real (small) run directory: it reaches the next gradient batch
and profiles the tell of it."""
from __future__ import annotations

from coordinator import checkpoint as ck
from coordinator import sqp as opt
from deploy.profile_tell import main
from model.registry import make_problem


def test_profiles_the_next_gradient_tell(tmp_path, capsys):
    p = make_problem("hs071")
    st = opt.init(p.spec, opt.OptConfig(max_iterations=3))
    while (b := opt.ask(st)) is not None:
        st = opt.tell(st, [opt.EvalResult.from_evaluation(p.evaluate(r.point(b.base_x))) for r in b.requests])
    assert st.status != opt.Status.RUNNING  # finished: the tool continues it past max_iterations
    ck.save_checkpoint(tmp_path, st)
    (tmp_path / "config.toml").write_text('problem = "hs071"\n')
    assert main([str(tmp_path), "--top", "40"]) == 0  # the top 12 by cumulative time varies under load
    out = capsys.readouterr().out
    assert f"gradient tell of {p.spec.n} results" in out and "solve_qp" in out
