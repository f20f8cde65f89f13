"""The plain numpy implementation of ``apf_envs.dynamics``, kept as an oracle for the tests
(next to Pinocchio): the package computes the same quantities with the compiled kernel's
primitives. Kinematics and rigid-body dynamics of planar revolute arms, eq. (3).

    M(q) ddq + C(q, dq) dq + g(q) = tau

All functions take one ``Arm`` and joint arrays with any leading batch axes:
``q, dq, tau: (..., n)`` [rad, rad/s, N m]. Gravity acts along -y. Links are
uniform rectangles (DESIGN.md section 2); joint 0 sits at ``arm.base``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from apf_envs.scene import Arm

__all__ = [
    "Kinematics",
    "bias_forces",
    "coriolis",
    "forward_dynamics",
    "forward_kinematics",
    "gravity",
    "kinetic_energy",
    "link_jacobians",
    "mass_matrix",
    "mass_matrix_lower_bound",
    "potential_energy",
    "wrench_to_torque",
]


class Kinematics(NamedTuple):
    """joints: (..., n+1, 2) joint points o_0..o_n [m] (o_n is the tip);
    centers: (..., n, 2) link centres p_j [m]; angles: (..., n) absolute link angles phi_j [rad];
    axes: (..., n, 2) unit vectors [cos phi_j, sin phi_j]."""

    joints: np.ndarray
    centers: np.ndarray
    angles: np.ndarray
    axes: np.ndarray


def _check_q(arm: Arm, q, name: str = "q") -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.ndim == 0 or q.shape[-1] != arm.dof:
        raise ValueError(f"{name} must have a last axis of length {arm.dof} (the arm's DOF), got shape {q.shape}")
    return q


def forward_kinematics(arm: Arm, q) -> Kinematics:
    """phi_j = q_1 + ... + q_j; o_j = o_{j-1} + l_j [cos phi_j, sin phi_j]; p_j at mid-link."""
    q = _check_q(arm, q)
    lengths = np.asarray(arm.lengths)
    angles = np.cumsum(q, axis=-1)
    axes = np.stack((np.cos(angles), np.sin(angles)), axis=-1)
    segments = axes * lengths[:, None]
    base = np.broadcast_to(np.asarray(arm.base), q.shape[:-1] + (1, 2))
    joints = np.concatenate((base, base + np.cumsum(segments, axis=-2)), axis=-2)
    centers = joints[..., :-1, :] + 0.5 * segments
    return Kinematics(joints, centers, angles, axes)


def _cross_z(v: np.ndarray) -> np.ndarray:
    """z x v for planar v: (-v_y, v_x)."""
    return np.stack((-v[..., 1], v[..., 0]), axis=-1)


def link_jacobians(arm: Arm, q, kin: Kinematics | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Translational Jacobians J: (..., n, 2, n) of the link centres, J_j[:, m] = z x (p_j - o_{m-1})
    for m <= j and 0 otherwise; rotational Jacobians G: (n, n), G_j = [1 (j times), 0, ...]."""
    kin = forward_kinematics(arm, q) if kin is None else kin
    n = arm.dof
    rel = kin.centers[..., :, None, :] - kin.joints[..., None, :n, :]  # (..., j, m, 2)
    lower = np.tril(np.ones((n, n)))  # [j, m] = 1 where m <= j
    J = _cross_z(rel) * lower[:, :, None]
    return np.swapaxes(J, -1, -2), lower


def mass_matrix(arm: Arm, q, kin: Kinematics | None = None) -> np.ndarray:
    """M(q) = sum_j m_j J_j^T J_j + I_j G_j^T G_j, (..., n, n) [kg m^2]."""
    J, G = link_jacobians(arm, q, kin)
    masses = np.asarray(arm.masses)
    M = np.einsum("j,...jcm,...jck->...mk", masses, J, J)
    return M + np.einsum("j,jm,jk->mk", np.asarray(arm.inertias), G, G)


def mass_matrix_lower_bound(arm: Arm) -> float:
    """A configuration-independent lower bound on lambda_min(M(q)) [kg m^2].

    M(q) = sum_j m_j J_j^T J_j + M_rot with M_rot = sum_j I_j G_j^T G_j constant (G_j has
    ones in columns 0..j) and positive definite (the G_j are linearly independent); the
    first sum is positive semidefinite, so lambda_min(M(q)) >= lambda_min(M_rot) for every q.
    The torque-mode certificate (DESIGN.md 3) needs it: |dq| <= sqrt(2 KE / lambda_min).
    """
    G = np.tril(np.ones((arm.dof, arm.dof)))  # row j: G_j
    M_rot = np.einsum("j,jm,jk->mk", np.asarray(arm.inertias), G, G)
    return float(np.linalg.eigvalsh(M_rot)[0])


def _centre_accelerations(arm: Arm, kin: Kinematics, dq: np.ndarray) -> np.ndarray:
    """dJ_j/dt dq: the centre accelerations at ddq = 0, (..., n, 2) [m/s^2].

    With Omega_k = dq_1 + ... + dq_k, a_j = -sum_{k<j} l_k Omega_k^2 u_k - (l_j/2) Omega_j^2 u_j."""
    omega2 = np.cumsum(dq, axis=-1) ** 2
    lengths = np.asarray(arm.lengths)
    seg = -(lengths * omega2)[..., None] * kin.axes
    before = np.cumsum(seg, axis=-2) - seg
    return before + 0.5 * seg


def coriolis(arm: Arm, q, dq, kin: Kinematics | None = None) -> np.ndarray:
    """C(q, dq) dq = sum_j m_j J_j^T (dJ_j/dt dq), (..., n) [N m].

    The rotational part contributes nothing in the plane: G is constant and
    omega x I omega = 0."""
    q = _check_q(arm, q)
    dq = _check_q(arm, dq, "dq")
    kin = forward_kinematics(arm, q) if kin is None else kin
    forces = np.asarray(arm.masses)[:, None] * _centre_accelerations(arm, kin, dq)
    return wrench_to_torque(arm, kin, forces)


def gravity(arm: Arm, q, g0: float = 9.81, kin: Kinematics | None = None) -> np.ndarray:
    """g(q) = sum_j m_j g0 J_j^T [0, 1]^T, (..., n) [N m]."""
    kin = forward_kinematics(arm, q) if kin is None else kin
    forces = np.zeros(kin.centers.shape)
    forces[..., 1] = g0 * np.asarray(arm.masses)
    return wrench_to_torque(arm, kin, forces)


def bias_forces(arm: Arm, q, dq, g0: float = 9.81, kin: Kinematics | None = None) -> np.ndarray:
    """C(q, dq) dq + g(q) in one pass, (..., n) [N m]."""
    q = _check_q(arm, q)
    kin = forward_kinematics(arm, q) if kin is None else kin
    forces = np.asarray(arm.masses)[:, None] * _centre_accelerations(arm, kin, _check_q(arm, dq, "dq"))
    forces[..., 1] += g0 * np.asarray(arm.masses)
    return wrench_to_torque(arm, kin, forces)


def wrench_to_torque(arm: Arm, kin: Kinematics, forces, moments=None) -> np.ndarray:
    """Joint torques J^T F + G^T T of forces F (..., n, 2) [N] at the link centres and
    moments T (..., n) [N m] on the links: tau_m = sum_{j >= m} (p_j - o_{m-1}) x F_j + T_j.

    Computed with suffix sums in O(n): sum_{j>=m} p_j x F_j - o_{m-1} x sum_{j>=m} F_j."""
    n = arm.dof
    forces = np.asarray(forces, dtype=float)
    p = kin.centers
    pxf = p[..., 0] * forces[..., 1] - p[..., 1] * forces[..., 0]
    if moments is not None:
        pxf = pxf + moments
    suffix_m = np.flip(np.cumsum(np.flip(pxf, -1), -1), -1)
    suffix_f = np.flip(np.cumsum(np.flip(forces, -2), -2), -2)
    o = kin.joints[..., :n, :]
    return suffix_m - (o[..., 0] * suffix_f[..., 1] - o[..., 1] * suffix_f[..., 0])


def forward_dynamics(arm: Arm, q, dq, tau, g0: float = 9.81) -> np.ndarray:
    """ddq = M(q)^-1 (tau - C(q, dq) dq - g(q)), eq. (3) solved for ddq, (..., n) [rad/s^2]."""
    q = _check_q(arm, q)
    tau = _check_q(arm, tau, "tau")
    kin = forward_kinematics(arm, q)
    M = mass_matrix(arm, q, kin)
    rhs = tau - bias_forces(arm, q, dq, g0, kin)
    return np.linalg.solve(M, rhs[..., None])[..., 0]


def kinetic_energy(arm: Arm, q, dq) -> np.ndarray:
    """1/2 dq^T M(q) dq, (...) [J]."""
    dq = _check_q(arm, dq, "dq")
    return 0.5 * np.einsum("...m,...mk,...k->...", dq, mass_matrix(arm, q), dq)


def scene_speed(scene, q, dq) -> float:
    """sqrt(2 KE) [sqrt(J)] of every arm of ``scene`` at flat (q, dq) (nq,) each: the braking
    certificate's speed variable."""
    ke = sum(float(kinetic_energy(arm, q[sl], dq[sl])) for arm, sl in zip(scene.arms, scene.arm_slices))
    return float(np.sqrt(2.0 * ke))


def potential_energy(arm: Arm, q, g0: float = 9.81) -> np.ndarray:
    """sum_j m_j g0 y_j, (...) [J] (zero at y = 0)."""
    kin = forward_kinematics(arm, q)
    return g0 * np.einsum("j,...j->...", np.asarray(arm.masses), kin.centers[..., 1])
