"""Musculotendon geometry of the paper's 54 actuators: the exact reference paths
(model/geometry.py), the compiled run-time paths with analytic moment arms (model/paths.py),
and the actuator set built from gait2392 (model/actuators.py).
"""
import numpy as np
import pytest

from model import actuators, geometry, kinematics, paths
from model.gait2354 import COORD_INDEX as C
from model.gait2354 import COORDINATES, MUSCLE_MIRROR, MUSCLES, N_DOF, muscle_table
from model.gait2354 import MUSCLE_INDEX as M
from model.splines import SimmSpline

NEUTRAL = np.zeros(N_DOF)
NEUTRAL[C["pelvis_ty"]] = 0.95


@pytest.fixture(scope="module")
def exact():
    return paths.ExactGeometry()


def _hand_member_length(q, member, blend=0.0):
    """Independent length of one member: walk its JSON path points with point_in_world, with
    OpenSim's hard conditional switch (blend 0)."""
    fk = kinematics.forward_kinematics(q, geometry.MUSCLE_KNEE)
    pts = []
    for p in member.path_points:
        if p["type"] == "ConditionalPathPoint":
            lo, hi = p["conditional"]["range"]
            if not lo <= q[C[p["conditional"]["coordinate"]]] <= hi:
                continue
        if p["type"] == "MovingPathPoint":
            loc = [float(SimmSpline.from_json(p["moving"][a]["function"])(q[C[p["moving"][a]["coordinate"]]]))
                   for a in "xyz"]
        else:
            loc = p["location"]
        pts.append(kinematics.point_in_world(fk, p["body"], loc))
    return sum(np.linalg.norm(b - a) for a, b in zip(pts[:-1], pts[1:]))


@pytest.mark.parametrize("knee", [-0.2, -0.6, -1.6])
def test_reference_length_matches_point_by_point_sum(knee):
    # knee -0.2: grac, semimem, semiten, gas conditional points on; -0.6: grac, semimem off;
    # -1.6: vasti / rect_fem patella points on, gas off. Hip 50 deg: iliacus/psoas P3 off.
    q = NEUTRAL.copy()
    q[[C["hip_flexion_r"], C["hip_adduction_r"], C["knee_angle_r"], C["ankle_angle_r"]]] = [0.87, 0.1, knee, 0.2]
    L = geometry.member_lengths(q, blend=0.0)
    for i, m in enumerate(actuators.members()):
        assert L[i] == pytest.approx(_hand_member_length(q, m), abs=1e-12), (m.muscle, m.part)


def test_parts_of_the_long_toe_muscles_add_up_to_the_whole_path():
    q = geometry.sample_postures(1, 5)[0]
    L = geometry.member_lengths(q)
    by = {(m.muscle, m.part): L[i] for i, m in enumerate(actuators.members())}
    whole = {m["name"]: m for m in actuators.gait2392_json()["muscles"]}
    for name in ("flex_dig_r", "flex_hal_r", "ext_dig_l", "ext_hal_l"):
        full = actuators.Member(0, name, "whole", tuple(whole[name]["path_points"]), (), 0, 0, 0, 0, 1)
        assert by[(name, "hindfoot")] + by[(name, "toes")] == pytest.approx(_hand_member_length(q, full), abs=1e-12)


def test_smoothed_switch_is_continuous_and_equals_opensim_away_from_it():
    t = geometry.path_tables()
    k = int(np.flatnonzero((t.point_muscle == M["ILPSO_r"]) & (t.cond >= 0))[0])
    bound = t.hi[k]  # hip flexion (45 deg) above which iliacus' conditional point leaves the path
    q = NEUTRAL.copy()
    L, hard = [], []
    for dq in np.linspace(-0.02, 0.02, 41):
        q[C["hip_flexion_r"]] = bound + dq
        L.append(geometry.path_length(q)[M["ILPSO_r"]])
        hard.append(geometry.path_length(q, blend=0.0)[M["ILPSO_r"]])
    d_hard, d_smooth = np.abs(np.diff(hard)), np.abs(np.diff(L))
    assert d_hard.max() > 5 * np.median(d_hard)  # OpenSim's path jumps at the bound (0.28 mm here)
    assert d_smooth.max() < 1.1 * np.median(d_smooth)  # smoothed: no step stands out
    assert np.abs(np.diff(d_smooth)).max() < 1e-6
    for off in (-2.0, 2.0):  # beyond the blend the path is OpenSim's, exactly
        q[C["hip_flexion_r"]] = bound + off * geometry.CONDITIONAL_BLEND
        assert geometry.path_length(q)[M["ILPSO_r"]] == pytest.approx(
            geometry.path_length(q, blend=0.0)[M["ILPSO_r"]], abs=1e-15)


def test_lengths_independent_of_coordinates_not_crossed(exact):
    rng = np.random.default_rng(3)
    q = geometry.sample_postures(1, 5)[0]
    L = exact.lengths(q)
    for mi in (M["SOL_r"], M["GMAXL_l"], M["ERCSPN_r"], M["RF_r"], M["FDH_l"]):
        other = [j for j in range(N_DOF) if j not in geometry.muscle_coordinates()[mi]]
        q2 = q.copy()
        q2[other] += rng.uniform(-0.3, 0.3, len(other))
        assert exact.lengths(q2)[mi] == pytest.approx(L[mi], abs=1e-12)


def test_left_side_mirrors_right_side(exact):
    legs = ["hip_flexion", "hip_adduction", "hip_rotation", "knee_angle", "ankle_angle", "subtalar_angle",
            "mtp_angle"]
    for q in geometry.sample_postures(4, 11):
        for c in legs:
            q[C[c + "_l"]] = q[C[c + "_r"]]
        qm = q.copy()  # mirrored trunk: bending and axial rotation change sign
        qm[[C["lumbar_bending"], C["lumbar_rotation"]]] *= -1.0
        np.testing.assert_allclose(exact.lengths(qm)[MUSCLE_MIRROR], exact.lengths(q), atol=1e-12)


#: Accuracy targets of the run-time geometry against the exact reference paths, worst error
#: over a seeded sample (issue "a model the optimizer cannot cheat"): walking range 0.5 mm /
#: 3 mm, full range (ligament torque 50 N m or the model's range) 2 mm / 8 mm. The compiled
#: exact paths reach ~1e-15 m and ~1e-9 m/rad (the central differences' own error).
TARGETS = {"walking": (0.5e-3, 3e-3), "full": (2e-3, 8e-3)}


@pytest.mark.parametrize("box", ["walking", "full"])
def test_run_time_geometry_meets_the_accuracy_targets(exact, box):
    rng_box = geometry.walking_range() if box == "walking" else geometry.full_range()
    len_tol, arm_tol = TARGETS[box]
    used = sorted({c for cs in geometry.muscle_coordinates() for c in cs})
    worst_l = worst_r = 0.0
    for q in geometry.sample_postures(12, 2001 if box == "full" else 1999, rng_box):
        lf, rf = exact.evaluate(q)
        worst_l = max(worst_l, np.abs(lf - geometry.path_length(q)).max())
        worst_r = max(worst_r, np.abs(rf - geometry.moment_arms_numeric(q, coords=used)).max())
    assert worst_l < len_tol and worst_r < arm_tol
    assert worst_l < 1e-12 and worst_r < 1e-7  # in fact exact, to rounding


def test_moment_arms_are_minus_derivative_of_the_run_time_length(exact):
    q = geometry.sample_postures(1, 99)[0]
    # put knee and hip flexion inside conditional blends, where dP/dq terms act
    q[C["knee_angle_r"]] = -0.45
    q[C["hip_flexion_l"]] = 0.80
    _, r = exact.evaluate(q)
    h = 1e-6
    for j in range(N_DOF):
        qp, qm = q.copy(), q.copy()
        qp[j] += h
        qm[j] -= h
        np.testing.assert_allclose(r[:, j], -(exact.lengths(qp) - exact.lengths(qm)) / (2 * h), atol=1e-8)
    qd = np.random.default_rng(1).normal(size=N_DOF)
    np.testing.assert_allclose(exact.velocities(q, qd), -(r @ qd))


def test_kernel_interpreted_equals_compiled(exact):
    q = geometry.sample_postures(1, 17)[0]
    l1, a1 = exact.evaluate_sparse(q)
    l2, a2 = np.zeros(54), np.zeros_like(a1)
    paths.path_kernel.py_func(q, exact.packed, paths.kernel_scratch(exact.tables), l2, a2)
    np.testing.assert_allclose(l2, l1, rtol=0, atol=1e-15)
    np.testing.assert_allclose(a2, a1, rtol=0, atol=1e-14)


def test_paper_actuators_cross_the_joints_the_paper_says(exact):
    r = exact.evaluate(NEUTRAL)[1]
    sub, mtp, ank = C["subtalar_angle_r"], C["mtp_angle_r"], C["ankle_angle_r"]
    # PAPER_MUSCLES.md (OpenSim 4.6, q = 0): peronei -2.86 / -2.73 cm, per_tert -1.98, ext_dig -1.16
    assert r[M["PFEV_r"], sub] < -0.02 and r[M["DFEV_r"], sub] < -0.01  # the evertors evert
    assert r[M["PFIN_r"], sub] > 0.01 and r[M["DFIN_r"], sub] > 0.01  # the invertors invert
    assert r[M["FDH_r"], mtp] < -0.004 and r[M["EDH_r"], mtp] > 0.004  # toe flexor / extensor
    for name in ("FDH_r", "EDH_r"):  # the toes parts cross mtp only
        assert set(geometry.muscle_coordinates()[M[name]]) == {mtp}
    for name in ("PFIN_r", "DFIN_r", "DFEV_r"):  # hindfoot parts: not the toes
        assert mtp not in geometry.muscle_coordinates()[M[name]]
    assert r[M["SOL_r"], ank] < -0.04 and r[M["DFIN_r"], ank] > 0.035
    # the weighted mean of the members' moment arms (per_brev 435 N, per_long 943 N)
    assert r[M["PFEV_r"], sub] == pytest.approx((435 * -0.0286 + 943 * -0.0273) / 1378, abs=1.5e-3)


def test_moment_arm_signs_at_neutral(exact):
    r = exact.evaluate(NEUTRAL)[1]
    ank, kn, hip = C["ankle_angle_r"], C["knee_angle_r"], C["hip_flexion_r"]
    signs = [("SOL_r", ank, -1), ("GAS_r", ank, -1), ("PFIN_r", ank, -1), ("DFIN_r", ank, +1),
             ("VAS_r", kn, +1), ("RF_r", kn, +1), ("BFSH_r", kn, -1), ("HAMS_r", kn, -1), ("GAS_r", kn, -1),
             ("ILPSO_r", hip, +1), ("RF_r", hip, +1), ("GMAXL_r", hip, -1), ("GMAXM_r", hip, -1),
             ("HAMS_r", hip, -1), ("ADLB_r", C["hip_adduction_r"], +1), ("GMEDP_r", C["hip_adduction_r"], -1),
             ("GMEDA_r", C["hip_rotation_r"], +1), ("GMEDP_r", C["hip_rotation_r"], -1),
             ("ERCSPN_r", C["lumbar_extension"], +1), ("EXTOBL_r", C["lumbar_extension"], -1)]
    for name, j, s in signs:
        assert np.sign(r[M[name], j]) == s, (name, COORDINATES[j])
        cl = COORDINATES[j][:-2] + "_l" if COORDINATES[j].endswith("_r") else COORDINATES[j]
        assert np.sign(r[M[name[:-2] + "_l"], C[cl]]) == s, (name, cl)


def test_moment_arm_magnitudes_at_neutral(exact):
    # Ballpark values near the neutral posture (tolerance +-1.5 cm covers the spread between
    # studies): quadriceps knee extension ~4-5 cm (Delp et al. 1990, IEEE TBME 37:757, the
    # source of these paths); soleus plantarflexion ~4.5-5 cm (Spoor et al. 1990, J Biomech
    # 23:1247); tibialis anterior dorsiflexion ~4 cm (Maganaris 2000); hamstrings hip extension
    # ~6 cm (Nemeth & Ohlsen 1985, J Biomech 18:129) and knee flexion ~2-4 cm (Spoor & van
    # Leeuwen 1992, J Biomech 25:201).
    r = exact.evaluate(NEUTRAL)[1]
    checks = [("VAS_r", "knee_angle_r", 0.045), ("RF_r", "knee_angle_r", 0.045), ("SOL_r", "ankle_angle_r", -0.047),
              ("DFIN_r", "ankle_angle_r", 0.04), ("HAMS_r", "hip_flexion_r", -0.06), ("HAMS_r", "knee_angle_r", -0.03)]
    for name, c, ref in checks:
        assert abs(r[M[name], C[c]] - ref) < 0.015, (name, c, r[M[name], C[c]])


def test_lumped_parameters_follow_the_rule():
    t = muscle_table()
    ms = actuators.members()
    for name in ("HAMS_r", "VAS_l", "GMEDA_r"):
        mem = [m for m in ms if m.actuator == M[name]]
        assert t.fmax[M[name]] == pytest.approx(sum(m.fmax for m in mem))
        assert t.lopt[M[name]] == pytest.approx(sum(m.fmax * m.lopt for m in mem) / sum(m.fmax for m in mem))
    assert t.fmax[M["SOL_r"]] == 3549.0 and t.lopt[M["SOL_r"]] == 0.05  # one member: its own values
    # parts: the hindfoot part keeps lopt, the toes part is scaled; both tendons positive
    lopt, lts = actuators.member_fibre_tendon(geometry.member_lengths(np.zeros(N_DOF)))
    for i, m in enumerate(ms):
        assert lts[i] > 0
        if m.part == "hindfoot":
            assert lopt[i] == m.lopt and lts[i] < m.lts
        if m.part == "toes":
            assert 0.1 * m.lopt < lopt[i] < 0.25 * m.lopt


def test_actuator_names_and_order():
    assert len(MUSCLES) == 54 and MUSCLES[0] == "ILPSO_r" and MUSCLES[24] == "ILPSO_l"
    assert MUSCLES[-6:] == ("ERCSPN_r", "ERCSPN_l", "EXTOBL_r", "EXTOBL_l", "INTOBL_r", "INTOBL_l")
    used = {m.muscle[:-2] for m in actuators.members()}
    assert used.isdisjoint(actuators.LEFT_OUT)
    assert len(used) == 92 // 2 - len(actuators.LEFT_OUT) - 3 + 3  # 43 per leg - 2 left out + 3 trunk


def test_full_range_is_where_the_ligaments_reach_50_nm():
    from model import ligaments
    from model.gait2354 import bodies_json
    model_range = {c["name"]: c["range"] for b in bodies_json()["bodies"] for c in b["joint"]["coordinates"]}
    lo, hi = geometry.full_range()
    for k, i in enumerate(ligaments.LIGAMENT_COORDS):
        for bound, side in ((lo[i], "lo"), (hi[i], "hi")):
            q17 = np.zeros(17)
            q17[k] = bound
            t = abs(ligaments.ligament_torques(q17, np.zeros(17))[k])
            name = ligaments.LIGAMENT_NAMES[k]
            clipped = np.min(np.abs(bound - np.array(model_range[name]))) < 1e-12
            assert clipped or t == pytest.approx(50.0, rel=0.05), (name, side, t)
    assert np.rad2deg(hi[C["subtalar_angle_r"]]) == pytest.approx(36.6, abs=0.1)


def test_bad_input_is_rejected(exact):
    with pytest.raises(ValueError, match="shape"):
        exact.evaluate(np.zeros(22))
    with pytest.raises(ValueError, match="shape"):
        geometry.path_length(np.zeros((2, 23)))
