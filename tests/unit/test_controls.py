"""Control layout, continuity rule and symmetry operators (pure, no physics)."""
import numpy as np
import pytest

from model.controls import ControlLayout, excitation_history, interpolation_table
from model.gait2354 import COORD_INDEX, COORDINATES, MUSCLE_MIRROR, MUSCLES, N_MUSCLES
from model.symmetry import CONSTRAINED_COORDS, constraint_names, mirror_coordinates

LAYOUT = ControlLayout(nodes=15, duration_s=0.56)


def test_paper_counts():
    assert LAYOUT.n == 810  # paper: 54 x 15 - 54 + 54
    assert len(CONSTRAINED_COORDS) == 18
    assert len(constraint_names()) == 90
    assert len(LAYOUT.names()) == 810


def test_split_join_and_continuity_rule():
    rng = np.random.default_rng(1)
    x = rng.uniform(size=810)
    nodes, a0 = LAYOUT.split(x)
    assert nodes.shape == (15, 54)
    # last node of a muscle = first node of its mirror (paper, "Computational Solution")
    for m in range(N_MUSCLES):
        assert nodes[-1, m] == nodes[0, MUSCLE_MIRROR[m]]
    assert np.array_equal(LAYOUT.join(nodes[:-1], a0), x)
    assert x[LAYOUT.excitation_index(3, 5)] == nodes[5, 3]
    assert x[LAYOUT.activation_index(7)] == a0[7]


def test_mirror_controls_swaps_sides():
    rng = np.random.default_rng(2)
    x = rng.uniform(size=810)
    xm = LAYOUT.mirror(x)
    r, l = MUSCLES.index("SOL_r"), MUSCLES.index("SOL_l")
    assert xm[LAYOUT.excitation_index(l, 4)] == x[LAYOUT.excitation_index(r, 4)]
    assert np.array_equal(LAYOUT.mirror(xm), x)


def test_interpolation_hits_nodes_and_is_local():
    dt, n_steps = 0.001, 560
    j, s = interpolation_table(LAYOUT, dt, n_steps)
    rng = np.random.default_rng(3)
    x = rng.uniform(size=810)
    nodes, _ = LAYOUT.split(x)
    u = excitation_history(nodes, j, s)
    t_nodes = LAYOUT.node_times()
    for k in range(14):
        n = int(round(t_nodes[k] / dt))
        assert u[n] == pytest.approx(nodes[k], abs=1e-12)
    # perturbing node k changes u only from t_{k-1} on, bit for bit before
    k, m = 6, 10
    xp = x.copy()
    xp[LAYOUT.excitation_index(m, k)] += 1e-3
    up = excitation_history(LAYOUT.split(xp)[0], j, s)
    first = np.flatnonzero(np.any(up != u, axis=1))[0]
    assert first * dt >= LAYOUT.influence_start(LAYOUT.excitation_index(m, k)) - 1e-12
    assert first * dt <= t_nodes[k - 1] + dt


def test_influence_start():
    assert LAYOUT.influence_start(LAYOUT.excitation_index(0, 0)) == 0.0
    assert LAYOUT.influence_start(LAYOUT.activation_index(0)) == 0.0
    assert LAYOUT.influence_start(LAYOUT.excitation_index(0, 8)) == pytest.approx(0.28)
    with pytest.raises(IndexError):
        LAYOUT.influence_start(810)


def test_coordinate_mirror_signs():
    q = np.arange(1.0, 24.0)
    mq = mirror_coordinates(q)
    assert mq[COORD_INDEX["pelvis_tilt"]] == q[COORD_INDEX["pelvis_tilt"]]
    assert mq[COORD_INDEX["pelvis_list"]] == -q[COORD_INDEX["pelvis_list"]]
    assert mq[COORD_INDEX["pelvis_rotation"]] == -q[COORD_INDEX["pelvis_rotation"]]
    assert mq[COORD_INDEX["lumbar_extension"]] == q[COORD_INDEX["lumbar_extension"]]
    assert mq[COORD_INDEX["lumbar_bending"]] == -q[COORD_INDEX["lumbar_bending"]]
    assert mq[COORD_INDEX["knee_angle_r"]] == q[COORD_INDEX["knee_angle_l"]]
    assert mq[COORD_INDEX["hip_adduction_l"]] == q[COORD_INDEX["hip_adduction_r"]]
    assert "pelvis_tx" not in [COORDINATES[i] for i in CONSTRAINED_COORDS]
