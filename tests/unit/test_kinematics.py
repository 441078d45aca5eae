"""model.kinematics against hand calculations from GAIT2354_SUMMARY.md's joint table."""
import numpy as np
import pytest

from model import kinematics as K
from model.gait2354 import COORD_INDEX, COORDINATES

HIP_R = np.array([-0.0707, -0.0661, 0.0835])  # summary table, hip_r location in pelvis
ANKLE = np.array([0.0, -0.43, 0.0])
SUBTALAR_R = np.array([-0.04877, -0.04195, 0.00792])
MTP_R = np.array([0.1788, -0.002, 0.00108])
BACK = np.array([-0.1007, 0.0815, 0.0])
Z = np.diag([1.0, 1.0, -1.0])


def q_of(**kw) -> np.ndarray:
    q = np.zeros(23)
    for k, v in kw.items():
        q[COORD_INDEX[k]] = v
    return q


def test_knee_offset_is_spline_at_reference_angle():
    # knot values next to -0.35 rad: tx(-0.349066) = -0.001, ty(-0.349066) = -0.3976
    off = K.knee_offset()
    assert off.shape == (3,) and off[2] == 0.0
    assert off[0] == pytest.approx(-0.001, abs=2e-5)
    assert off[1] == pytest.approx(-0.3976, abs=2e-5)
    assert np.allclose(K.knee_translation(K.KNEE_REF_ANGLE), off, atol=0, rtol=0)
    # the exact knee moves by ~1 cm over walking's range: the simplification is not a no-op
    assert 0.003 < K.knee_hinge_error(0.0) < 0.006
    assert 0.009 < K.knee_hinge_error(-1.2) < 0.014


def test_zero_posture_sums_joint_locations():
    q = q_of(pelvis_ty=0.95)
    fk = K.forward_kinematics(q)
    pel = np.array([0.0, 0.95, 0.0])
    femur = pel + HIP_R
    tibia = femur + K.knee_offset()
    talus = tibia + ANKLE
    calcn = talus + SUBTALAR_R
    toes = calcn + MTP_R
    expect = {"pelvis": pel, "femur_r": femur, "tibia_r": tibia, "talus_r": talus,
              "calcn_r": calcn, "toes_r": toes, "torso": pel + BACK,
              "femur_l": Z @ femur, "toes_l": Z @ toes}
    for name, p in expect.items():
        assert np.allclose(fk[name][1], p, atol=1e-15), name
    for name, (R, _) in fk.items():
        assert np.array_equal(R, np.eye(3)), name
    # sliding knee at q = 0 uses ty(0) ~ -0.3957 instead
    fs = K.forward_kinematics(q, knee="sliding")
    assert fs["tibia_r"][1][1] - femur[1] == pytest.approx(-0.3958, abs=2e-4)


def test_hip_flexion_90_moves_knee_forward_by_femur_length():
    fk0 = K.forward_kinematics(q_of(pelvis_ty=0.95))
    fk = K.forward_kinematics(q_of(pelvis_ty=0.95, hip_flexion_r=np.pi / 2))
    hip = fk["femur_r"][1]
    knee = fk["tibia_r"][1]
    off = K.knee_offset()
    # Rz(90) (ox, oy, 0) = (-oy, ox, 0): forward by 0.3976 m, down by 1 mm
    assert np.allclose(knee - hip, [-off[1], off[0], 0.0], atol=1e-15)
    assert knee[0] - hip[0] == pytest.approx(0.3976, abs=2e-5)
    assert np.allclose(fk["tibia_l"][1], fk0["tibia_l"][1], atol=0)  # other leg untouched


def test_rotation_order_is_zxy_body_fixed():
    # tilt 90 then list 90 (body-fixed): back location (x, y, 0) -> Rx: (x, 0, y) -> Rz: (0, x, y)
    fk = K.forward_kinematics(q_of(pelvis_tilt=np.pi / 2, pelvis_list=np.pi / 2))
    torso = fk["torso"][1]
    assert np.allclose(torso, [0.0, -0.1007, 0.0815], atol=1e-15)
    # the XYZ order (Rx @ Rz) would put it at (-0.0815, 0, -0.1007)
    assert not np.allclose(torso, [-0.0815, 0.0, -0.1007], atol=1e-3)
    # third rotation (Y) acts last, in the twice-rotated frame: local Y there is world Z
    fk2 = K.forward_kinematics(q_of(pelvis_tilt=np.pi / 2, pelvis_list=np.pi / 2, pelvis_rotation=0.7))
    R = fk2["pelvis"][0]
    assert np.allclose(R @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], atol=1e-15)
    # pelvis translation is along ground axes, not rotated
    fk3 = K.forward_kinematics(q_of(pelvis_tilt=1.0, pelvis_tx=0.3, pelvis_ty=0.9, pelvis_tz=-0.2))
    assert np.array_equal(fk3["pelvis"][1], [0.3, 0.9, -0.2])


def mirror_q(q: np.ndarray) -> np.ndarray:
    """Sagittal-plane mirror: swap legs; negate list, rotation, tz, lumbar bending/rotation."""
    m = q.copy()
    for i, n in enumerate(COORDINATES):
        if n.endswith("_r"):
            j = COORD_INDEX[n[:-2] + "_l"]
            m[i], m[j] = q[j], q[i]
    for n in ("pelvis_list", "pelvis_rotation", "pelvis_tz", "lumbar_bending", "lumbar_rotation"):
        m[COORD_INDEX[n]] = -q[COORD_INDEX[n]]
    return m


def test_left_right_mirror_symmetry():
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = rng.uniform(-0.6, 0.6, 23)
        fk, fm = K.forward_kinematics(q), K.forward_kinematics(mirror_q(q))
        for name in K.body_names():
            other = name[:-2] + ("_l" if name.endswith("_r") else "_r") if name[-2:] in ("_r", "_l") else name
            pt = np.array([0.03, -0.05, 0.02])
            a = K.point_in_world(fk, name, pt)
            b = K.point_in_world(fm, other, Z @ pt)
            assert np.allclose(Z @ a, b, atol=1e-14), name
        assert np.allclose(Z @ K.center_of_mass(q), K.center_of_mass(mirror_q(q)), atol=1e-14)


def test_center_of_mass_translates_with_pelvis():
    q = q_of(pelvis_ty=0.95, knee_angle_r=-0.4)
    c0 = K.center_of_mass(q)
    c1 = K.center_of_mass(q + q_of(pelvis_tx=0.5, pelvis_tz=0.1))
    assert np.allclose(c1 - c0, [0.5, 0.0, 0.1], atol=1e-14)
    # standing: COM z = 0 by symmetry, a little behind the hips, ~0.97 m high
    cs = K.center_of_mass(q_of(pelvis_ty=0.95))
    assert cs[2] == pytest.approx(0.0, abs=1e-15)
    assert 0.9 < cs[1] < 1.05 and -0.12 < cs[0] < -0.05


def test_bad_input_is_named():
    with pytest.raises(ValueError, match=r"\(23,\)"):
        K.forward_kinematics(np.zeros(22))
    with pytest.raises(ValueError, match="knee"):
        K.forward_kinematics(np.zeros(23), knee="slide")
    with pytest.raises(KeyError, match="femur_x"):
        K.joint_transform("femur_x", np.zeros(23))


def test_batched_forward_kinematics_equals_joint_by_joint():
    rng = np.random.default_rng(7)
    for knee in ("hinge", "sliding"):
        for _ in range(4):
            q = rng.uniform(-1.5, 1.5, 23)
            a, b = K.forward_kinematics(q, knee), K._forward_kinematics_loop(q, knee)
            for n in K.body_names():
                assert np.allclose(a[n][0], b[n][0], atol=1e-14) and np.allclose(a[n][1], b[n][1], atol=1e-14)
            # and the composition really is joint_transform along the chain
            Rp, pp = a["talus_r"]
            Rj, pj = K.joint_transform("calcn_r", q, knee)
            assert np.allclose(a["calcn_r"][1], Rp @ pj + pp, atol=1e-14)
    # sliding and hinge differ below the knee by the knee centre error
    q = np.zeros(23)
    d = K.forward_kinematics(q, "sliding")["talus_r"][1] - K.forward_kinematics(q)["talus_r"][1]
    assert np.linalg.norm(d) == pytest.approx(K.knee_hinge_error(0.0), abs=1e-15)
