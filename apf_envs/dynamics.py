"""Kinematics and rigid-body dynamics of planar revolute arms, eq. (3).

    M(q) ddq + C(q, dq) dq + g(q) = tau

All functions take one ``Arm`` and joint arrays with any leading batch axes:
``q, dq, tau: (..., n)`` [rad, rad/s, N m]. Gravity acts along -y. Links are
uniform rectangles (DESIGN.md section 2); joint 0 sits at ``arm.base``.

The kinematics, M, C dq, g and J^T F are the compiled kernel's own primitives
(``kernel._kinematics``, ``_mass_block``, ``_centre_forces``, ``_wrench``), looped over the
batch: each equation is written once, for the envs and this array API alike. The plain numpy
implementation they replaced is the tests' oracle (``tests/oracle/dynamics.py``), next to
Pinocchio.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import kernel
from .scene import Arm

__all__ = [
    "Kinematics",
    "bias_forces",
    "body_poses",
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


def _arm_arrays(arm: Arm) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.asarray(arm.lengths, dtype=float), np.asarray(arm.masses, dtype=float), np.asarray(arm.inertias,
                                                                                                dtype=float)


def _flat_kin(kin: Kinematics, batch: tuple) -> tuple:
    """The Kinematics arrays broadcast to ``batch`` and flattened to (B, ...), contiguous."""
    n = kin.angles.shape[-1]
    shapes = ((n + 1, 2), (n, 2), (n,), (n, 2))
    return tuple(np.ascontiguousarray(np.broadcast_to(a, batch + s).reshape((-1,) + s), dtype=float)
                 for a, s in zip(kin, shapes))


def _batch(*arrays) -> tuple:
    return np.broadcast_shapes(*(a.shape for a in arrays))


def forward_kinematics(arm: Arm, q) -> Kinematics:
    """phi_j = q_1 + ... + q_j; o_j = o_{j-1} + l_j [cos phi_j, sin phi_j]; p_j at mid-link
    (DESIGN.md 2; the kernel's ``_kinematics``)."""
    q = _check_q(arm, q)
    n, batch = arm.dof, q.shape[:-1]
    Q = np.ascontiguousarray(q.reshape(-1, n))
    B = Q.shape[0]
    J0, C, A, X = np.empty((B, n + 1, 2)), np.empty((B, n, 2)), np.empty((B, n)), np.empty((B, n, 2))
    kernel.chain_kinematics(Q, _arm_arrays(arm)[0], np.asarray(arm.base, dtype=float)[None], J0, C, A, X)
    return Kinematics(J0.reshape(batch + (n + 1, 2)), C.reshape(batch + (n, 2)), A.reshape(batch + (n,)),
                      X.reshape(batch + (n, 2)))


def body_poses(scene, kins) -> tuple[np.ndarray, np.ndarray]:
    """Every body's pose, links in arm order then obstacles (the numbering of ``Scene.pairs``):
    centers (..., n_bodies, 2) [m] and angles (..., n_bodies) [rad], from one ``Kinematics`` per
    arm (``forward_kinematics``, any common leading batch axes); the obstacles, which do not move,
    broadcast to the batch. The shields, the CBF-QP and the renderer all take their poses here."""
    batch = kins[0].angles.shape[:-1]
    obs = scene.obstacles
    obs_centers = np.asarray([o.center for o in obs], dtype=float).reshape(len(obs), 2)
    obs_angles = np.asarray([o.angle for o in obs], dtype=float)
    centers = [k.centers for k in kins] + [np.broadcast_to(obs_centers, batch + (len(obs), 2))]
    angles = [k.angles for k in kins] + [np.broadcast_to(obs_angles, batch + (len(obs),))]
    return np.concatenate(centers, axis=-2), np.concatenate(angles, axis=-1)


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
    """M(q) = sum_j m_j J_j^T J_j + I_j G_j^T G_j, (..., n, n) [kg m^2] (eq. (3); the kernel's
    ``_mass_block``)."""
    kin = forward_kinematics(arm, q) if kin is None else kin
    n, batch = arm.dof, kin.angles.shape[:-1]
    flat = _flat_kin(kin, batch)
    M = np.empty((flat[2].shape[0], n, n))
    _, masses, inertias = _arm_arrays(arm)
    kernel.chain_mass_matrix(*flat, masses, inertias, M)
    return M.reshape(batch + (n, n))


def mass_matrix_lower_bound(arm: Arm, inertias=None) -> float:
    """A configuration-independent lower bound on lambda_min(M(q)) [kg m^2].

    M(q) = sum_j m_j J_j^T J_j + M_rot with M_rot = sum_j I_j G_j^T G_j constant (G_j has
    ones in columns 0..j) and positive definite (the G_j are linearly independent); the
    first sum is positive semidefinite, so lambda_min(M(q)) >= lambda_min(M_rot) for every q.
    The torque-mode certificate (DESIGN.md 3) needs it: ``|dq| <= sqrt(2 KE / lambda_min)``.
    It holds wherever the centres of mass lie; ``inertias`` (n,) [kg m^2]: a plant's own
    (``apf_envs.robust``), default the arm's.
    """
    G = np.tril(np.ones((arm.dof, arm.dof)))  # row j: G_j
    M_rot = np.einsum("j,jm,jk->mk", np.asarray(arm.inertias if inertias is None else inertias), G, G)
    return float(np.linalg.eigvalsh(M_rot)[0])


def _bias(arm: Arm, kin: Kinematics, dq, g0: float) -> np.ndarray:
    """C(q, dq) dq + g0-gravity, (..., n) [N m] (the kernel's ``_centre_forces`` and ``_wrench``)."""
    n = arm.dof
    batch = _batch(kin.angles[..., 0], dq[..., 0])
    flat = _flat_kin(kin, batch)
    DQ = np.ascontiguousarray(np.broadcast_to(dq, batch + (n,)).reshape(-1, n), dtype=float)
    out = np.empty((DQ.shape[0], n))
    lengths, masses, _ = _arm_arrays(arm)
    kernel.chain_bias(*flat, DQ, lengths, masses, float(g0), out)
    return out.reshape(batch + (n,))


def coriolis(arm: Arm, q, dq, kin: Kinematics | None = None) -> np.ndarray:
    """C(q, dq) dq = sum_j m_j J_j^T (dJ_j/dt dq), (..., n) [N m].

    The rotational part contributes nothing in the plane: G is constant and
    omega x I omega = 0."""
    kin = forward_kinematics(arm, _check_q(arm, q)) if kin is None else kin
    return _bias(arm, kin, _check_q(arm, dq, "dq"), 0.0)


def gravity(arm: Arm, q, g0: float = 9.81, kin: Kinematics | None = None) -> np.ndarray:
    """g(q) = sum_j m_j g0 J_j^T [0, 1]^T, (..., n) [N m]."""
    kin = forward_kinematics(arm, q) if kin is None else kin
    return _bias(arm, kin, np.zeros(arm.dof), g0)


def bias_forces(arm: Arm, q, dq, g0: float = 9.81, kin: Kinematics | None = None) -> np.ndarray:
    """C(q, dq) dq + g(q) in one pass, (..., n) [N m]."""
    kin = forward_kinematics(arm, _check_q(arm, q)) if kin is None else kin
    return _bias(arm, kin, _check_q(arm, dq, "dq"), g0)


def wrench_to_torque(arm: Arm, kin: Kinematics, forces, moments=None) -> np.ndarray:
    """Joint torques J^T F + G^T T of forces F (..., n, 2) [N] at the link centres and
    moments T (..., n) [N m] on the links: tau_m = sum_{j >= m} (p_j - o_{m-1}) x F_j + T_j
    (the kernel's ``_wrench``)."""
    n = arm.dof
    forces = np.asarray(forces, dtype=float)
    moments = np.zeros(forces.shape[:-1]) if moments is None else np.asarray(moments, dtype=float)
    batch = _batch(kin.angles[..., 0], forces[..., 0, 0], moments[..., 0])
    flat = _flat_kin(kin, batch)
    F = np.ascontiguousarray(np.broadcast_to(forces, batch + (n, 2)).reshape(-1, n, 2))
    T = np.ascontiguousarray(np.broadcast_to(moments, batch + (n,)).reshape(-1, n))
    out = np.empty((F.shape[0], n))
    kernel.chain_wrench(*flat, F, T, out)
    return out.reshape(batch + (n,))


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


def potential_energy(arm: Arm, q, g0: float = 9.81) -> np.ndarray:
    """sum_j m_j g0 y_j, (...) [J] (zero at y = 0)."""
    kin = forward_kinematics(arm, q)
    return g0 * np.einsum("j,...j->...", np.asarray(arm.masses), kin.centers[..., 1])
