"""Grasp quality terms of paper 002 §3.3: S(g) = α1·Q_wrench + α2·Q_align + α3·Q_clear (eq. 16),
each term in [0, 1].

Q_wrench (eq. 17) is the smallest singular value of the grasp wrench matrix G (6, M), whose
columns are the unit wrenches the contacts can apply to the part, normalised by the same value of
the ideal grasp of the same contact model, so that scores compare across objects and grippers:

    Q_wrench = clip(σ_min(G) / σ_min(G_ideal), 0, 1).

A wrench is [f; τ / torque_scale_m] with τ = (c − centre) × f about the part's centre (any frame,
the same for every argument: σ_min is invariant under a rotation of the frame), so forces (per unit
contact force) and torques (per unit force and torque_scale_m of lever) share one unit; the caller
picks torque_scale_m as the part's characteristic radius (e.g. half its bounding-box diagonal).

σ_min only says how evenly G spans the six wrench directions; it does not test force closure (a
column and its negative give the same singular values), so a two-finger grasp whose contact normals
lie outside the friction cones scores like one whose normals lie inside. That test is
surface.friction_cone_ok, applied first (rank-grasps rejects such a grasp as `not_antipodal`: the
jaws would slide).

Q_align rewards an approach along the surface normal and along gravity; Q_clear the distance to the
nearest obstacle.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from binpick_cli.geometry import transforms


def _unit(v: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    if v.shape == (3,):  # the common case, at a tenth of the cost
        return np.array(_unit3(v, name))
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(~np.isfinite(n)) or np.any(n <= 0):
        raise ValueError(f"{name}: expected non-zero finite vectors")
    return v / n


def _unit3(v: np.ndarray, name: str) -> tuple[float, float, float]:
    """_unit of one vector (3,) as floats (np.linalg.norm's arithmetic: sqrt of the sum of squares in order)."""
    a, b, c = (float(x) for x in v)
    n = math.sqrt(a * a + b * b + c * c)
    if not (math.isfinite(n) and n > 0):
        raise ValueError(f"{name}: expected non-zero finite vectors")
    return a / n, b / n, c / n


def _tangent_bases(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit tangents t1, t2 (..., 3) with (t1, t2, n) right-handed, for unit normals n (..., 3):
    t1 from the x axis (the y axis for normals within 26 degrees of x) made orthogonal to n."""
    a = np.where((np.abs(n[..., 0]) < 0.9)[..., None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    t1 = a - np.sum(a * n, axis=-1, keepdims=True) * n
    t1 /= np.sqrt(np.sum(t1 * t1, axis=-1, keepdims=True))
    return t1, transforms.cross(n, t1)


def _check_model(friction_mu: float, torsion_gamma: float, cone_edges: int, torque_scale_m: float | None = None) -> None:
    if not (np.isfinite(friction_mu) and friction_mu >= 0):
        raise ValueError("friction_mu: expected a friction coefficient >= 0")
    if not (np.isfinite(torsion_gamma) and torsion_gamma >= 0):
        raise ValueError("torsion_gamma: expected a torsional friction coefficient >= 0")
    if int(cone_edges) != cone_edges or cone_edges < 3:
        raise ValueError("cone_edges: expected an integer >= 3")
    if torque_scale_m is not None and not (np.isfinite(torque_scale_m) and torque_scale_m > 0):
        raise ValueError("torque_scale_m: expected a length > 0 in metres")


@functools.lru_cache(maxsize=16)
def _cos_sin(cone_edges: int) -> tuple[np.ndarray, np.ndarray]:
    """cos θ_k, sin θ_k (cone_edges, 1) of θ_k = 2πk / cone_edges (read-only)."""
    a = 2 * np.pi * np.arange(cone_edges) / cone_edges
    c, s = np.cos(a)[:, None], np.sin(a)[:, None]
    c.flags.writeable = s.flags.writeable = False
    return c, s


def wrench_matrix(contacts_m: np.ndarray, normals: np.ndarray, centre_m: np.ndarray, friction_mu: float,
                  torsion_gamma: float, cone_edges: int, torque_scale_m: float) -> np.ndarray:
    """Grasp wrench matrix G (6, n·(cone_edges + 2)) of n soft-finger point contacts.

    contacts_m (n,3) and centre_m (3,) in one frame, metres; normals (n,3) unit, pointing INTO the
    object (the direction a finger pushes). Soft-finger contact model (Mason & Salisbury; Murray,
    Li & Sastry 1994 §5.2), linearised, per unit normal force:
    - cone_edges force edges f_k = n + μ·(cos θ_k t1 + sin θ_k t2), θ_k = 2πk/cone_edges, each as
      the wrench [f_k; (c − centre) × f_k / torque_scale_m] (normal component 1: the columns are
      per unit grip force, so a larger μ widens the cone and never shrinks G);
    - two torsional-friction wrenches [0; ±γ·n] about the contact normal, γ = torsion_gamma the
      largest torsional moment per unit normal force in units of torque_scale_m (for a circular
      patch of radius a, γ ≈ (2/3)·μ·a / torque_scale_m).
    Without torsion (γ = 0) two point contacts can never resist a torque about the line through
    them (every force column has zero moment about it), so σ_min(G) = 0 for any two-contact grasp.
    """
    c = np.asarray(contacts_m, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    if len(c) != len(n):
        raise ValueError(f"normals: expected one per contact ({len(c)}), got {len(n)}")
    return wrench_matrices(c[None], n[None], centre_m, friction_mu, torsion_gamma, cone_edges, torque_scale_m)[0]


def wrench_matrices(contacts_m: np.ndarray, normals: np.ndarray, centre_m: np.ndarray, friction_mu: float,
                    torsion_gamma: float, cone_edges: int, torque_scale_m: float) -> np.ndarray:
    """wrench_matrix of k grasps with n contacts each on the same part at once: contacts_m,
    normals (k,n,3) -> (k, 6, n·(cone_edges + 2))."""
    _check_model(friction_mu, torsion_gamma, cone_edges, torque_scale_m)
    c = np.asarray(contacts_m, dtype=np.float64)
    nv = np.asarray(normals, dtype=np.float64)
    if c.ndim != 3 or c.shape[-1] != 3 or nv.shape != c.shape:
        raise ValueError(f"contacts_m, normals: expected (k, n, 3) arrays of one shape, got {c.shape}, {nv.shape}")
    k, nc = c.shape[:2]
    n = _unit(nv, "normals") if nv.size else nv
    t1, t2 = _tangent_bases(n)  # the cone's edges lie about each normal in its tangent plane
    m = int(cone_edges)
    cs, sn = _cos_sin(m)
    W = np.zeros((k, nc, m + 2, 6))  # per contact: its m force edges, then the two torsion wrenches
    W[:, :, :m, :3] = n[:, :, None] + friction_mu * (cs * t1[:, :, None] + sn * t2[:, :, None])
    r = c - np.asarray(centre_m, dtype=np.float64).reshape(3)
    W[:, :, :m, 3:] = transforms.cross(r[:, :, None], W[:, :, :m, :3]) / torque_scale_m
    W[:, :, m, 3:] = n * torsion_gamma
    W[:, :, m + 1, 3:] = -n * torsion_gamma
    return np.swapaxes(W.reshape(k, nc * (m + 2), 6), 1, 2)


def suction_wrench_matrix(contact_m: np.ndarray, normal_into: np.ndarray, centre_m: np.ndarray, friction_mu: float,
                          torsion_gamma: float, cup_radius_m: float, cone_edges: int, torque_scale_m: float
                          ) -> np.ndarray:
    """Wrench matrix G (6, cone_edges + 7) of one suction cup on the part.

    A linear simplification of the suction contact model of Dex-Net 3.0 (Mahler et al., "Dex-Net
    3.0: Computing Robust Vacuum Suction Grasp Targets in Point Clouds using a New Analytic Model
    and Deep Learning", ICRA 2018), per unit vacuum force V, with n = normal_into (3,) unit and
    t1, t2 the seal plane's tangents, r = contact_m − centre_m:
    - vacuum pull: [−n; r × (−n) / torque_scale_m] (towards the cup; the sign does not change σ);
    - friction in the seal plane: cone_edges edges μ·t_k (|f_t| <= μ·V), with their moment r × f;
    - torsion about the normal: [0; ±γ·n] (γ = torsion_gamma in units of torque_scale_m; Dex-Net's
      ring of radius r_cup gives γ = μ·r_cup / torque_scale_m);
    - bending about t1 and t2: [0; ±(cup_radius_m / torque_scale_m)·t_i] (the pull over the cup
      resists tipping until the lip lifts, a moment of about r_cup·V; Dex-Net bounds it by the
      cup's elastic limit π·r_cup·κ instead).
    """
    return suction_wrench_matrices(np.asarray(contact_m, np.float64).reshape(1, 3),
                                   np.asarray(normal_into, np.float64).reshape(1, 3), centre_m, friction_mu,
                                   torsion_gamma, cup_radius_m, cone_edges, torque_scale_m)[0]


def suction_wrench_matrices(contacts_m: np.ndarray, normals_into: np.ndarray, centre_m: np.ndarray,
                            friction_mu: float, torsion_gamma: float, cup_radius_m: float, cone_edges: int,
                            torque_scale_m: float) -> np.ndarray:
    """suction_wrench_matrix of k cups on the same part at once: contacts_m, normals_into (k,3)
    -> (k, 6, cone_edges + 7)."""
    _check_model(friction_mu, torsion_gamma, cone_edges, torque_scale_m)
    if not (np.isfinite(cup_radius_m) and cup_radius_m > 0):
        raise ValueError("cup_radius_m: expected a radius > 0 in metres")
    n = np.asarray(normals_into, dtype=np.float64).reshape(-1, 3)
    n = _unit(n, "normal_into") if len(n) else n
    r = np.asarray(contacts_m, dtype=np.float64).reshape(-1, 3) - np.asarray(centre_m, dtype=np.float64).reshape(3)
    t1, t2 = _tangent_bases(n)
    m = int(cone_edges)
    c, s = _cos_sin(m)
    W = np.zeros((len(n), m + 7, 6))  # one wrench a row: the vacuum pull, the friction edges, the six moments
    W[:, 0, :3] = -n
    W[:, 1:m + 1, :3] = friction_mu * (c * t1[:, None] + s * t2[:, None])
    W[:, :m + 1, 3:] = transforms.cross(r[:, None], W[:, :m + 1, :3]) / torque_scale_m
    b = cup_radius_m / torque_scale_m
    W[:, m + 1:, 3:] = np.stack((torsion_gamma * n, -torsion_gamma * n, b * t1, -b * t1, b * t2, -b * t2), axis=1)
    return np.swapaxes(W, 1, 2)


def sigma_min(G: np.ndarray) -> float | np.ndarray:
    """Smallest singular value of a wrench matrix G (6, M) (eq. 17), or of each of a stack
    (k, 6, M) (an array (k,)); 0 when M < 6 (rank < 6)."""
    G = np.asarray(G, dtype=np.float64)
    if G.ndim not in (2, 3) or G.shape[-2] != 6:
        raise ValueError(f"G: expected a (6, M) wrench matrix or a stack of them, got shape {G.shape}")
    if G.shape[-1] < 6:
        return 0.0 if G.ndim == 2 else np.zeros(len(G))
    sv = np.linalg.svd(G, compute_uv=False)[..., -1]
    return float(sv) if G.ndim == 2 else sv


def q_wrench(G: np.ndarray, G_ref: np.ndarray | float) -> float | np.ndarray:
    """Q_wrench = clip(σ_min(G) / σ_min(G_ref), 0, 1): G (6, M), or a stack (k, 6, M) (an array
    (k,)); G_ref a reference wrench matrix or its σ_min (a float, e.g. from
    `reference_antipodal` / `reference_suction`). ValueError when the reference is degenerate
    (σ_min ~ 0, e.g. two contacts with torsion_gamma = 0)."""
    ref = sigma_min(G_ref) if np.ndim(G_ref) == 2 else float(G_ref)
    if not (np.isfinite(ref) and ref > 1e-9):  # a rank-deficient reference is 0 up to round-off
        raise ValueError("G_ref: expected a reference with σ_min > 0 (torsion_gamma > 0 for two contacts)")
    q = np.clip(sigma_min(G) / ref, 0.0, 1.0)
    return float(q) if np.ndim(q) == 0 else q


@functools.lru_cache(maxsize=64)  # one value per (μ, γ, edges): every candidate of an object asks for it
def reference_antipodal(friction_mu: float, torsion_gamma: float, cone_edges: int) -> float:
    """σ_min of the ideal two-finger grasp of the `wrench_matrix` model: contacts at ±torque_scale_m
    along x through the centre, normals exactly along the closing line (torque_scale_m drops out).
    Analytically min(√cone_edges·μ, 2γ, √(2·cone_edges))."""
    _check_model(friction_mu, torsion_gamma, cone_edges)
    c = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    return sigma_min(wrench_matrix(c, -c, np.zeros(3), friction_mu, torsion_gamma, cone_edges, 1.0))


@functools.lru_cache(maxsize=64)
def reference_suction(friction_mu: float, torsion_gamma: float, cup_radius_over_scale: float, cone_edges: int) -> float:
    """σ_min of the ideal suction grasp of the `suction_wrench_matrix` model: the cup sealed on the
    surface right above the centre, at torque_scale_m along the normal (as the antipodal reference's
    contacts), so no pull moment. cup_radius_over_scale = cup_radius_m / torque_scale_m."""
    _check_model(friction_mu, torsion_gamma, cone_edges)
    if not (np.isfinite(cup_radius_over_scale) and cup_radius_over_scale > 0):
        raise ValueError("cup_radius_over_scale: expected a ratio > 0")
    n = np.array([0.0, 0.0, 1.0])
    return sigma_min(suction_wrench_matrix(-n, n, np.zeros(3), friction_mu, torsion_gamma, cup_radius_over_scale,
                                           cone_edges, 1.0))


def q_align(z_approach_cam: np.ndarray, normal_cam: np.ndarray, vertical_cam: np.ndarray, w_normal: float = 0.5
            ) -> float | np.ndarray:
    """Q_align = w·max(0, −z·n) + (1 − w)·max(0, z·v) in [0, 1]: z the approach (3,) or (k,3), n the
    surface normal out of the part towards the camera, v the direction "down" (gravity), all in the
    camera frame (normalised here). 1 for a vertical approach straight into the surface; at 90° off
    the normal at most 1 − w. A float for (3,) inputs, else an array (k,)."""
    if not (np.isfinite(w_normal) and 0 <= w_normal <= 1):
        raise ValueError("w_normal: expected a weight in [0, 1]")
    if all(np.shape(a) == (3,) for a in (z_approach_cam, normal_cam, vertical_cam)):
        # one grasp (every candidate asks once): plain floats, the same arithmetic as below
        z, n, v = (_unit3(a, name) for a, name in ((z_approach_cam, "z_approach_cam"), (normal_cam, "normal_cam"),
                                                    (vertical_cam, "vertical_cam")))
        zn = z[0] * n[0] + z[1] * n[1] + z[2] * n[2]
        zv = z[0] * v[0] + z[1] * v[1] + z[2] * v[2]
        return min(max(w_normal * max(0.0, -zn) + (1 - w_normal) * max(0.0, zv), 0.0), 1.0)
    z = _unit(z_approach_cam, "z_approach_cam")
    n = _unit(normal_cam, "normal_cam")
    v = _unit(vertical_cam, "vertical_cam")
    q = w_normal * np.maximum(0.0, -np.sum(z * n, axis=-1)) + (1 - w_normal) * np.maximum(0.0, np.sum(z * v, axis=-1))
    q = np.clip(q, 0.0, 1.0)
    return float(q) if np.ndim(q) == 0 else q


def q_clear(min_distance_m: float | np.ndarray, clear_ref_m: float) -> float | np.ndarray:
    """Q_clear = clip(min_distance_m / clear_ref_m, 0, 1): the gripper's distance to the nearest
    obstacle (inf: none near -> 1) against the distance from which clearance counts as full."""
    if not (np.isfinite(clear_ref_m) and clear_ref_m > 0):
        raise ValueError("clear_ref_m: expected a length > 0 in metres")
    if isinstance(min_distance_m, float):
        r = min_distance_m / clear_ref_m
        return 0.0 if math.isnan(r) else min(max(r, 0.0), 1.0)
    d = np.asarray(min_distance_m, dtype=np.float64)
    q = np.clip(np.nan_to_num(d / clear_ref_m, nan=0.0, posinf=1.0), 0.0, 1.0)
    return float(q) if q.ndim == 0 else q
