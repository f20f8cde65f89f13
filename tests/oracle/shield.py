"""The plain numpy shields, kept as the tests' oracle: eq. (7) (``avoidance_potential``, which
``apf_envs.shield.avoidance_potential`` replaced with the kernel's ``_potential``) and the
built-in shields' evaluation of eq. (6b), tau_avoid = -dW/dq (``apf_evaluate``,
``spheres_evaluate``, each with the joint-limit terms of a scene with joint limits), which
``APFShield.evaluate`` and ``SphereShield.evaluate`` replaced with the kernel's
``shield_batch``. They read the shield only for its topology (scene, pairs, sphere cover,
``rho``) and compute with the other oracles (``tests/oracle/``), never with the kernel."""

from __future__ import annotations

import numpy as np

from apf_envs.shield import ShieldOutput

from tests.oracle.dynamics import forward_kinematics, link_jacobians, wrench_to_torque
from tests.oracle.safe_distance import circle_safe_distance_and_grad, safe_distance_and_grad
from tests.oracle.safety import point_rectangle_distance

__all__ = ["apf_evaluate", "avoidance_potential", "evaluate", "kinematics", "link_velocities", "spheres_evaluate"]


def avoidance_potential(D, r, rho):
    """Eq. (7): V = (min{0, (D^2 - (r + rho)^2) / (D^2 - r^2)})^2 and its partials.

    D: (...) centre distance [m]; r: (...) safe distance [m]; rho: avoidance range [m].
    Returns (V, dV/dD, dV/dr). V = 0 for D >= r + rho and grows without bound as D -> r+.
    Only meaningful for D > r: for D <= r the min{0, .} is zero again (DESIGN.md 2c), which
    is why the integrators never accept such a state.
    """
    D = np.asarray(D, dtype=float)
    x = D * D
    R = r + rho
    den = x - r * r
    f = np.minimum(0.0, (x - R * R) / den)
    V = f * f
    two_f_over_den = 2.0 * f / den
    # f = (x - R^2) / (x - r^2): df/dx = (R^2 - r^2) / den^2, df/dR = -2R / den, df/dr = 2 r f / den
    dV_dD = two_f_over_den * (R * R - r * r) / den * 2.0 * D
    dV_dr = two_f_over_den * (-2.0 * R + 2.0 * r * f)
    return V, dV_dD, dV_dr


def kinematics(scene, q):
    """Every arm's ``Kinematics`` at q (..., nq), by the numpy oracle (``tests/oracle/dynamics``)."""
    return [forward_kinematics(arm, qi) for arm, qi in zip(scene.arms, scene.split(np.asarray(q, dtype=float)))]


def evaluate(shield, kins, dq=None):
    """The oracle of ``shield.evaluate(kins)`` (``evaluate(kins, dq)``: with joint velocities) for a
    shield of family "apf" or "spheres"."""
    if shield.family == "apf":
        return apf_evaluate(shield, kins, dq)
    return spheres_evaluate(shield, kins)


def link_velocities(scene, kins, dq):
    """(v (..., n_links, 2), Omega (..., n_links)): every link centre's velocity J_j dq and angular
    velocity G_j dq, from the link Jacobians (``tests/oracle/dynamics.link_jacobians``)."""
    v, om = [], []
    for arm, kin, dqi in zip(scene.arms, kins, scene.split(np.asarray(dq, dtype=float))):
        J, G = link_jacobians(arm, None, kin)
        v.append(np.einsum("...jcm,...m->...jc", J, dqi))
        om.append(np.einsum("jm,...m->...j", G, dqi))
    return np.concatenate(v, axis=-2), np.concatenate(om, axis=-1)


def _joint_terms(scene, kins):
    """Every joint limit as a term of W (the kernel's ``_joint_limits``): eq. (7) in joint space with
    r = 0 and D the distance d to the limit (q - lower or upper - q), range ``scene.rho_joint``.
    q is read back from the link angles (q_j = phi_j - phi_{j-1}). Returns (V (...), tau (..., nq),
    active (...)): V = 0 and nothing active in a scene without joint limits."""
    q = np.concatenate([np.diff(k.angles, axis=-1, prepend=0.0) for k in kins], axis=-1)
    lo, hi = scene.joint_limit_vectors()
    V = np.zeros(q.shape[:-1])
    tau = np.zeros(q.shape)
    active = np.zeros(q.shape[:-1], dtype=np.int64)
    if np.all(np.isinf(lo)) and np.all(np.isinf(hi)):
        return V, tau, active
    for d, sign in ((q - lo, -1.0), (hi - q, 1.0)):
        near = (d > 0) & (d < scene.rho_joint)
        Vd, dV, _ = avoidance_potential(np.where(near, d, 1.0), 0.0, scene.rho_joint)
        V = V + np.where(near, Vd, 0.0).sum(axis=-1)
        tau = tau + sign * np.where(near, dV, 0.0)
        active = active + np.count_nonzero(near, axis=-1)
    return V, tau, active


def _incidence(index, n_rows):
    """(n_rows, len(index)) 0/1 matrix that sums per-pair values onto rows."""
    S = np.zeros((n_rows, len(index)))
    S[index, np.arange(len(index))] = 1.0
    return S


def _obstacles(scene):
    """Obstacle centres (n_obs, 2), angles (n_obs,), sizes (n_obs, 2) and circle flags (n_obs,)."""
    obs = scene.obstacles
    n = len(obs)
    return (np.asarray([o.center for o in obs], dtype=float).reshape(n, 2), np.asarray([o.angle for o in obs], float),
            np.asarray([(o.length, o.width) for o in obs], dtype=float).reshape(n, 2),
            np.asarray([o.shape == "circle" for o in obs], dtype=bool))


def _body_poses(scene, kins):
    """centers (..., n_bodies, 2) and angles (..., n_bodies): links in arm order, then obstacles."""
    batch = kins[0].angles.shape[:-1]
    centers, angles, _, _ = _obstacles(scene)
    n_obs = len(angles)
    c = [k.centers for k in kins] + [np.broadcast_to(centers, batch + (n_obs, 2))]
    a = [k.angles for k in kins] + [np.broadcast_to(angles, batch + (n_obs,))]
    return np.concatenate(c, axis=-2), np.concatenate(a, axis=-1)


def _torques(scene, kins, forces, moments):
    """Map link-centre forces (..., n_links, 2) and moments (..., n_links) to tau (..., nq)."""
    return np.concatenate([wrench_to_torque(arm, kin, forces[..., s, :], moments[..., s])
                           for arm, kin, s in zip(scene.arms, kins, scene.arm_slices)], axis=-1)


def apf_evaluate(shield, kins, dq=None) -> ShieldOutput:
    """``APFShield.evaluate``: eq. (6b) over the eq. (10) pairs of ``shield.body_pairs`` (a pair
    whose body b is a circular obstacle: the circle envelope), with ``shield.rho``; with
    ``kernel_data()["damping"]`` c_0 (``DampedAPFShield``) and joint velocities dq, plus the
    gap-rate damper: g = D - r, dg/dt = sum over both bodies of dg/dp . v + dg/dphi Omega
    (``link_velocities``; obstacles at rest), generalized forces -c_0 (1 - g / rho)^2
    min(dg/dt, 0) dg/dx on the pairs in range (V > 0)."""
    scene = shield.scene
    sizes = scene.body_sizes()
    a, b = np.asarray(shield.body_pairs).T
    circ = np.flatnonzero(scene.body_shapes()[b] == 1)
    circ_radius = 0.5 * sizes[b[circ], 0]
    n_links = scene.n_links
    # Obstacle sides of a pair get forces too; they are dropped by slicing [:n_links].
    Sa = _incidence(a, scene.n_bodies)[:n_links]
    Sb = _incidence(b, scene.n_bodies)[:n_links]
    centers, angles = _body_poses(scene, kins)
    pa, pb = centers[..., a, :], centers[..., b, :]
    phia, phib = angles[..., a], angles[..., b]
    r, dr_dpa, dr_dphia, dr_dpb, dr_dphib = safe_distance_and_grad(pa, phia, sizes[a], pb, phib, sizes[b],
                                                                   eps=scene.eps, delta=scene.delta)
    if len(circ):  # link-circle pairs: the circle envelope; the circle has no angle to turn
        r[..., circ], dr_dpa[..., circ, :], dr_dphia[..., circ], dr_dpb[..., circ, :] = circle_safe_distance_and_grad(
            pa[..., circ, :], phia[..., circ], sizes[a[circ]], pb[..., circ, :], circ_radius, eps=scene.eps)
        dr_dphib[..., circ] = 0.0
    d = pb - pa
    D = np.sqrt(np.einsum("...c,...c->...", d, d))
    V, dV_dD, dV_dr = avoidance_potential(D, r, shield.rho)
    unit = d / np.maximum(D, 1e-300)[..., None]
    # dV/dp_a = dV/dD dD/dp_a + dV/dr dr/dp_a (and the same for b); force = -dV/dp.
    Fa = -(-dV_dD[..., None] * unit + dV_dr[..., None] * dr_dpa)
    Fb = -(dV_dD[..., None] * unit + dV_dr[..., None] * dr_dpb)
    Ma, Mb = -dV_dr * dr_dphia, -dV_dr * dr_dphib
    c0 = shield.kernel_data().get("damping", 0.0)
    if c0 and dq is not None:
        v, om = link_velocities(scene, kins, dq)
        n_obs = scene.n_bodies - n_links
        v = np.concatenate([v, np.zeros(v.shape[:-2] + (n_obs, 2))], axis=-2)
        om = np.concatenate([om, np.zeros(om.shape[:-1] + (n_obs,))], axis=-1)
        # g = D - r: dg/dp_a = -unit - dr/dp_a, dg/dp_b = unit - dr/dp_b, dg/dphi = -dr/dphi
        ga, gb = -unit - dr_dpa, unit - dr_dpb
        rate = (np.einsum("...pc,...pc->...p", ga, v[..., a, :]) + np.einsum("...pc,...pc->...p", gb, v[..., b, :])
                - dr_dphia * om[..., a] - dr_dphib * om[..., b])
        k = np.where(V > 0, c0 * (1.0 - (D - r) / shield.rho) ** 2 * np.minimum(rate, 0.0), 0.0)
        Fa, Fb = Fa - k[..., None] * ga, Fb - k[..., None] * gb
        Ma, Mb = Ma + k * dr_dphia, Mb + k * dr_dphib
    forces = Sa @ Fa + Sb @ Fb
    moments = np.einsum("lp,...p->...l", Sa, Ma) + np.einsum("lp,...p->...l", Sb, Mb)
    tau = _torques(scene, kins, forces, moments)
    active = np.count_nonzero(D < r + shield.rho, axis=-1)
    Vj, tauj, activej = _joint_terms(scene, kins)
    return ShieldOutput(V.sum(axis=-1) + Vj, tau + tauj, D - r, r, active + activej)


def spheres_evaluate(shield, kins) -> ShieldOutput:
    """``SphereShield.evaluate``: eq. (7) over the sphere pairs of ``shield.kernel_data()`` (r =
    r_a + r_b) and its sphere-obstacle pairs (D the exact distance from the sphere centre to the
    obstacle: a rectangle's ``point_rectangle_distance`` or a circle's ``|c_s - c_o| - R_o``;
    r the sphere radius), with ``shield.rho``."""
    scene, rho = shield.scene, shield.rho
    data = shield.kernel_data()
    link, offset, radius = data["sphere_link"], data["sphere_offset"], data["sphere_radius"]
    ssa, ssb = np.asarray(data["sphere_pairs"], dtype=np.intp).reshape(-1, 2).T
    sos, soo = np.asarray(data["sphere_obstacle_pairs"], dtype=np.intp).reshape(-1, 2).T
    n_s = len(link)
    r_ss, r_so = radius[ssa] + radius[ssb], radius[sos]
    obs_centers, obs_angles, obs_size, circle = _obstacles(scene)
    so_circ = np.flatnonzero(circle[soo])
    so_circ_radius = 0.5 * obs_size[soo[so_circ], 0]
    Ssos = _incidence(sos, n_s)
    centers = np.concatenate([k.centers for k in kins], axis=-2)
    axes = np.concatenate([k.axes for k in kins], axis=-2)[..., link, :]
    c = centers[..., link, :] + offset[:, None] * axes
    d = c[..., ssb, :] - c[..., ssa, :]
    D_ss = np.sqrt(np.einsum("...c,...c->...", d, d))
    V_ss, dV_dD, _ = avoidance_potential(D_ss, r_ss, rho)
    g = dV_dD[..., None] * d / np.maximum(D_ss, 1e-300)[..., None]  # dV/dc_b; dV/dc_a = -g
    F = _incidence(ssa, n_s) @ g - _incidence(ssb, n_s) @ g
    gaps, radii = [D_ss - r_ss], [np.broadcast_to(r_ss, D_ss.shape)]
    V_total = V_ss.sum(axis=-1)
    active = np.count_nonzero(D_ss < r_ss + rho, axis=-1)
    if len(sos):
        D_so, grad = point_rectangle_distance(c[..., sos, :], obs_centers[soo], obs_angles[soo], obs_size[soo],
                                              return_grad=True)
        if len(so_circ):  # a circle: D = |c_s - c_o| - R_o, dD/dc_s the unit vector from c_o
            rel = c[..., sos[so_circ], :] - obs_centers[soo[so_circ]]
            dist = np.sqrt(np.einsum("...c,...c->...", rel, rel))
            D_so[..., so_circ] = dist - so_circ_radius
            grad[..., so_circ, :] = rel / np.maximum(dist, 1e-300)[..., None]
        V_so, dV_dD_so, _ = avoidance_potential(D_so, r_so, rho)
        F = F - Ssos @ (dV_dD_so[..., None] * grad)
        gaps.append(D_so - r_so)
        radii.append(np.broadcast_to(r_so, D_so.shape))
        V_total = V_total + V_so.sum(axis=-1)
        active = active + np.count_nonzero(D_so < r_so + rho, axis=-1)
    # A force F at offset s along link axis u is F at the centre plus the moment s (u x F).
    moment = offset * (axes[..., 0] * F[..., 1] - axes[..., 1] * F[..., 0])
    L = _incidence(link, scene.n_links)  # sphere -> link
    tau = _torques(scene, kins, L @ F, np.einsum("ls,...s->...l", L, moment))
    Vj, tauj, activej = _joint_terms(scene, kins)
    return ShieldOutput(V_total + Vj, tau + tauj, np.concatenate(gaps, axis=-1), np.concatenate(radii, axis=-1),
                        active + activej)


def assert_reported(gap, r, gap_ref, r_ref, rho, atol=1e-12):
    """A report's per-pair (gap, r) against the exact (gap_ref, r_ref): a pair reported exactly
    (r finite) equals them to ``atol``; a far pair (r NaN: ``kernel._fill_report`` reports its
    proven bound) has a gap in [rho, exact gap], so its exact gap is at least rho too."""
    gap, r, gap_ref, r_ref = (np.asarray(x, float) for x in (gap, r, gap_ref, r_ref))
    far = np.isnan(r)
    np.testing.assert_allclose(gap[~far], gap_ref[~far], rtol=0, atol=atol)
    np.testing.assert_allclose(r[~far], r_ref[~far], rtol=0, atol=atol)
    assert np.all(gap[far] >= rho) and np.all(gap[far] <= gap_ref[far] + atol), "a far pair's bound is not one"
    assert not np.isnan(gap).any()
