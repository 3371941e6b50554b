"""grasp/quality.py: Q_wrench (soft-finger and suction wrench matrices, eq. 17 normalised by the
ideal grasp), Q_align and Q_clear of eq. 16."""

from __future__ import annotations

import numpy as np
import pytest

from binpick_cli.geometry.rotations import random_rotation
from binpick_cli.grasp import quality as q

# box 40 (x) x 60 (y) x 30 (z) mm centred at the origin: the ±x faces at x = ±20 mm
HALF = np.array([0.020, 0.030, 0.015])
SCALE_M = float(np.linalg.norm(HALF))  # half the box diagonal: the torque scale
MU, GAMMA, EDGES = 0.5, 0.1, 8


def _antipodal(y_m: float, z_m: float, mu: float = MU, gamma: float = GAMMA) -> np.ndarray:
    contacts = np.array([[-HALF[0], y_m, z_m], [HALF[0], y_m, z_m]])
    normals = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    return q.wrench_matrix(contacts, normals, np.zeros(3), mu, gamma, EDGES, SCALE_M)


def test_wrench_matrix_shape_and_columns():
    G = _antipodal(0.0, 0.0)
    assert G.shape == (6, 2 * (EDGES + 2))
    # force edges at unit normal force: normal component 1, tangential mu
    f = G[:3, :EDGES]
    assert np.allclose(f[0], 1.0)
    assert np.allclose(np.linalg.norm(f[1:], axis=0), MU)
    # torsion columns: pure moments ±gamma about the normal
    assert np.allclose(G[:, EDGES:EDGES + 2].T, [[0, 0, 0, GAMMA, 0, 0], [0, 0, 0, -GAMMA, 0, 0]])


def test_reference_antipodal_is_the_centred_grasp_and_analytic():
    ref = q.reference_antipodal(MU, GAMMA, EDGES)
    assert ref == pytest.approx(min(np.sqrt(EDGES) * MU, 2 * GAMMA, np.sqrt(2 * EDGES)))
    # contacts at ±torque_scale through the centre reproduce it for any scale
    for scale in (0.01, 0.3):
        c = np.array([[-scale, 0, 0], [scale, 0, 0]])
        G = q.wrench_matrix(c, -c / scale, np.zeros(3), MU, GAMMA, EDGES, scale)
        assert q.q_wrench(G, ref) == pytest.approx(1.0)


def test_centre_grasp_beats_edge_grasp_on_a_box():
    ref = q.reference_antipodal(MU, GAMMA, EDGES)
    centre = q.q_wrench(_antipodal(0.0, 0.0), ref)
    edge = q.q_wrench(_antipodal(0.025, 0.012), ref)
    assert 0 <= edge < centre <= 1
    assert edge < 0.9 * centre


def test_two_contacts_without_torsion_are_degenerate():
    """Documented degeneracy: no force through two points has a moment about the line through them."""
    ref = q.reference_antipodal(MU, GAMMA, EDGES)
    for y, z in ((0.0, 0.0), (0.025, 0.012)):
        G0 = _antipodal(y, z, gamma=0.0)
        assert q.sigma_min(G0) < 1e-9
        assert q.q_wrench(G0, ref) == pytest.approx(0.0, abs=1e-9)
        assert q.q_wrench(_antipodal(y, z, gamma=GAMMA), ref) > 0.1
    with pytest.raises(ValueError, match="G_ref"):
        q.q_wrench(_antipodal(0, 0), q.reference_antipodal(MU, 0.0, EDGES))


def test_three_contacts_need_no_torsion():
    c = np.array([[-HALF[0], 0, 0], [HALF[0], 0.01, 0], [0, HALF[1], 0]])
    n = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, -1.0, 0]])
    assert q.sigma_min(q.wrench_matrix(c, n, np.zeros(3), MU, 0.0, EDGES, SCALE_M)) > 0.05


def test_normal_outside_the_friction_cone_is_not_antipodal():
    """The rule: sigma_min cannot see force closure, so the cone is tested first (rank-grasps
    rejects a contact outside it as not_antipodal); inside, the tilt lowers Q_wrench."""
    from binpick_cli.grasp.surface import friction_cone_ok

    x = np.array([1.0, 0.0, 0.0])
    contacts = np.array([[-HALF[0], 0, 0], [HALF[0], 0, 0]])

    def tilted(deg: float) -> np.ndarray:
        a = np.deg2rad(deg)
        return np.array([[np.cos(a), np.sin(a), 0.0], [-1.0, 0.0, 0.0]])

    def Q(normals: np.ndarray) -> float:
        G = q.wrench_matrix(contacts, normals, np.zeros(3), MU, GAMMA, EDGES, SCALE_M)
        return q.q_wrench(G, q.reference_antipodal(MU, GAMMA, EDGES))

    assert np.all(friction_cone_ok(tilted(20.0), x, MU)) and Q(tilted(20.0)) > 0.5  # atan(0.5) = 26.6°
    assert not np.all(friction_cone_ok(tilted(35.0), x, MU))
    assert Q(tilted(0.0)) == pytest.approx(1.0)


def test_larger_friction_larger_quality():
    sig = [q.sigma_min(_antipodal(0.025, 0.012, mu=mu, gamma=1.0)) for mu in (0.2, 0.4, 0.8)]
    assert sig[0] < sig[1] < sig[2]
    ref = q.reference_antipodal(0.8, 1.0, EDGES)  # one reference for all: the material shows
    Q = [q.q_wrench(_antipodal(0.025, 0.012, mu=mu, gamma=1.0), ref) for mu in (0.2, 0.4, 0.8)]
    assert Q[0] < Q[1] < Q[2]
    # never lower with more friction, also when torsion limits
    sig_t = [q.sigma_min(_antipodal(0.025, 0.012, mu=mu)) for mu in (0.2, 0.4, 0.8)]
    assert sig_t[0] <= sig_t[1] + 1e-12 <= sig_t[2] + 2e-12


def test_quality_in_unit_interval_and_frame_invariant():
    rng = np.random.default_rng(3)
    ref = q.reference_antipodal(MU, GAMMA, EDGES)
    for _ in range(30):
        k = int(rng.integers(1, 5))
        c = rng.normal(size=(k, 3)) * 0.03
        n = rng.normal(size=(k, 3))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        centre = rng.normal(size=3) * 0.01
        G = q.wrench_matrix(c, n, centre, MU, GAMMA, EDGES, SCALE_M)
        Q = q.q_wrench(G, ref)
        assert 0.0 <= Q <= 1.0
        R, t = random_rotation(rng), rng.normal(size=3)
        Gr = q.wrench_matrix(c @ R.T + t, n @ R.T, R @ centre + t, MU, GAMMA, EDGES, SCALE_M)
        assert q.sigma_min(Gr) == pytest.approx(q.sigma_min(G), abs=1e-9)
    assert q.sigma_min(np.ones((6, 5))) == 0.0


def test_suction_centre_beats_off_centre():
    r_cup = 0.01
    ref = q.reference_suction(MU, GAMMA, r_cup / SCALE_M, EDGES)
    down = np.array([0.0, 0.0, -1.0])  # into the box's top face at z = +15 mm

    def Q(x: float, y: float) -> float:
        G = q.suction_wrench_matrix(np.array([x, y, HALF[2]]), down, np.zeros(3), MU, GAMMA, r_cup, EDGES, SCALE_M)
        assert G.shape == (6, EDGES + 7)
        return q.q_wrench(G, ref)

    centre, off = Q(0.0, 0.0), Q(0.015, 0.025)
    assert 0 <= off < centre <= 1
    assert off < 0.9 * centre
    # the reference is the contact right above the centre at the torque scale
    G = q.suction_wrench_matrix(np.array([0, 0, SCALE_M]), down, np.zeros(3), MU, GAMMA, r_cup, EDGES, SCALE_M)
    assert q.q_wrench(G, ref) == pytest.approx(1.0)


def test_q_align():
    down = np.array([0.0, 0.0, 1.0])  # camera looking straight down
    n_up = np.array([0.0, 0.0, -1.0])
    assert q.q_align(down, n_up, down) == pytest.approx(1.0)
    side = np.array([1.0, 0.0, 0.0])
    assert q.q_align(side, n_up, down) <= 0.5
    assert q.q_align(side, n_up, down, w_normal=0.2) <= 0.8
    # along a tilted normal: full normal term, cos of the tilt for the vertical one
    a = np.deg2rad(30)
    n = np.array([np.sin(a), 0.0, -np.cos(a)])
    assert q.q_align(-n, n, down) == pytest.approx(0.5 + 0.5 * np.cos(a))
    # away from the surface: 0
    assert q.q_align(-down, n_up, down) == 0.0
    arr = q.q_align(np.stack([down, side]), n_up, down)
    assert arr.shape == (2,) and arr[0] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="w_normal"):
        q.q_align(down, n_up, down, w_normal=1.5)


def test_q_clear():
    assert q.q_clear(0.005, 0.02) == pytest.approx(0.25)
    assert q.q_clear(0.05, 0.02) == 1.0
    assert q.q_clear(float("inf"), 0.02) == 1.0
    assert q.q_clear(-0.001, 0.02) == 0.0
    assert np.allclose(q.q_clear(np.array([0.0, 0.01, 1.0]), 0.02), [0.0, 0.5, 1.0])
    with pytest.raises(ValueError, match="clear_ref_m"):
        q.q_clear(0.01, 0.0)


@pytest.mark.parametrize("kw, field", [({"friction_mu": -0.1}, "friction_mu"), ({"torsion_gamma": -1.0}, "torsion_gamma"),
                                       ({"cone_edges": 2}, "cone_edges"), ({"torque_scale_m": 0.0}, "torque_scale_m")])
def test_invalid_model_parameters(kw, field):
    args = dict(friction_mu=MU, torsion_gamma=GAMMA, cone_edges=EDGES, torque_scale_m=SCALE_M)
    args.update(kw)
    c = np.array([[-0.02, 0, 0], [0.02, 0, 0]])
    with pytest.raises(ValueError, match=field):
        q.wrench_matrix(c, -c / 0.02, np.zeros(3), **args)


def test_single_vector_paths_equal_the_array_paths():
    """Q_align, Q_clear and the unit vectors take plain-float paths for one grasp: the same
    numbers, bit for bit, as for a batch of one."""
    rng = np.random.default_rng(4)
    for _ in range(200):
        z, n, v = rng.normal(size=(3, 3))
        wn = rng.uniform()
        assert q.q_align(z, n, v, wn) == q.q_align(z[None], n[None], v[None], wn)[0]
        np.testing.assert_array_equal(q._unit(z, "z"), q._unit(z[None], "z")[0])
        d = float(rng.choice([rng.uniform(-0.01, 0.05), np.inf, np.nan]))
        assert q.q_clear(d, 0.02) == q.q_clear(np.array([d]), 0.02)[0]
    with pytest.raises(ValueError, match="non-zero"):
        q.q_align(np.zeros(3), np.ones(3), np.ones(3))


def test_stacked_suction_matrices_and_sigmas_equal_one_at_a_time():
    """k cups in one call, each matrix built from its own cup (checked column by column against
    the model: the pull, friction edges of length mu in the seal plane, their moments, torsion
    and tipping), and σ_min / Q_wrench of a stack those of each matrix."""
    rng = np.random.default_rng(5)
    contacts = rng.normal(scale=0.02, size=(40, 3))
    normals = rng.normal(size=(40, 3))
    normals[0] = [0.95, 0.1, 0.0]  # |n_x| >= 0.9 after normalising: the other helper axis
    centre = np.array([0.001, -0.002, 0.003])
    Gs = q.suction_wrench_matrices(contacts, normals, centre, MU, GAMMA, 0.01, EDGES, SCALE_M)
    assert Gs.shape == (40, 6, EDGES + 7)
    ref = q.reference_suction(MU, GAMMA, 0.01 / SCALE_M, EDGES)
    sig = q.sigma_min(Gs)
    qw = q.q_wrench(Gs, ref)
    for k in range(40):
        Gk = q.suction_wrench_matrix(contacts[k], normals[k], centre, MU, GAMMA, 0.01, EDGES, SCALE_M)
        np.testing.assert_allclose(Gs[k], Gk, rtol=0, atol=1e-15)
        # orthonormal tangents: the cone's edges have length mu and are normal to n
        n = normals[k] / np.linalg.norm(normals[k])
        np.testing.assert_allclose(np.linalg.norm(Gk[:3, 1:EDGES + 1], axis=0), MU, rtol=1e-12)
        np.testing.assert_allclose(n @ Gk[:3, 1:EDGES + 1], 0.0, atol=1e-15)
        np.testing.assert_allclose(Gk[:3, 0], -n, atol=1e-15)
        r = contacts[k] - centre
        np.testing.assert_allclose(Gk[3:, :EDGES + 1], np.cross(r, Gk[:3, :EDGES + 1].T).T / SCALE_M, atol=1e-15)
        extra = Gk[:, EDGES + 1:]
        np.testing.assert_array_equal(extra[:3], 0.0)
        np.testing.assert_allclose(extra[3:, 0], GAMMA * n, atol=1e-15)
        np.testing.assert_allclose(extra[3:, 1], -GAMMA * n, atol=1e-15)
        t1, t2 = extra[3:, 2] * SCALE_M / 0.01, extra[3:, 4] * SCALE_M / 0.01  # b = r_cup / scale
        np.testing.assert_allclose([t1 @ t1, t2 @ t2, t1 @ t2, t1 @ n, t2 @ n], [1, 1, 0, 0, 0], atol=1e-12)
        np.testing.assert_allclose(np.cross(t1, t2), n, atol=1e-12)
        np.testing.assert_allclose(extra[3:, 3], -extra[3:, 2], atol=1e-15)
        assert sig[k] == pytest.approx(q.sigma_min(Gk), abs=1e-14)
        assert qw[k] == pytest.approx(q.q_wrench(Gk, ref), abs=1e-14)
    assert q.sigma_min(np.ones((3, 6, 5))).tolist() == [0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="non-zero"):
        q.suction_wrench_matrices(contacts[:2], np.zeros((2, 3)), centre, MU, GAMMA, 0.01, EDGES, SCALE_M)


def test_stacked_wrench_matrices_equal_one_at_a_time():
    """k two-finger grasps in one call: each matrix that of its own call, and built from its own
    contacts (checked column by column against the model: per contact its cone edges, the unit
    normal plus mu times a unit tangent, their moments, and the two torsion wrenches)."""
    rng = np.random.default_rng(6)
    contacts = rng.normal(scale=0.02, size=(30, 2, 3))
    normals = rng.normal(size=(30, 2, 3))
    normals[0, 0] = [0.95, 0.1, 0.0]
    Gs = q.wrench_matrices(contacts, normals, np.zeros(3), MU, GAMMA, EDGES, SCALE_M)
    assert Gs.shape == (30, 6, 2 * (EDGES + 2))
    for k in range(30):
        Gk = q.wrench_matrix(contacts[k], normals[k], np.zeros(3), MU, GAMMA, EDGES, SCALE_M)
        np.testing.assert_array_equal(Gs[k], Gk)
        for i in range(2):
            n = normals[k, i] / np.linalg.norm(normals[k, i])
            cols = Gk[:, i * (EDGES + 2):(i + 1) * (EDGES + 2)]
            tang = cols[:3, :EDGES] - n[:, None]
            np.testing.assert_allclose(np.linalg.norm(tang, axis=0), MU, rtol=1e-12)
            np.testing.assert_allclose(n @ tang, 0.0, atol=1e-15)
            np.testing.assert_allclose(cols[3:, :EDGES], np.cross(contacts[k, i], cols[:3, :EDGES].T).T / SCALE_M,
                                       atol=1e-15)
            np.testing.assert_allclose(cols[3:, EDGES:], np.stack([n, -n], axis=1) * GAMMA, atol=1e-15)
    assert q.wrench_matrix(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(3), MU, GAMMA, EDGES, SCALE_M).shape == (6, 0)
