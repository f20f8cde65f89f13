"""Dynamics against Pinocchio (an independent rigid-body library) and energy conservation."""

import numpy as np
import pinocchio as pin  # the dev extra installs pin; a missing one fails, never skips
import pytest
from scipy.integrate import solve_ivp

from apf_envs.dynamics import (
    bias_forces,
    coriolis,
    forward_dynamics,
    forward_kinematics,
    gravity,
    kinetic_energy,
    link_jacobians,
    mass_matrix,
    mass_matrix_lower_bound,
    potential_energy,
    wrench_to_torque,
)
from apf_envs.scene import Arm


G0 = 9.81


def random_arm(rng, n):
    return Arm(
        base=tuple(rng.uniform(-2, 2, 2)),
        lengths=tuple(rng.uniform(0.2, 1.5, n)),
        widths=tuple(rng.uniform(0.03, 0.3, n)),
        masses=tuple(rng.uniform(0.2, 5.0, n)),
    )


def pinocchio_model(arm):
    """A chain of revolute-z joints in the xy plane, gravity along -y."""
    model = pin.Model()
    parent = 0
    for j, (l, w, m) in enumerate(zip(arm.lengths, arm.widths, arm.masses)):
        if j == 0:
            placement = pin.SE3(np.eye(3), np.array([arm.base[0], arm.base[1], 0.0]))
        else:
            placement = pin.SE3(np.eye(3), np.array([arm.lengths[j - 1], 0.0, 0.0]))
        parent = model.addJoint(parent, pin.JointModelRZ(), placement, f"joint_{j}")
        izz = m * (l * l + w * w) / 12.0
        inertia = pin.Inertia(m, np.array([l / 2, 0.0, 0.0]), np.diag([izz, izz, izz]))
        model.appendBodyToJoint(parent, inertia, pin.SE3.Identity())
    model.gravity = pin.Motion(np.array([0.0, -G0, 0.0]), np.zeros(3))
    return model


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 6])
def test_against_pinocchio(n):
    rng = np.random.default_rng(100 + n)
    for _ in range(3):
        arm = random_arm(rng, n)
        model = pinocchio_model(arm)
        data = model.createData()
        q = rng.uniform(-np.pi, np.pi, (120, n))
        dq = rng.uniform(-3, 3, (120, n))
        tau = rng.uniform(-20, 20, (120, n))
        M = mass_matrix(arm, q)
        C = coriolis(arm, q, dq)
        g = gravity(arm, q, G0)
        h = bias_forces(arm, q, dq, G0)
        ddq = forward_dynamics(arm, q, dq, tau, G0)
        kin = forward_kinematics(arm, q)
        for k in range(q.shape[0]):
            M_pin = pin.crba(model, data, q[k])
            M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
            np.testing.assert_allclose(M[k], M_pin, atol=1e-10, rtol=0)
            g_pin = pin.computeGeneralizedGravity(model, data, q[k])
            np.testing.assert_allclose(g[k], g_pin, atol=1e-10, rtol=0)
            nle = pin.nonLinearEffects(model, data, q[k], dq[k])
            np.testing.assert_allclose(C[k], nle - g_pin, atol=1e-10, rtol=0)
            np.testing.assert_allclose(h[k], nle, atol=1e-10, rtol=0)
            np.testing.assert_allclose(ddq[k], pin.aba(model, data, q[k], dq[k], tau[k]), atol=1e-9, rtol=1e-10)
            pin.forwardKinematics(model, data, q[k])
            tip = data.oMi[n].act(np.array([arm.lengths[-1], 0.0, 0.0]))
            np.testing.assert_allclose(kin.joints[k, -1], tip[:2], atol=1e-12)


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(7)
    arm = random_arm(rng, 5)
    q = rng.uniform(-np.pi, np.pi, 5)
    J, G = link_jacobians(arm, q)
    h = 1e-7
    for m in range(5):
        dqm = np.zeros(5)
        dqm[m] = h
        fd = (forward_kinematics(arm, q + dqm).centers - forward_kinematics(arm, q - dqm).centers) / (2 * h)
        np.testing.assert_allclose(J[:, :, m], fd, atol=1e-8)
        fd_phi = (forward_kinematics(arm, q + dqm).angles - forward_kinematics(arm, q - dqm).angles) / (2 * h)
        np.testing.assert_allclose(G[:, m], fd_phi, atol=1e-8)


@pytest.mark.parametrize("n", [1, 3, 6])
def test_energy_is_conserved_with_zero_torque(n):
    rng = np.random.default_rng(n)
    arm = random_arm(rng, n)
    q0 = rng.uniform(-np.pi, np.pi, n)
    dq0 = rng.uniform(-2, 2, n)

    def rhs(t, y):
        return np.concatenate((y[n:], forward_dynamics(arm, y[:n], y[n:], np.zeros(n), G0)))

    sol = solve_ivp(rhs, (0, 3.0), np.concatenate((q0, dq0)), method="DOP853", rtol=1e-11, atol=1e-12)
    q, dq = sol.y[:n].T, sol.y[n:].T
    energy = kinetic_energy(arm, q, dq) + potential_energy(arm, q, G0)
    scale = max(1.0, abs(energy[0]))
    assert np.max(np.abs(energy - energy[0])) / scale < 1e-8


def test_batch_axes_and_bad_shapes():
    rng = np.random.default_rng(3)
    arm = random_arm(rng, 3)
    q = rng.normal(size=(4, 5, 3))
    dq = rng.normal(size=(4, 5, 3))
    M = mass_matrix(arm, q)
    assert M.shape == (4, 5, 3, 3)
    np.testing.assert_allclose(M[2, 3], mass_matrix(arm, q[2, 3]), atol=1e-14)
    np.testing.assert_allclose(coriolis(arm, q, dq)[1, 4], coriolis(arm, q[1, 4], dq[1, 4]), atol=1e-14)
    with pytest.raises(ValueError, match="last axis of length 3"):
        mass_matrix(arm, np.zeros(4))
    with pytest.raises(ValueError, match="dq"):
        coriolis(arm, np.zeros(3), np.zeros(2))


@pytest.mark.parametrize("n", [1, 2, 4, 6])
def test_mass_matrix_lower_bound_holds_everywhere(n):
    """lambda_min(M(q)) >= mass_matrix_lower_bound over 2000 random configurations, and the
    bound is the smallest eigenvalue of M_rot = sum_j I_j G_j^T G_j, recomputed here."""
    rng = np.random.default_rng(n)
    arm = random_arm(rng, n)
    bound = mass_matrix_lower_bound(arm)
    q = rng.uniform(-np.pi, np.pi, (2000, n))
    lam = np.linalg.eigvalsh(mass_matrix(arm, q))[:, 0]
    assert bound > 0 and np.all(lam >= bound * (1 - 1e-12))
    G = np.tril(np.ones((n, n)))
    M_rot = sum(I * np.outer(G[j], G[j]) for j, I in enumerate(arm.inertias))
    assert bound == pytest.approx(np.linalg.eigvalsh(M_rot)[0], rel=1e-12)


@pytest.mark.parametrize("n", [1, 3, 5])
def test_compiled_public_api_equals_the_numpy_oracle(n):
    """The package's dynamics (the kernel's primitives over the batch) against the plain numpy
    implementation they replaced (tests/oracle/dynamics.py), with batch axes and broadcasting."""
    from tests.oracle import dynamics as oracle

    rng = np.random.default_rng(n)
    arm = random_arm(rng, n)
    q, dq = rng.uniform(-np.pi, np.pi, (4, 3, n)), rng.normal(size=(4, 3, n))
    tau, forces, moments = rng.normal(size=(3, n)), rng.normal(size=(4, 3, n, 2)), rng.normal(size=(n,))
    for a, b in zip(forward_kinematics(arm, q), oracle.forward_kinematics(arm, q)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    kin = oracle.forward_kinematics(arm, q)
    pairs = [(mass_matrix(arm, q), oracle.mass_matrix(arm, q)),
             (coriolis(arm, q, dq), oracle.coriolis(arm, q, dq)),
             (gravity(arm, None, 9.81, kin), oracle.gravity(arm, q)),
             (bias_forces(arm, q, dq[0]), oracle.bias_forces(arm, q, dq[0])),
             (wrench_to_torque(arm, kin, forces, moments), oracle.wrench_to_torque(arm, kin, forces, moments)),
             (forward_dynamics(arm, q, dq, tau), oracle.forward_dynamics(arm, q, dq, tau)),
             (kinetic_energy(arm, q, dq), oracle.kinetic_energy(arm, q, dq)),
             (potential_energy(arm, q), oracle.potential_energy(arm, q))]
    for got, want in pairs:
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
