"""Musculotendon geometry: exact path lengths, central-difference moment arms, and the fitted
polynomial model used in the simulation step (model/geometry.py, model/geometry_fit.py).

Runtime budget: < 30 s (most of it is the regeneration test's 3000 exact path lengths).
"""
import json

import numpy as np
import pytest

from model import geometry, geometry_fit, kinematics
from model.gait2354 import COORD_INDEX as C
from model.gait2354 import MUSCLE_INDEX as M
from model.gait2354 import COORDINATES, MUSCLE_MIRROR, MUSCLES, N_DOF, muscles_json
from model.splines import SimmSpline

NEUTRAL = np.zeros(N_DOF)
NEUTRAL[C["pelvis_ty"]] = 0.95


@pytest.fixture(scope="module")
def fitted():
    return geometry.MuscleGeometry.load()


@pytest.fixture(scope="module")
def fresh():
    """25 fresh postures in the fitted box (seed differs from fit and validation seeds), with
    exact lengths and exact moment arms of the crossed coordinates."""
    Q = geometry_fit.sample_postures(25, 777)
    used = sorted({c for cs in geometry.muscle_coordinates() for c in cs})
    L = np.array([geometry.path_length(q) for q in Q])
    R = np.array([geometry.moment_arms_numeric(q, coords=used) for q in Q])
    Z = np.array([geometry.switching_distance(q) for q in Q])
    return Q, L, R, Z


def _world(fk, body, loc):
    return kinematics.point_in_world(fk, body, loc)


def _hand_length(q, name):
    """Independent length: walk the JSON path points one by one with kinematics.point_in_world."""
    m = next(m for m in muscles_json()["muscles"] if m["name"] == name)
    fk = kinematics.forward_kinematics(q, geometry.MUSCLE_KNEE)
    pts = []
    for p in m["path_points"]:
        if p["type"] == "ConditionalPathPoint":
            lo, hi = p["conditional"]["range"]
            if not lo <= q[C[p["conditional"]["coordinate"]]] <= hi:
                continue
        if p["type"] == "MovingPathPoint":
            loc = [float(SimmSpline.from_json(p["moving"][a]["function"])(q[C[p["moving"][a]["coordinate"]]]))
                   for a in "xyz"]
        else:
            loc = p["location"]
        pts.append(_world(fk, p["body"], loc))
    return sum(np.linalg.norm(b - a) for a, b in zip(pts[:-1], pts[1:]))


@pytest.mark.parametrize("knee", [-0.2, -0.6, -1.6])
def test_exact_length_matches_point_by_point_sum(knee):
    # knee -0.2: grac P2 on, med_gas P2 on; -0.6: grac off, med_gas on; -1.6: rect_fem/vas_int
    # P2/P3 on, med_gas off. Hip 50 deg: iliacus/psoas P3 off.
    q = NEUTRAL.copy()
    q[[C["hip_flexion_r"], C["hip_adduction_r"], C["knee_angle_r"], C["ankle_angle_r"]]] = [0.87, 0.1, knee, 0.2]
    L = geometry.path_length(q)
    for name in ("grac_r", "med_gas_r", "rect_fem_r", "vas_int_r", "iliacus_r", "psoas_r", "sar_r", "soleus_r"):
        assert L[M[name]] == pytest.approx(_hand_length(q, name), abs=1e-12), name


def test_conditional_point_switches_where_the_json_says():
    t = geometry.path_tables()
    q = NEUTRAL.copy()
    k = int(np.flatnonzero((t.point_muscle == M["grac_r"]) & (t.cond >= 0))[0])
    for knee, on in ((-0.43, True), (-0.44, False), (0.17, True), (0.18, False)):
        q[C["knee_angle_r"]] = knee
        assert geometry.path_points_world(q)[1][k] == on, knee


def test_lengths_independent_of_coordinates_not_crossed():
    rng = np.random.default_rng(3)
    q = geometry_fit.sample_postures(1, 5)[0]
    L = geometry.path_length(q)
    for mi in (M["soleus_r"], M["glut_max1_l"], M["ercspn_r"], M["rect_fem_r"]):
        other = [j for j in range(N_DOF) if j not in geometry.muscle_coordinates()[mi]]
        q2 = q.copy()
        q2[other] += rng.uniform(-0.3, 0.3, len(other))
        assert geometry.path_length(q2)[mi] == pytest.approx(L[mi], abs=1e-12)


def test_left_side_mirrors_right_side(fitted):
    legs = ["hip_flexion", "hip_adduction", "hip_rotation", "knee_angle", "ankle_angle", "subtalar_angle"]
    for q in geometry_fit.sample_postures(4, 11):
        for c in legs:
            q[C[c + "_l"]] = q[C[c + "_r"]]
        qm = q.copy()  # mirrored trunk: bending and axial rotation change sign
        qm[[C["lumbar_bending"], C["lumbar_rotation"]]] *= -1.0
        L, Lm = geometry.path_length(q), geometry.path_length(qm)
        np.testing.assert_allclose(Lm[MUSCLE_MIRROR], L, atol=1e-12)
        # the two sides are fitted independently: they agree within both sides' fit errors
        F, Fm = fitted.lengths(q), fitted.lengths(qm)
        tol = np.array([2 * _tol(n, LENGTH_EXC, LENGTH_TOL) for n in MUSCLES])
        assert np.all(np.abs(Fm[MUSCLE_MIRROR] - F) < tol)


def test_moment_arm_signs_at_neutral(fitted):
    r = geometry.moment_arms_numeric(NEUTRAL)
    rf = fitted.evaluate(NEUTRAL)[1]
    ank, kn, hip = C["ankle_angle_r"], C["knee_angle_r"], C["hip_flexion_r"]
    signs = [("soleus_r", ank, -1), ("med_gas_r", ank, -1), ("tib_post_r", ank, -1),
             ("tib_ant_r", ank, +1), ("vas_int_r", kn, +1), ("rect_fem_r", kn, +1),
             ("bifemsh_r", kn, -1), ("bifemlh_r", kn, -1), ("med_gas_r", kn, -1),
             ("iliacus_r", hip, +1), ("psoas_r", hip, +1), ("rect_fem_r", hip, +1),
             ("glut_max1_r", hip, -1), ("glut_max2_r", hip, -1), ("glut_max3_r", hip, -1),
             ("bifemlh_r", hip, -1), ("add_mag2_r", C["hip_adduction_r"], +1),
             ("glut_med2_r", C["hip_adduction_r"], -1),
             ("ercspn_r", C["lumbar_extension"], +1), ("ercspn_l", C["lumbar_extension"], +1),
             ("extobl_r", C["lumbar_extension"], -1)]
    for name, j, s in signs:
        for rr in (r, rf):
            assert np.sign(rr[M[name], j]) == s, (name, COORDINATES[j])
            # left side: same sign on the left coordinate (left axes are mirrored in the JSON)
            cl = COORDINATES[j][:-2] + "_l" if COORDINATES[j].endswith("_r") else COORDINATES[j]
            ml = name[:-2] + "_l" if name.endswith("_r") else name
            assert np.sign(rr[M[ml], C[cl]]) == s, (ml, cl)


def test_moment_arm_magnitudes_at_neutral():
    # Ballpark values near the neutral posture, approximate readings of the literature (the
    # tolerance +-1.5 cm covers the spread between studies, subjects and methods): quadriceps
    # knee extension ~4-5 cm (Delp et al. 1990, IEEE TBME 37:757, the source of these paths);
    # soleus/triceps surae plantarflexion ~4.5-5 cm (Spoor et al. 1990, J Biomech 23:1247);
    # tibialis anterior dorsiflexion ~4 cm (Maganaris 2000, in vivo MRI); hamstrings hip
    # extension ~6 cm (Nemeth & Ohlsen 1985, J Biomech 18:129) and knee flexion ~2-4 cm
    # (Spoor & van Leeuwen 1992, J Biomech 25:201).
    r = geometry.moment_arms_numeric(NEUTRAL, coords=[C["hip_flexion_r"], C["knee_angle_r"], C["ankle_angle_r"]])
    checks = [("vas_int_r", "knee_angle_r", 0.045), ("rect_fem_r", "knee_angle_r", 0.045),
              ("soleus_r", "ankle_angle_r", -0.047), ("tib_ant_r", "ankle_angle_r", 0.04),
              ("bifemlh_r", "hip_flexion_r", -0.06), ("bifemlh_r", "knee_angle_r", -0.03)]
    for name, c, ref in checks:
        assert abs(r[M[name], C[c]] - ref) < 0.015, (name, c, r[M[name], C[c]])


#: Per-muscle tolerances [m] from the validation report (model/data/muscle_geometry.json,
#: "validation", 600 postures in the fitted box): muscles without a conditional point have
#: worst length error <= 0.2 mm and worst moment-arm error <= 2.7 mm (quad_fem_r), so 0.5 mm
#: and 4 mm. Exceptions = muscles whose exact length jumps at a conditional-point switch inside
#: the box (jump: iliacus 5.8, psoas 3.9, rect_fem 1.1, vas_int 0.9, grac 0.4 mm): worst
#: L/r 2.7/16.6, 2.0/13.5, 0.7/6.9, 0.6/6.3, 0.19/3.2 mm, tolerances ~1.5x that.
LENGTH_TOL, ARM_TOL = 0.5e-3, 4.0e-3
LENGTH_EXC = {"iliacus": 4e-3, "psoas": 3e-3, "rect_fem": 1.2e-3, "vas_int": 1.0e-3}
ARM_EXC = {"iliacus": 25e-3, "psoas": 20e-3, "rect_fem": 11e-3, "vas_int": 10e-3, "grac": 5e-3}


def _tol(name, exc, default):
    return exc.get(name[:-2], default)


def test_fit_matches_exact_on_fresh_postures(fitted, fresh):
    Q, L, R, _ = fresh
    for q, l, r in zip(Q, L, R):
        lf, rf = fitted.evaluate(q)
        for mi, name in enumerate(MUSCLES):
            assert abs(lf[mi] - l[mi]) < _tol(name, LENGTH_EXC, LENGTH_TOL), name
            assert np.abs(rf[mi] - r[mi]).max() < _tol(name, ARM_EXC, ARM_TOL), name


def test_fit_outside_switching_zones_is_tight_for_kinked_muscles(fitted, fresh):
    Q, L, R, Z = fresh
    for q, l, z in zip(Q, L, Z):
        lf = fitted.lengths(q)
        for name in ("rect_fem_r", "vas_int_r", "med_gas_r", "grac_l", "med_gas_l"):
            if z[M[name]] >= geometry_fit.SWITCH_ZONE:
                assert abs(lf[M[name]] - l[M[name]]) < 0.6e-3, name


def test_fit_is_tighter_over_the_walking_range(fitted):
    # validation report, walking box: worst L 0.31 mm, worst r 2.7 mm; muscles without a
    # conditional point <= 0.2 mm in length and <= 1.13 mm in moment arm (bifemsh, tfl: the
    # sliding knee's translation splines make knee-crossing paths harder to fit), so 1.5 mm default
    Q = geometry_fit.sample_postures(15, 4242, geometry_fit.walking_box(), arcsine=False)
    used = sorted({c for cs in geometry.muscle_coordinates() for c in cs})
    arm_tol = {"iliacus": 6e-3, "psoas": 2.5e-3, "rect_fem": 3.5e-3, "vas_int": 3e-3, "grac": 2.5e-3,
               "med_gas": 2.5e-3}
    for q in Q:
        lf, rf = fitted.evaluate(q)
        err_l = np.abs(lf - geometry.path_length(q))
        err_r = np.abs(rf - geometry.moment_arms_numeric(q, coords=used)).max(axis=1)
        for mi, name in enumerate(MUSCLES):
            assert err_l[mi] < 0.4e-3, name
            assert err_r[mi] < arm_tol.get(name[:-2], 1.5e-3), name


def test_fitted_moment_arms_are_minus_derivative_of_fitted_length(fitted):
    q = geometry_fit.sample_postures(1, 99)[0]
    _, r = fitted.evaluate(q)
    h = 1e-6
    for j in range(N_DOF):
        qp, qm = q.copy(), q.copy()
        qp[j] += h
        qm[j] -= h
        fd = -(fitted.lengths(qp) - fitted.lengths(qm)) / (2 * h)
        np.testing.assert_allclose(r[:, j], fd, atol=1e-8)
    crossed = np.zeros_like(r, dtype=bool)
    for mi, cs in enumerate(geometry.muscle_coordinates()):
        crossed[mi, list(cs)] = True
    assert np.all(r[~crossed] == 0.0)
    qd = np.random.default_rng(1).normal(size=N_DOF)
    np.testing.assert_allclose(fitted.velocities(q, qd), -(r @ qd))


def test_vectorised_evaluate_matches_plain_polynomial(fitted):
    d = json.loads((geometry_fit.OUTPUT).read_text())
    Q = geometry_fit.sample_postures(5, 123)
    for f, mi in zip(d["fits"], range(len(MUSCLES))):
        A = geometry_fit._design(geometry_fit._normalised(Q, f["coords"]), f["exponents"])
        plain = A @ np.array(f["coefficients"])
        fast = np.array([fitted.lengths(q)[mi] for q in Q])
        np.testing.assert_allclose(fast, plain, rtol=0, atol=1e-12)


def test_json_regenerates_from_its_inputs():
    d = json.loads(geometry_fit.OUTPUT.read_text())
    assert d["inputs_sha256"] == geometry_fit.inputs_sha256()
    assert d["format"] == geometry_fit.FORMAT
    subset = [M["soleus_r"], M["grac_l"], M["ercspn_r"]]
    regen = geometry_fit.fit_all(subset)
    for f, mi in zip(regen, subset):
        stored = d["fits"][mi]
        assert (f["name"], f["coords"], f["degree"], f["exponents"]) == (
            stored["name"], stored["coords"], stored["degree"], stored["exponents"])
        # Same machine: bitwise equal. LAPACK on another CPU may differ in the last bits.
        np.testing.assert_allclose(f["coefficients"], stored["coefficients"], rtol=1e-9, atol=1e-13)
    again = geometry_fit.fit_all(subset[:1])
    assert again[0]["coefficients"] == regen[0]["coefficients"]  # in-process determinism


def test_outside_the_box_lengths_continue_linearly_and_consistently(fitted):
    lo, hi = geometry_fit.fit_box()
    q = geometry_fit.sample_postures(1, 31)[0]
    j = C["hip_flexion_r"]
    # continuity (C1) across the box surface
    qa, qb = q.copy(), q.copy()
    qa[j], qb[j] = hi[j] - 1e-9, hi[j] + 1e-9
    (la, ra), (lb, rb) = fitted.evaluate(qa), fitted.evaluate(qb)
    assert np.abs(la - lb).max() < 1e-8 and np.abs(ra - rb).max() < 1e-7
    # beyond the box: the length is linear in the clamped coordinate, with slope -r(box point)
    qc = q.copy()
    qc[j] = hi[j] + 0.3
    lc, rc = fitted.evaluate(qc)
    np.testing.assert_allclose(lc, lb - rb[:, j] * (0.3 - 1e-9), atol=1e-9)
    np.testing.assert_allclose(rc[:, j], rb[:, j], atol=1e-9)
    # one coordinate outside in each of several blocks: moment arms are exactly -dL/dq
    h = 1e-6

    def arm_error(qo):
        _, r = fitted.evaluate(qo)
        worst = 0.0
        for k in range(N_DOF):
            qp, qm = qo.copy(), qo.copy()
            qp[k] += h
            qm[k] -= h
            worst = max(worst, np.abs(r[:, k] + (fitted.lengths(qp) - fitted.lengths(qm)) / (2 * h)).max())
        return worst

    qo = q.copy()
    qo[[C["knee_angle_l"], C["ankle_angle_r"], C["lumbar_bending"]]] = [-2.0, 0.7, 0.6]
    assert arm_error(qo) < 1e-8
    # two outside in one block (left hip flexion and knee): exact up to L's third-order mixed
    # terms, which are not kept (measured 0.14 mm of moment arm at 15 deg beyond both faces)
    qo[C["hip_flexion_l"]] = 1.3
    assert arm_error(qo) < 5e-4
    # the moment arms stay continuous when a coordinate crosses a face while another one of its
    # block is already outside (they used to jump by ~1 cm there: torque steps that broke
    # finite differences of rollouts)
    qa = q.copy()
    qa[C["knee_angle_l"]] = -2.0
    qb = qa.copy()
    jl = C["hip_flexion_l"]
    qa[jl], qb[jl] = hi[jl] - 1e-9, hi[jl] + 1e-9
    (la, ra), (lb, rb) = fitted.evaluate(qa), fitted.evaluate(qb)
    assert np.abs(la - lb).max() < 1e-8 and np.abs(ra - rb).max() < 1e-7
    # 10 deg beyond the box (every coordinate) the error stays a few mm (measured worst 4.8 mm)
    e = np.deg2rad(10.0)
    hi10 = hi + e
    hi10[[C["knee_angle_r"], C["knee_angle_l"]]] = np.deg2rad(10.0)  # gait2354 knee limit
    for qq in geometry_fit.sample_postures(6, 32, (lo - e, hi10)):
        assert np.abs(fitted.lengths(qq) - geometry.path_length(qq)).max() < 8e-3


def test_in_range_reports_the_fitted_box(fitted):
    assert fitted.in_range(NEUTRAL)
    q = NEUTRAL.copy()
    q[C["knee_angle_l"]] = np.deg2rad(-110.0)
    assert not fitted.in_range(q)
    q = NEUTRAL.copy()
    q[C["pelvis_tx"]] = 3.0  # no muscle crosses the pelvis coordinates
    assert fitted.in_range(q)


def test_bad_input_is_rejected(fitted):
    with pytest.raises(ValueError, match="shape"):
        fitted.evaluate(np.zeros(22))
    with pytest.raises(ValueError, match="shape"):
        geometry.path_length(np.zeros((2, 23)))
