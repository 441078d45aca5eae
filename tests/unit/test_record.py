"""model/io/record: Trajectory -> MCAP -> Trajectory is exact; Foxglove layouts; truncation."""
from __future__ import annotations

import argparse
import json
from dataclasses import fields, replace

import numpy as np
import pytest

from model import gait2354
from model.io import output_cli
from model.io.record import MAP_FROM_WORLD, read_trajectory_mcap, synthetic_half_cycle, write_trajectory_mcap
from protocol import mcap as mio

META = {"git_commit": "0123abcd", "config": '{"dt": 0.001}', "cost": "3.25",
        "constraint_violation": "1e-3"}


@pytest.fixture(scope="module")
def traj():
    return synthetic_half_cycle(n=31)


@pytest.fixture(scope="module")
def recorded(traj, tmp_path_factory):
    p = tmp_path_factory.mktemp("rec") / "run.mcap"
    write_trajectory_mcap(str(p), traj, META, chunk_size=8192)
    return p


def _cli(argv):
    parser = argparse.ArgumentParser()
    output_cli.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def _rot(q):
    """Rotation matrix of a unit quaternion (x, y, z, w), textbook formula."""
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_every_channel_reads_back_exactly(traj, recorded):
    back = read_trajectory_mcap(str(recorded))
    for f in fields(traj):
        a, b = getattr(traj, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert b.dtype == np.float64 and a.shape == b.shape, f.name
            assert np.array_equal(a, b), f.name
        elif f.name != "metadata":
            assert tuple(a) == tuple(b), f.name
    for k, v in {**traj.metadata, **META}.items():
        assert back.metadata[k] == v
    assert back.metadata["model_version"] == gait2354.MODEL_VERSION
    assert back.metadata["samples"] == str(len(traj))


def test_nan_is_kept_as_nan(traj, tmp_path):
    q = traj.q.copy()
    q[3, 7] = np.nan
    p = tmp_path / "nan.mcap"
    write_trajectory_mcap(str(p), replace(traj, q=q), {})
    back = read_trajectory_mcap(str(p))
    assert np.array_equal(back.q, q, equal_nan=True)


def test_schemas_and_messages_are_foxglove_shaped(traj, recorded):
    scan = mio.scan_mcap(str(recorded))
    info = {c["topic"]: c for c in mio.summarize(scan)["channels"]}
    assert info["/tf"]["schema"] == "foxglove.FrameTransform"
    assert info["/scene"]["schema"] == "foxglove.SceneUpdate"
    assert all(c["schema_encoding"] == "jsonschema" and c["message_encoding"] == "json"
               for c in info.values())
    assert info["/tf"]["messages"] == len(traj) * (len(traj.body_names) + 1)
    for topic in info:
        assert info[topic]["messages"] >= len(traj), topic
    schemas = {scan.channels[cid].topic: json.loads(scan.schemas[ch.schema_id].data)
               for cid, ch in scan.channels.items()}
    for m in scan.messages:
        topic = scan.topic_of(m)
        assert mio.check_json(json.loads(m.data), schemas[topic]) == [], topic
        assert m.publish_time == m.log_time
    tfs = scan.decoded("/tf")
    need = {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
    assert all(need <= set(tf) for tf in tfs)
    root = [tf for tf in tfs if tf["child_frame_id"] == "world"]
    assert len(root) == len(traj) and all(tf["parent_frame_id"] == "map" for tf in root)
    # world +Y (up) must become Foxglove's +Z (up); world +X stays forward
    r = _rot([root[0]["rotation"][k] for k in "xyzw"])
    assert np.allclose(r @ [0, 1, 0], [0, 0, 1]) and np.allclose(r @ [1, 0, 0], [1, 0, 0])
    assert tuple(root[0]["rotation"][k] for k in "xyzw") == MAP_FROM_WORLD
    # log time = simulation time in ns, and the Foxglove timestamp says the same
    times = sorted({m.log_time for m in scan.messages_on("/coordinates")})
    assert times == [int(round(t * 1e9)) for t in traj.t]
    assert tfs[-1]["timestamp"] == {"sec": int(times[-1] // 10**9),
                                    "nsec": int(times[-1] % 10**9)}
    ent = scan.decoded("/scene")[5]["entities"]
    assert [e["id"] for e in ent] == ["skeleton", "contacts", "grf"]
    assert len(ent[1]["spheres"]) == 10 and ent[0]["lines"][0]["type"] == 2
    for arrow in ent[2]["arrows"]:  # arrows point along the foot's ground force
        d = _rot([arrow["pose"]["orientation"][k] for k in "xyzw"]) @ [1, 0, 0]
        f = traj.grf[5][[np.linalg.norm(traj.grf[5], axis=1).argmax()]][0]
        if np.allclose(d, f / np.linalg.norm(f)):
            break
    else:
        pytest.fail("no GRF arrow points along the largest foot force")


def test_plot_channels_units(traj, recorded):
    scan = mio.scan_mcap(str(recorded))
    co = scan.decoded("/coordinates")[4]
    for j, n in enumerate(traj.coordinate_names):
        want = np.rad2deg(traj.q[4, j]) if gait2354.ROTATIONAL[j] else traj.q[4, j]
        assert co[n] == want and co["q"][n] == traj.q[4, j] and co["qd"][n] == traj.qd[4, j]
    met = scan.decoded("/metabolics")[4]
    assert met["total"] == float(traj.metabolic_rate[4].sum())
    assert set(scan.decoded("/muscles/force")[0]) == set(gait2354.MUSCLES)
    assert scan.decoded("/grf")[4]["left"]["y"] == traj.grf[4, 1, 1]


def test_deterministic_file(traj, recorded, tmp_path):
    p = tmp_path / "again.mcap"
    write_trajectory_mcap(str(p), traj, META, chunk_size=8192)
    assert p.read_bytes() == recorded.read_bytes()


def test_bad_shape_names_the_field(traj, tmp_path):
    with pytest.raises(ValueError, match="muscle_force"):
        write_trajectory_mcap(str(tmp_path / "x.mcap"),
                              replace(traj, muscle_force=traj.muscle_force[:, :10]), {})
    with pytest.raises(TypeError, match="cost"):
        write_trajectory_mcap(str(tmp_path / "y.mcap"), traj, {"cost": [1, 2]})


def test_truncated_recording_is_reported_then_recovered(traj, recorded, tmp_path, capsys):
    data = recorded.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(len(data) * 0.6)])
    assert _cli(["inspect", str(cut)]) == 1
    err = capsys.readouterr().err
    assert "truncated" in err and "messages readable up to t=" in err
    assert f"mcap recover {cut} -o FIXED.mcap" in err and "gaitopt inspect --recover" in err
    with pytest.raises(ValueError, match="truncated"):
        read_trajectory_mcap(str(cut))
    part = read_trajectory_mcap(str(cut), allow_partial=True)
    assert 0 < len(part) < len(traj)
    assert np.array_equal(part.q, traj.q[:len(part)])
    fixed = tmp_path / "fixed.mcap"
    assert _cli(["inspect", "--recover", str(cut), str(fixed)]) == 0
    assert "recovered" in capsys.readouterr().out
    assert _cli(["inspect", str(fixed)]) == 0
    capsys.readouterr()
    rec = read_trajectory_mcap(str(fixed), allow_partial=True)
    assert len(rec) == len(part) and np.array_equal(rec.muscle_force, part.muscle_force)
    assert _cli(["inspect", "--json", str(recorded)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["complete"] and out["metadata"]["gaitopt"]["git_commit"] == META["git_commit"]
    assert out["start_s"] == 0.0 and out["end_s"] == pytest.approx(traj.t[-1])
