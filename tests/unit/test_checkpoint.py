"""Checkpoints (exact round trip, corruption detected and skipped) and the journal; bitwise resume."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import struct

import numpy as np
import pytest

from coordinator import checkpoint as ck
from coordinator import sqp as opt
from coordinator.jobboard import JobBoard
from model.hs071 import HS071


def evaluate(p, batch):
    return [opt.EvalResult.from_evaluation(p.evaluate(r.point(batch.base_x))) for r in batch.requests]


def advance(st, p, batches):
    for _ in range(batches):
        b = opt.ask(st)
        st = opt.tell(st, evaluate(p, b))
    return st


def same_state(a: opt.OptState, b: opt.OptState) -> None:
    import dataclasses
    for f in dataclasses.fields(opt.OptState):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray):
            assert va.dtype == vb.dtype and va.shape == vb.shape and va.tobytes() == vb.tobytes(), f.name
        elif isinstance(va, float):
            assert va.hex() == vb.hex(), f.name
        else:
            assert va == vb, f.name


def test_state_round_trips_bitwise():
    p = HS071()
    st0 = opt.init(p.spec, opt.OptConfig(central=True, line_search_alphas=(1.0, 0.3)))
    st = advance(st0, p, 7)
    for s in (st0, st):  # st0 holds inf figures, st a BFGS matrix, history, multipliers
        back, extra = ck.decode_state(ck.encode_state(s, {"run_id": "r1", "n": 3}))
        same_state(s, back)
        assert extra == {"run_id": "r1", "n": 3}
        assert ck.state_digest(back) == ck.state_digest(s)
        assert opt.ask(back).key() == opt.ask(s).key()


def test_save_keeps_last_k_and_load_latest(tmp_path):
    p = HS071()
    st = opt.init(p.spec)
    paths = []
    for _ in range(5):
        st = advance(st, p, 1)
        paths.append(ck.save_checkpoint(tmp_path, st, {"k": len(paths)}, keep=3))
    assert paths[-1].name == f"ckpt-{st.iteration:06d}-{st.batch_seq:06d}.bin"
    assert ck.list_checkpoints(tmp_path) == paths[::-1][:3]
    assert not any(x.name.startswith(".") for x in (tmp_path / "checkpoints").iterdir())
    got = ck.load_latest(tmp_path)
    assert got.path == paths[-1] and got.extra == {"k": 4} and got.skipped == []
    same_state(got.state, st)


def test_corrupt_checkpoints_are_named_and_skipped(tmp_path):
    p = HS071()
    st = opt.init(p.spec)
    saved = []
    for _ in range(4):
        st = advance(st, p, 1)
        saved.append(ck.save_checkpoint(tmp_path, st, keep=4))
    good, wrong_version, truncated, flipped = saved
    data = bytearray(flipped.read_bytes())
    data[len(data) // 2] ^= 0x01
    flipped.write_bytes(bytes(data))
    truncated.write_bytes(truncated.read_bytes()[:-100])
    # a well-formed file of a future format version (valid checksums)
    raw = wrong_version.read_bytes()
    (hlen,) = struct.unpack("<Q", raw[8:16])
    header = json.loads(raw[16:16 + hlen])
    header["version"] = 99
    wrong_version.write_bytes(ck._pack(header, raw[16 + hlen:-32]))

    for path, check in ((flipped, "checksum mismatch"), (truncated, "checksum mismatch"),
                        (wrong_version, "unsupported version 99")):
        with pytest.raises(ck.CheckpointError) as exc:
            ck.decode_state(path.read_bytes(), str(path))
        assert str(path) in str(exc.value) and check in str(exc.value)
    with pytest.raises(ck.CheckpointError, match="bad magic"):
        ck.decode_state(b"NOTACKPT" + bytes(100), "x.bin")
    with pytest.raises(ck.CheckpointError, match="truncated"):
        ck.decode_state(good.read_bytes()[:20], "x.bin")

    got = ck.load_latest(tmp_path)
    assert got.path == good
    assert [s[0] for s in got.skipped] == [flipped, truncated, wrong_version]
    assert "checksum" in got.skipped[0][1] and "version" in got.skipped[2][1]
    good.write_bytes(b"")
    with pytest.raises(ck.CheckpointError, match="no usable checkpoint") as exc:
        ck.load_latest(tmp_path)
    assert len(exc.value.skipped) == 4 and good.name in str(exc.value)


def test_journal_exact_torn_tail_and_stale_batches(tmp_path):
    j = ck.Journal(tmp_path)
    r1 = opt.EvalResult(cost=0.1 + 0.2, eq=np.array([np.pi, -0.0]), ineq=np.array([1e-310]))
    r2 = opt.EvalResult(cost=0.0, eq=np.zeros(2), ineq=np.zeros(1), ok=False, reason="diverged: t=0.3")
    j.append("keyA", 3, r1)
    j.append("keyA", 0, r2)
    j.close()
    got = ck.Journal(tmp_path).load("keyA")
    assert sorted(got) == [0, 3]
    assert got[3].cost.hex() == r1.cost.hex() and got[3].eq.tobytes() == r1.eq.tobytes()
    assert got[3].ineq.tobytes() == r1.ineq.tobytes()
    assert not got[0].ok and got[0].reason == "diverged: t=0.3"
    assert ck.Journal(tmp_path).load("keyB") == {}  # stale journal never applies
    # a torn last record (crash during write) is ignored, and later appends still work
    with open(j.path, "ab") as fh:
        fh.write(b'{"r":{"i":5,"cost":"0x1.0p+0","eq":"AAAA')
    j2 = ck.Journal(tmp_path)
    assert sorted(j2.load("keyA")) == [0, 3] and "torn" in j2.last_load_report
    j2.append("keyA", 5, r1)
    assert sorted(ck.Journal(tmp_path).load("keyA")) == [0, 3, 5]
    # a new batch key resets the journal
    j2.append("keyB", 1, r1)
    assert ck.Journal(tmp_path).load("keyA") == {}
    assert sorted(ck.Journal(tmp_path).load("keyB")) == [1]


def run_service_like(run_dir, p, cfg, crash_after_tells=None, crash_after_results=0):
    """What the coordinator service does: checkpoint after each tell, journal accepted results.
    With crash_after_tells, it stops (drops everything in memory) after that many tells plus
    ``crash_after_results`` journalled results of the next batch, and returns None."""
    st = opt.init(p.spec, cfg)
    ck.save_checkpoint(run_dir, st)
    journal = ck.Journal(run_dir)
    tells = 0
    while (b := opt.ask(st)) is not None:
        board = JobBoard("r", b.iteration, b.seq, len(b.requests), 30.0)
        key = b.key()
        journal.reset(key)
        res = evaluate(p, b)
        order = list(range(len(res)))[::-1]  # arrival order differs from index order
        board.lease("w", 0.0, len(res))
        for k, i in enumerate(order):
            if crash_after_tells is not None and tells == crash_after_tells and k == crash_after_results:
                journal.close()
                return None
            assert board.complete(i, "w", res[i], 0.0) == "accepted"
            journal.append(key, i, res[i])
        st = opt.tell(st, board.results())
        tells += 1
        ck.save_checkpoint(run_dir, st)
    return st


def resume(run_dir, p):
    got = ck.load_latest(run_dir)
    st = got.state
    journal = ck.Journal(run_dir)
    first = True
    while (b := opt.ask(st)) is not None:
        board = JobBoard("r", b.iteration, b.seq, len(b.requests), 30.0)
        key = b.key()
        if first:
            restored = journal.load(key)
            board.restore_results(restored)
            first = False
            n_restored = len(restored)
        else:
            journal.reset(key)
        res = evaluate(p, b)
        while not board.done():
            for i in board.lease("w2", 0.0, 4):
                board.complete(i, "w2", res[i], 0.0)
                journal.append(key, i, res[i])
        st = opt.tell(st, board.results())
        ck.save_checkpoint(run_dir, st)
    return st, n_restored


@pytest.mark.parametrize("tells,results", [(1, 3), (6, 2), (9, 0)])
def test_resume_from_checkpoint_and_journal_is_bitwise_identical(tmp_path, tells, results):
    p = HS071()
    cfg = opt.OptConfig()
    ref = run_service_like(tmp_path / "a", p, cfg)
    assert ref.status == "converged"
    assert run_service_like(tmp_path / "b", p, cfg, tells, results) is None
    st, n_restored = resume(tmp_path / "b", p)
    assert n_restored == results
    h = lambda s: hashlib.sha256(s.x.tobytes()).hexdigest()
    assert h(st) == h(ref)
    assert ck.state_digest(st) == ck.state_digest(ref)


def test_version_1_checkpoint_is_migrated():
    """A checkpoint written before the adaptive trust radius (format 1, no ``radius``) loads
    with radius = max_step, which is what that code used throughout."""
    import json
    import struct

    from coordinator import checkpoint as ck
    from coordinator import sqp as opt
    from model.hs071 import HS071

    st = opt.init(HS071().spec, opt.OptConfig(max_step=0.3))
    data = ck.encode_state(st)
    (hlen,) = struct.unpack("<Q", data[8:16])
    header = json.loads(data[16:16 + hlen])
    payload = data[16 + hlen:-32]
    header["version"] = 1
    del header["fields"]["radius"]
    old = ck._pack(header, payload)
    back, _ = ck.decode_state(old, "v1.bin")
    assert back.radius == 0.3
    assert ck.state_digest(back) == ck.state_digest(st)
    header["version"] = 9
    with pytest.raises(ck.CheckpointError, match="unsupported version 9"):
        ck.decode_state(ck._pack(header, payload), "v9.bin")


def test_version_6_checkpoint_is_migrated():
    """A checkpoint written before bfgs could take Broyden steps (format 6: no lam_prev_*)
    loads with the anchor's multipliers = lam_*, which is what the BFGS update then used (every
    pair was one step, before the next QP): the run goes on bit for bit."""
    import json
    import struct

    from coordinator import checkpoint as ck
    from coordinator import sqp as opt
    from model.hs071 import HS071
    from test_optimizer import run

    st = run(HS071(), opt.OptConfig(max_iterations=3))
    assert np.any(st.lam_ineq != 0)  # a state with real multipliers, not the zeros of init
    st = dataclasses.replace(st, lam_prev_eq=st.lam_eq, lam_prev_ineq=st.lam_ineq)
    data = ck.encode_state(st)
    (hlen,) = struct.unpack("<Q", data[8:16])
    header = json.loads(data[16:16 + hlen])
    payload = data[16 + hlen:-32]
    header["version"] = 6
    del header["fields"]["lam_prev_eq"], header["fields"]["lam_prev_ineq"]
    back, _ = ck.decode_state(ck._pack(header, payload), "v6.bin")
    assert back.lam_prev_ineq.tobytes() == st.lam_ineq.tobytes()
    assert back.lam_prev_eq.tobytes() == st.lam_eq.tobytes()
    assert ck.state_digest(back) == ck.state_digest(st)


def test_version_2_checkpoint_is_migrated():
    """A checkpoint written before the least-squares residuals (format 2: no n_res, r, jac_res,
    fd_rp, fd_rm, fb_r, lm, and an [optimizer] config without the Gauss-Newton fields) loads as
    a problem without residuals, bit for bit the state the new code builds for it."""
    import json
    import struct

    from coordinator import checkpoint as ck
    from coordinator import sqp as opt
    from model.hs071 import HS071

    st = opt.init(HS071().spec, opt.OptConfig(max_step=0.3))
    data = ck.encode_state(st)
    (hlen,) = struct.unpack("<Q", data[8:16])
    header = json.loads(data[16:16 + hlen])
    payload = data[16 + hlen:-32]
    header["version"] = 2
    for k in ck._V3_FIELDS + ck._V4_FIELDS:
        del header["fields"][k]
    for k in ("hessian", "gn_bfgs_rest", "lm_initial", "lm_min", "lm_max", *ck._V4_CONFIG):
        del header["fields"]["config"]["config"][k]
    back, _ = ck.decode_state(ck._pack(header, payload), "v2.bin")
    assert back.n_res == 0 and back.r.shape == (0,) and back.jac_res.shape == (0, 4)
    old_rule = dataclasses.replace(st, config=dataclasses.replace(st.config, **ck._V4_CONFIG))
    assert ck.state_digest(back) == ck.state_digest(old_rule)
    del header["fields"]["radius"]  # a version 1 file lacks both
    header["version"] = 1
    back1, _ = ck.decode_state(ck._pack(header, payload), "v1.bin")
    assert ck.state_digest(back1) == ck.state_digest(old_rule)


def _as_version_3(state: opt.OptState) -> bytes:
    """The bytes a format-3 program wrote for ``state``: no eq_tol, history_feas, best_feas,
    stall_range, and an [optimizer] config without stall_window, stall_rel_change and
    tol_optimality_rel."""
    data = ck.encode_state(state, {"run_id": "old"})
    (hlen,) = struct.unpack("<Q", data[8:16])
    header = json.loads(data[16:16 + hlen])
    payload = data[16 + hlen:-32]
    header["version"] = 3
    for k in ck._V4_FIELDS:
        del header["fields"][k]
    for k in ("stall_window", "stall_rel_change", "tol_optimality_rel"):
        del header["fields"]["config"]["config"][k]
    return ck._pack(header, payload)


def test_version_3_checkpoint_is_migrated_and_resumes_under_its_old_rule():
    """A format-3 checkpoint (mid-run, with history and a best point) loads with no eq_tol,
    the feasibility ratios of its history rebuilt from the stored max violations, and the new
    stationarity tests off (stall_window 0, tol_optimality_rel 0): the resumed run ends with
    the very bits of a run that never had them."""
    import dataclasses
    p = HS071()
    old_cfg = opt.OptConfig(stall_window=0, line_search_alphas=(1.0, 0.3))
    st = advance(opt.init(p.spec, dataclasses.replace(old_cfg, stall_window=20)), p, 9)
    assert st.history.shape[0] >= 2 and st.have_best
    back, extra = ck.decode_state(_as_version_3(st), "v3.bin")
    assert extra == {"run_id": "old"}
    assert back.config == old_cfg and back.config.stall_window == 0
    assert back.eq_tol.shape == (0,) and np.isnan(back.stall_range)
    np.testing.assert_array_equal(back.history_feas, st.history[:, 2] / old_cfg.tol_feasibility)
    assert back.best_feas == st.best_violation / old_cfg.tol_feasibility
    same_state(back, dataclasses.replace(st, config=old_cfg))  # all other fields bit for bit
    with pytest.raises(ck.CheckpointError, match="incompatible state fields"):
        # a v4 file that lacks a v4 field is corrupt, not migrated
        data = ck.encode_state(st)
        (hlen,) = struct.unpack("<Q", data[8:16])
        header = json.loads(data[16:16 + hlen])
        del header["fields"]["stall_range"]
        ck.decode_state(ck._pack(header, data[16 + hlen:-32]), "v4.bin")
    # resumed to the end: the same x as the run under the old rule throughout
    end_old = advance(opt.init(p.spec, old_cfg), p, 0)
    while opt.ask(end_old) is not None:
        end_old = advance(end_old, p, 1)
    while opt.ask(back) is not None:
        back = advance(back, p, 1)
    assert back.x.tobytes() == end_old.x.tobytes() and back.status == "converged"


def test_eq_tol_and_stall_state_round_trip():
    from test_optimizer import DRIFT_CFG, Drift, run
    st = run(Drift(1e-5, 5e-4), DRIFT_CFG)
    assert st.reason == "stall" and st.eq_tol.shape == (1,)
    back, _ = ck.decode_state(ck.encode_state(st))
    same_state(st, back)
    assert opt.result(back).success
