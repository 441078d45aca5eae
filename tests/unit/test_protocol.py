"""Protocol: every message round-trips bit for bit; malformed bytes are refused with a
ProtocolError naming the message type and field; a real coordinator survives garbage on its
keys and counts it."""
from __future__ import annotations

import dataclasses
import struct

import numpy as np
import pytest

from protocol import codec, keys
from protocol import messages as m
from protocol.codec import ProtocolError

X = np.array([1.0, 4.743, 3.8211, 1.3794])

SAMPLES = [
    m.RunQuery(worker_id="w-1"),
    m.RunInfo(run_id="run-1", problem="hs071", state="waiting"),
    m.BatchQuery(run_id="run-1", batch_id=7, worker_id="w-1"),
    m.BatchAnnounce(run_id="run-1", iteration=3, batch_id=7, phase="gradient", problem="hs071",
                    problem_digest="ab" * 32, problem_config_toml='eval_delay_s = 0.5\nname = "é"\n',
                    base_x=X, n_jobs=5),
    m.LeaseRequest(run_id="run-1", worker_id="w-1", host="node-a", max_jobs=8),
    m.Lease(run_id="run-1", batch_id=7, iteration=3,
            jobs=(m.Job(0, "base"), m.Job(1, "perturb", 2, -1.5e-8),
                  m.Job(2, "point", -1, 0.0, X * 0.5), m.Job(3, "point", x=np.zeros(0)))),
    m.Lease(run_id="run-1", batch_id=7, iteration=3, jobs=()),
    m.NoWork(run_id="run-1", retry_s=0.25, reason="all jobs leased"),
    m.ResultMsg(run_id="run-1", batch_id=7, index=2, worker_id="w-1", cost=17.0140173,
                eq=np.array([1e-300]), ineq=np.array([-2.5]), ok=True, reason="", cpu_s=0.01),
    m.ResultMsg(run_id="run-1", batch_id=7, index=3, worker_id="w-1", cost=0.0,
                eq=np.zeros(0), ineq=np.zeros(0), ok=False, reason="diverged: NaN", cpu_s=0.0),
    m.Ack(run_id="run-1", batch_id=7, index=2, status="accepted"),
    m.ErrorReply(reason="unknown run id 'x'"),
    # version 2: least-squares residuals travel with the result (gait tracking term)
    m.ResultMsg(run_id="run-1", batch_id=7, index=4, worker_id="w-1", cost=1.5,
                eq=np.array([0.25]), ineq=np.zeros(0), ok=True, reason="", cpu_s=0.02,
                res=np.array([-1e-3, 0.5, 7.0])),
]
_R2 = SAMPLES[8]
SAMPLES += [
    # version 6: the worker's floating-point environment digest (model/numerics.py)
    m.LeaseRequest(run_id="run-1", worker_id="w-1", host="node-a", max_jobs=8,
                   numerics="74c2043434a4ddef"),
    m.ResultBatch(run_id="run-1", batch_id=7, worker_id="w-1",
                  results=(_R2, dataclasses.replace(_R2, index=5, ok=False, reason="fell", cost=2.0))),
    m.ResultBatch(run_id="run-1", batch_id=7, worker_id="w-1", results=()),
    m.AckBatch(run_id="run-1", batch_id=7, acks=(m.Ack(run_id="run-1", batch_id=7, index=2, status="accepted"),
                                                 m.Ack(run_id="run-1", batch_id=7, index=5, status="late"))),
    m.ResultBatch(run_id="run-1", batch_id=7, worker_id="w-1", results=(_R2,), next_jobs=8, host="node-a"),
    m.AckBatch(run_id="run-1", batch_id=7, acks=(), lease=SAMPLES[5]),
    m.AckBatch(run_id="run-1", batch_id=7, acks=(), lease=SAMPLES[7]),
    # version 3: residuals and lease tokens together, on single results and inside batches,
    # and a piggybacked lease that carries its token and the worker's identity
    m.ResultBatch(run_id="run-1", batch_id=7, worker_id="w-1",
                  results=(dataclasses.replace(SAMPLES[12], token="0f" * 16),
                           dataclasses.replace(_R2, index=5, token="a1" * 16)), next_jobs=2, host="node-a"),
    m.AckBatch(run_id="run-1", batch_id=7, acks=(m.Ack(run_id="run-1", batch_id=7, index=4, status="accepted"),),
               lease=dataclasses.replace(SAMPLES[5], token="5e" * 16, worker="w-1.0123456789abcdef")),
]


def test_with_lease_splices_an_encoded_lease():
    """The job server appends the next lease's bytes to an AckBatch without re-encoding it;
    the result decodes as the AckBatch carrying that lease."""
    ack = m.AckBatch(run_id="run-1", batch_id=7, acks=(m.Ack(run_id="run-1", batch_id=7, index=2, status="accepted"),))
    for lease in (SAMPLES[5], SAMPLES[7]):
        got = codec.decode(codec.with_lease(codec.encode(ack), codec.encode(lease)))
        assert _same(got, dataclasses.replace(ack, lease=lease))
    with pytest.raises(ProtocolError, match="not an encoded AckBatch without a lease"):
        codec.with_lease(codec.encode(dataclasses.replace(ack, lease=SAMPLES[7])), codec.encode(SAMPLES[7]))
    with pytest.raises(ProtocolError, match="not an encoded Lease or NoWork"):
        codec.with_lease(codec.encode(ack), codec.encode(SAMPLES[0]))
    with pytest.raises(ProtocolError, match="expected Lease, NoWork or None"):
        codec.encode(dataclasses.replace(ack, lease=SAMPLES[0]))


def test_nested_items_are_checked_like_messages():
    """A ResultBatch item is a whole encoded ResultMsg: its own faults are named with the
    item's position; an item of another type is refused on both sides."""
    empty = codec.encode(m.ResultBatch(run_id="run-1", batch_id=7, worker_id="w-1"))
    item = codec.encode(SAMPLES[8])

    head, tail = empty[:-16], empty[-12:]  # results (u32 0) sit before next_jobs (i64) and host (u32 0)

    def batch_of(*raw: bytes) -> bytes:
        return head + struct.pack("<I", len(raw)) + b"".join(struct.pack("<I", len(r)) + r for r in raw) + tail

    assert len(codec.decode(batch_of(item, item)).results) == 2
    with pytest.raises(ProtocolError, match=r"ResultBatch.results\[1\]: ResultMsg: 1 trailing bytes"):
        codec.decode(batch_of(item, item + b"x"))
    with pytest.raises(ProtocolError, match=r"ResultBatch.results\[0\]: .*expected ResultMsg"):
        codec.decode(batch_of(codec.encode(SAMPLES[10])))  # an Ack where a ResultMsg belongs
    with pytest.raises(ProtocolError, match=r"ResultBatch.results\[1\]: truncated"):
        codec.decode(batch_of(item, item)[:len(head) + 4 + 4 + len(item) + 4 + 2])
    with pytest.raises(ProtocolError, match="expected ResultMsg"):
        codec.encode(m.ResultBatch(run_id="r", batch_id=1, worker_id="w",
                                   results=(m.Ack(run_id="r", batch_id=1, index=0, status="x"),)))


def _same(a, b) -> bool:
    """Field-by-field equality, arrays bitwise."""
    if type(a) is not type(b):
        return False
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray) or isinstance(vb, np.ndarray):
            if va is None or vb is None or va.tobytes() != vb.tobytes() or va.shape != vb.shape:
                return False
        elif dataclasses.is_dataclass(va):
            if not _same(va, vb):
                return False
        elif isinstance(va, tuple):
            if len(va) != len(vb) or not all(_same(x, y) for x, y in zip(va, vb)):
                return False
        elif va != vb:
            return False
    return True


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda s: type(s).__name__)
def test_round_trip(msg):
    data = codec.encode(msg)
    back = codec.decode(data)
    assert _same(msg, back), (msg, back)
    assert codec.encode(back) == data


def test_decoded_messages_are_what_their_constructor_builds():
    """decode fills a message's __dict__ instead of calling its __init__ (protocol.codec): that
    is the same object only while every message type's schema names all its fields and no type
    has a __post_init__. Both are held here; the instance dicts are compared whole (nested
    messages included, through their own decode)."""
    for cls, schema in codec.SCHEMA.items():
        names = [f.name for f in dataclasses.fields(cls) if f.name != "VERSION"]
        assert names == [n for n, _ in schema], cls.__name__
        assert not hasattr(cls, "__post_init__"), cls.__name__
        assert cls.__dataclass_params__.frozen, cls.__name__

    def built(msg):  # the message through its constructor, from its own field values
        return type(msg)(**{f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)})

    for msg in SAMPLES:
        back = codec.decode(codec.encode(msg))
        again = built(back)
        assert list(vars(back)) == list(vars(again)), type(msg).__name__
        assert _same(back, again) and back.VERSION == again.VERSION == m.VERSION
        with pytest.raises(dataclasses.FrozenInstanceError):
            back.VERSION = 0
    r = m.answered_by(SAMPLES[8], "w-2.0123456789abcdef")
    assert vars(r) == {**vars(dataclasses.replace(SAMPLES[8], worker_id="w-2.0123456789abcdef"))}
    assert SAMPLES[8].worker_id == "w-1"  # a copy: the original is unchanged


def test_every_message_type_is_sampled():
    assert {type(s) for s in SAMPLES} == set(m.MESSAGE_TYPES) == set(codec.TYPE_IDS)


def test_header_layout_is_explicit():
    data = codec.encode(m.ErrorReply(reason="hi"))
    # magic, version u16 LE, type u8, then u32 length + utf-8
    assert data == b"GOPT" + struct.pack("<HB", m.VERSION, 10) + struct.pack("<I", 2) + b"hi"


def test_result_layout_field_by_field():
    # the module docstring's layout written out by hand for every field code of a ResultMsg
    # (str, int, f64, arr, bool), so a faster encoder or decoder cannot change the wire format
    eq = np.array([1.5, -2.0])
    msg = m.ResultMsg(run_id="r", batch_id=7, index=3, worker_id="w1", cost=2.25, eq=eq,
                      ineq=np.zeros(0), ok=True, reason="", cpu_s=0.5, res=np.array([4.0]), token="t")

    def s(x: str) -> bytes:
        return struct.pack("<I", len(x.encode())) + x.encode()
    want = (b"GOPT" + struct.pack("<HB", m.VERSION, 8) + s("r") + struct.pack("<qq", 7, 3) + s("w1")
            + struct.pack("<d", 2.25) + struct.pack("<I2d", 2, 1.5, -2.0) + struct.pack("<I", 0)
            + b"\x01" + s("") + struct.pack("<d", 0.5) + struct.pack("<Id", 1, 4.0) + s("t"))
    assert codec.encode(msg) == want
    back = codec.decode(want, m.ResultMsg)
    assert (back.run_id, back.batch_id, back.index, back.worker_id, back.cost, back.ok, back.reason,
            back.cpu_s, back.token) == ("r", 7, 3, "w1", 2.25, True, "", 0.5, "t")
    assert back.eq.tolist() == [1.5, -2.0] and back.ineq.shape == (0,) and back.res.tolist() == [4.0]
    assert back.eq.flags.writeable and back.eq.dtype == np.float64


def test_arrays_travel_as_little_endian_float64():
    msg = SAMPLES[3]
    data = codec.encode(msg)
    raw = np.asarray(X, dtype="<f8").tobytes()
    assert struct.pack("<I", 4) + raw in data


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda s: type(s).__name__)
def test_every_truncation_is_refused(msg):
    data = codec.encode(msg)
    for cut in range(len(data)):
        with pytest.raises(ProtocolError, match="truncated"):
            codec.decode(data[:cut])


def test_trailing_bytes_are_refused():
    with pytest.raises(ProtocolError, match=r"Ack: 1 trailing bytes"):
        codec.decode(codec.encode(SAMPLES[10]) + b"\x00")


def test_bad_magic_version_type():
    data = bytearray(codec.encode(SAMPLES[0]))
    with pytest.raises(ProtocolError, match="bad magic"):
        codec.decode(b"XOPT" + bytes(data[4:]))
    bad_version = bytes(data[:4]) + struct.pack("<H", 99) + bytes(data[6:])
    with pytest.raises(ProtocolError, match=r"RunQuery: protocol version 99"):
        codec.decode(bad_version)
    with pytest.raises(ProtocolError, match="unknown message type id 200"):
        codec.decode(bytes(data[:6]) + b"\xc8" + bytes(data[7:]))
    with pytest.raises(ProtocolError, match="got RunQuery, expected LeaseRequest"):
        codec.decode(bytes(data), m.LeaseRequest)
    with pytest.raises(ProtocolError, match="header: truncated"):
        codec.decode(b"GO")


def _patch_f64(data: bytes, old: float, new: float) -> bytes:
    needle = struct.pack("<d", old)
    assert data.count(needle) == 1
    return data.replace(needle, struct.pack("<d", new))


def test_non_finite_numbers_are_refused_naming_the_field():
    res = SAMPLES[8]
    data = codec.encode(res)
    with pytest.raises(ProtocolError, match=r"ResultMsg\.cost: must be finite"):
        codec.decode(_patch_f64(data, 17.0140173, float("nan")))
    with pytest.raises(ProtocolError, match=r"ResultMsg\.ineq: array holds non-finite"):
        codec.decode(_patch_f64(data, -2.5, float("inf")))
    lease = codec.encode(SAMPLES[5])
    with pytest.raises(ProtocolError, match=r"Lease\.jobs\[1\]\.step: must be finite"):
        codec.decode(_patch_f64(lease, -1.5e-8, float("nan")))
    with pytest.raises(ProtocolError, match=r"BatchAnnounce\.base_x: array holds non-finite"):
        codec.decode(_patch_f64(codec.encode(SAMPLES[3]), 4.743, float("-inf")))
    # and the encoder refuses to produce them
    with pytest.raises(ProtocolError, match=r"ResultMsg\.cost: must be finite"):
        codec.encode(dataclasses.replace(res, cost=float("nan")))
    with pytest.raises(ProtocolError, match=r"ResultMsg\.eq: array holds non-finite"):
        codec.encode(dataclasses.replace(res, eq=np.array([np.nan])))


def test_wrong_array_size_is_refused():
    data = codec.encode(SAMPLES[3])
    # claim 5 floats where 4 are sent: base_x swallows n_jobs, then the data runs out
    bad = data.replace(struct.pack("<I", 4) + np.asarray(X, "<f8").tobytes(),
                       struct.pack("<I", 5) + np.asarray(X, "<f8").tobytes())
    with pytest.raises(ProtocolError, match=r"BatchAnnounce\.n_jobs: truncated"):
        codec.decode(bad)
    # claim 3 where 4 are sent: one float too many is left over for the next fields
    bad = data.replace(struct.pack("<I", 4) + np.asarray(X, "<f8").tobytes(),
                       struct.pack("<I", 3) + np.asarray(X, "<f8").tobytes())
    with pytest.raises(ProtocolError, match=r"BatchAnnounce"):
        codec.decode(bad)
    with pytest.raises(ProtocolError, match="expected a 1-D array"):
        codec.encode(dataclasses.replace(SAMPLES[3], base_x=np.zeros((2, 2))))


def test_invalid_enum_bool_and_utf8():
    lease = bytearray(codec.encode(m.Lease("r", 1, 0, (m.Job(0, "base"),))))
    # ... u8 kind | i32 var | f64 step | u8 has_x | token "" (u32) | worker "" (u32)
    kind_at = len(lease) - 1 - 8 - 4 - 1 - 4 - 4
    lease[kind_at] = 9
    with pytest.raises(ProtocolError, match=r"Lease\.jobs\[0\]\.kind: unknown job kind code 9"):
        codec.decode(bytes(lease))
    res = bytearray(codec.encode(SAMPLES[9]))
    # from the end: token "" (u32 0), res (u32 count 0, no values), cpu_s f64, reason (u32 + bytes), ok u8
    ok_at = len(res) - 4 - 4 - 8 - 4 - len(b"diverged: NaN") - 1
    assert res[ok_at] == 0
    res[ok_at] = 2
    with pytest.raises(ProtocolError, match=r"ResultMsg\.ok: bool byte must be 0 or 1"):
        codec.decode(bytes(res))
    bad_utf8 = codec.encode(m.ErrorReply(reason="ab")).replace(b"ab", b"\xff\xfe")
    with pytest.raises(ProtocolError, match=r"ErrorReply\.reason: not valid utf-8"):
        codec.decode(bad_utf8)
    with pytest.raises(ProtocolError, match="unknown job kind 'teleport'"):
        codec.encode(m.Lease("r", 1, 0, (m.Job(0, "teleport"),)))


def test_no_pickle_anywhere_in_protocol():
    import inspect

    import protocol.codec
    import protocol.messages
    for mod in (protocol.codec, protocol.messages):
        assert "pickle" not in inspect.getsource(mod).replace("no pickle", "").replace("(no pickle", "")


def test_keys():
    assert keys.lease("r1") == "gaitopt/r1/lease/anonymous"
    assert keys.lease("r1", "node1.2") == "gaitopt/r1/lease/node1.2"
    assert keys.result("r1", "shared") == "gaitopt/r1/result/shared"
    assert keys.credential_of("gaitopt/r1/result/node1.2") == "node1.2"
    assert keys.credential_of("gaitopt/r1/lease/shared") == "shared"
    for not_one in ("gaitopt/r1/result", "gaitopt/r1/status/x", "gaitopt/r1/result/a$b", "other/r1/lease/x"):
        assert keys.credential_of(not_one) is None
    assert keys.status("r1") == "gaitopt/r1/status"
    assert keys.batch("r1", 12) == "gaitopt/r1/batch/12"
    assert keys.batch_id_of("gaitopt/r1/batch/12") == 12
    assert keys.batch_id_of("gaitopt/r1/batch/x") is None
    assert keys.worker_token("r1", "w.a-1") == "gaitopt/r1/workers/anonymous/w.a-1"
    assert keys.worker_token("r1", "w.a-1", "node1.1") == "gaitopt/r1/workers/node1.1/w.a-1"
    assert keys.worker_of_token("gaitopt/r1/workers/node1.1/w.a-1") == ("node1.1", "w.a-1")
    assert keys.worker_of_token("gaitopt/r1/workers/w.a-1") is None
    assert keys.worker_of_token("gaitopt/r1/status") is None
    bound = keys.bound_identity("node1.1", keys.worker_identity("w1", "ab" * 16))
    assert keys.credential_of_identity(bound) == "node1.1" and keys.name_of_identity(bound) == "w1"
    assert keys.credential_of_identity("w1.0123456789ab") == ""
    for bad in ("a/b", "*", "", "a b", "x" * 129, "a$b"):
        with pytest.raises(ValueError):
            keys.lease(bad)
