"""protocol/mcap: exact JSON round trip, determinism, truncation tolerance, Foxglove layouts."""
from __future__ import annotations

import math

import pytest
from mcap.reader import make_reader

from model.io import foxglove as fox
from protocol import mcap as mio

TRICKY = [0.1, 1.0 / 3.0, 1e-300, 5e-324, -2.5e17, 123456789.123456789, -0.0, 2.0 ** -40]


def _write(path, n=400, chunk_size=2048):
    with mio.JsonMcapWriter(str(path), chunk_size=chunk_size) as w:
        w.metadata("run", {"git": "abc123", "seed": "7"})
        c = w.channel("/x", "test.X", fox.numbers_schema("test.X", ["v", "w"]))
        for i in range(n):
            w.write(c, i * 1_000_000, {"v": TRICKY[i % len(TRICKY)] * (i + 1), "w": i},
                    sequence=i)


def test_json_floats_round_trip_exactly(tmp_path):
    p = tmp_path / "a.mcap"
    _write(p)
    scan = mio.scan_mcap(str(p))
    assert scan.complete and scan.error == ""
    got = scan.decoded("/x")
    assert len(got) == 400
    for i, m in enumerate(got):
        want = TRICKY[i % len(TRICKY)] * (i + 1)
        assert m["v"] == want and math.copysign(1, m["v"]) == math.copysign(1, want)
    assert scan.metadata_dict("run") == {"git": "abc123", "seed": "7"}
    # the official seeking reader agrees (an independent parse of the summary and chunks)
    with open(p, "rb") as f:
        r = make_reader(f)
        assert r.get_summary().statistics.message_count == 400
        assert [m.log_time for _, _, m in r.iter_messages()] == [i * 1_000_000 for i in range(400)]
    s = mio.summarize(scan)
    assert s["channels"][0]["schema_encoding"] == "jsonschema"
    assert s["channels"][0]["message_encoding"] == "json"


def test_non_finite_become_null(tmp_path):
    p = tmp_path / "n.mcap"
    with mio.JsonMcapWriter(str(p)) as w:
        c = w.channel("/x", "test.X", fox.numbers_schema("test.X", ["v"]))
        w.write(c, 0, {"v": float("nan"), "u": [1.0, float("inf")]})
    assert mio.scan_mcap(str(p)).decoded("/x") == [{"v": None, "u": [1.0, None]}]


def test_writer_is_deterministic(tmp_path):
    _write(tmp_path / "a.mcap")
    _write(tmp_path / "b.mcap")
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_metadata_must_be_strings(tmp_path):
    with mio.JsonMcapWriter(str(tmp_path / "m.mcap")) as w:
        with pytest.raises(TypeError, match="seed"):
            w.metadata("run", {"seed": 7})


def test_not_mcap_is_refused(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world, not mcap")
    with pytest.raises(ValueError, match="not an MCAP"):
        mio.scan_mcap(str(p))


def test_truncation_anywhere_is_reported_and_recovered(tmp_path):
    p = tmp_path / "full.mcap"
    _write(p, n=600, chunk_size=1500)
    data = p.read_bytes()
    full = [m.data for m in mio.scan_mcap(str(p)).messages]
    for frac in (0.05, 0.3, 0.5, 0.77, 0.999):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[:int(len(data) * frac)])
        scan = mio.scan_mcap(str(cut))
        assert not scan.complete and "truncated" in scan.error
        got = [m.data for m in scan.messages]
        assert got == full[:len(got)]  # a prefix, nothing garbled
        if frac >= 0.5:
            assert len(got) > 0
        assert scan.metadata_dict("run") == {"git": "abc123", "seed": "7"}
        fixed = tmp_path / f"fixed{frac}.mcap"
        n = mio.rewrite(scan, str(fixed))
        assert n == len(got)
        again = mio.scan_mcap(str(fixed))
        assert again.complete and [m.data for m in again.messages] == got
        with open(fixed, "rb") as f:
            assert make_reader(f).get_summary().statistics.message_count == n


def test_check_json_finds_errors():
    schema = fox.FRAME_TRANSFORM_SCHEMA
    good = {"timestamp": {"sec": 1, "nsec": 2}, "parent_frame_id": "a", "child_frame_id": "b",
            "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
            "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
    assert mio.check_json(good, schema) == []
    bad = dict(good, rotation={"x": 0.0, "y": 0.0, "z": 0.0})
    assert any("'w'" in e for e in mio.check_json(bad, schema))
    assert mio.check_json(dict(good, timestamp={"sec": -1, "nsec": 0}), schema)
    assert mio.check_json(dict(good, child_frame_id=3), schema)


# Field lists of foxglove/foxglove-sdk schemas/jsonschema/*.json ("required" arrays), copied
# by hand as the independent reference.
FOXGLOVE_REQUIRED = {
    "foxglove.FrameTransform": ["timestamp", "parent_frame_id", "child_frame_id", "translation",
                                "rotation"],
    "foxglove.SceneUpdate": ["deletions", "entities"],
    "foxglove.SceneEntity": ["timestamp", "frame_id", "id", "lifetime", "frame_locked",
                             "metadata", "arrows", "cubes", "spheres", "cylinders", "lines",
                             "triangles", "texts", "models"],
    "foxglove.ArrowPrimitive": ["pose", "shaft_length", "shaft_diameter", "head_length",
                                "head_diameter", "color"],
    "foxglove.SpherePrimitive": ["pose", "size", "color"],
    "foxglove.LinePrimitive": ["type", "pose", "thickness", "scale_invariant", "points",
                               "color", "colors", "indices"],
}


def _by_title(schema, out):
    if isinstance(schema, dict):
        if "title" in schema and "required" in schema:
            out[schema["title"]] = schema
        for v in schema.values():
            _by_title(v, out)
    elif isinstance(schema, list):
        for v in schema:
            _by_title(v, out)
    return out


def test_foxglove_schema_layouts_match_published():
    titled = _by_title(fox.SCENE_UPDATE_SCHEMA, {})
    titled.update(_by_title(fox.FRAME_TRANSFORM_SCHEMA, {}))
    for title, req in FOXGLOVE_REQUIRED.items():
        assert titled[title]["required"] == req, title
    ft = fox.FRAME_TRANSFORM_SCHEMA["properties"]
    assert list(ft["translation"]["properties"]) == ["x", "y", "z"]
    assert list(ft["rotation"]["properties"]) == ["x", "y", "z", "w"]
    assert set(ft["timestamp"]["properties"]) == {"sec", "nsec"}
    line_types = titled["foxglove.LinePrimitive"]["properties"]["type"]["oneOf"]
    assert [(o["title"], o["const"]) for o in line_types] == [
        ("LINE_STRIP", 0), ("LINE_LOOP", 1), ("LINE_LIST", 2)]


def test_unfinished_writer_after_flush_is_readable(tmp_path):
    """A process killed after flush(): every flushed message is readable, file reported."""
    p = tmp_path / "live.mcap"
    w = mio.JsonMcapWriter(str(p), chunk_size=1 << 20)
    w.metadata("run", {"seed": "1"})
    c = w.channel("/x", "test.X", fox.numbers_schema("test.X", ["v"]))
    for i in range(50):
        w.write(c, i, {"v": float(i)}, sequence=i)
    w.flush()
    w.write(c, 99, {"v": 99.0}, sequence=99)  # still in the open chunk: lost on a crash
    snapshot = p.read_bytes()
    w.close()
    (tmp_path / "dead.mcap").write_bytes(snapshot)
    scan = mio.scan_mcap(str(tmp_path / "dead.mcap"))
    assert not scan.complete and "footer" in scan.error
    assert [json_v["v"] for json_v in scan.decoded("/x")] == [float(i) for i in range(50)]
