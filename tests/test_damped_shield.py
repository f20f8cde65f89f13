"""The shield that reads the state: ``DampedAPFShield``'s gap-rate damper (``kernel.shields._apf``).

Held to the numpy oracle (link velocities from the Jacobians, tests/oracle/shield.py) at 1e-12,
to a finite difference of the gap along the motion, to passivity (its power is -sum c min(dg/dt, 0)^2,
never positive), to the exact energy balance on the reference integrator, and in an env with
torque limits, where the certificate must hold on every step."""

import numpy as np
import pytest

from apf_envs import kernel
from apf_envs.integrate import Simulator
from apf_envs.scene import paper_scene
from apf_envs.shield import SHIELDS, VARIANTS, APFShield, DampedAPFShield, SphereShield, make_shield
from tests.oracle import shield as oracle
from tests.test_shield import column_scene, mixed_scene, safe_configurations
from train.common import TaskArgs


def _states(shield, seed, count=12, min_active=2, speed=1.5):
    rng = np.random.default_rng(seed)
    q = np.stack(safe_configurations(shield, rng, count, min_active=min_active))
    return q, rng.normal(0.0, speed, q.shape)


def _dissipation(shield, q, dq):
    """The kernel's own record of the velocity terms' power (``ShieldOut.DISS``), per state."""
    model, _, _ = kernel.pack(shield.scene, shield, np.zeros(shield.scene.nq), np.zeros(shield.scene.nq))
    n_gap, nq, N = shield.n_pairs, shield.scene.nq, q.shape[0]
    out = kernel.ShieldOut(np.empty(N), np.empty((N, nq)), np.empty((N, n_gap)), np.empty((N, n_gap)),
                           np.empty(N, dtype=np.int64), np.empty(N))
    size = kernel.scratch_size(nq, max(shield.scene.dofs), n_gap)
    kernel.shield_batch(model, kernel.world_of(shield.scene, model, 1), np.ascontiguousarray(q),
                        np.ascontiguousarray(dq), np.empty(size), out)
    return out


def test_registered_with_its_family_and_certifying():
    assert SHIELDS["apf_damped"] is DampedAPFShield is VARIANTS["apf_damped"]
    assert DampedAPFShield.family == "apf" and DampedAPFShield.certifies
    shield = make_shield(paper_scene(), "apf_damped")
    assert shield.kernel_data() == {"rho": shield.rho, "damping": 640.0}


@pytest.mark.parametrize("scene_fn", [mixed_scene, column_scene])
def test_evaluate_equals_the_numpy_oracle(scene_fn):
    """tau_avoid with the damper, at states in range and moving, equals the oracle's (norm-wise
    relative 1e-12); W, gap, r and the active count are the paper shield's, and without dq (or at
    rest) so is the torque, bit for bit."""
    scene = scene_fn()
    shield = DampedAPFShield(scene)
    q, dq = _states(APFShield(scene), 3)
    out = shield.evaluate(shield.kinematics(q), dq)
    ref = oracle.evaluate(shield, oracle.kinematics(scene, q), dq)
    paper = APFShield(scene)(q)
    for k in range(q.shape[0]):
        scale = 1.0 + np.max(np.abs(ref.torque[k]))
        assert np.max(np.abs(out.torque[k] - ref.torque[k])) / scale < 1e-12
    np.testing.assert_array_equal(out.potential, paper.potential)
    np.testing.assert_array_equal(out.gap, paper.gap)
    np.testing.assert_array_equal(out.active, paper.active)
    assert np.max(np.abs(out.torque - paper.torque)) > 1.0, "the damper must act at these states"
    np.testing.assert_array_equal(shield(q).torque, paper.torque)
    np.testing.assert_array_equal(shield(q, np.zeros_like(dq)).torque, paper.torque)
    # batched dq broadcasts against the batch (one velocity for every configuration)
    np.testing.assert_allclose(shield(q, dq[0]).torque, oracle.evaluate(shield, oracle.kinematics(scene, q),
                                                                        np.broadcast_to(dq[0], q.shape)).torque,
                               rtol=1e-12, atol=1e-9)


def test_the_damper_is_minus_c_rate_squared_and_the_rate_is_the_gaps_derivative():
    """Its power dq . (tau(q, dq) - tau(q, 0)) equals the kernel's DISS and -sum c(g) min(dg/dt, 0)^2,
    with dg/dt a central difference of every pair's gap along q + t dq (not the kernel's rate):
    never positive; negative at these states, and zero when the motion is reversed at the states
    where every pair in range approaches (then every one separates)."""
    scene = mixed_scene()
    shield = DampedAPFShield(scene)
    q, dq = _states(APFShield(scene), 5)
    out = shield(q, dq)
    power = np.sum((out.torque - shield(q).torque) * dq, axis=-1)
    np.testing.assert_allclose(_dissipation(shield, q, dq).DISS, power, rtol=1e-9, atol=1e-9)
    h = 1e-6
    rate = (shield(q + h * dq).gap - shield(q - h * dq).gap) / (2 * h)
    g = out.gap
    inside = out.gap < shield.rho
    c = np.where(inside, shield.damping * (1.0 - g / shield.rho) ** 2, 0.0)
    expected = -np.sum(c * np.minimum(rate, 0.0) ** 2, axis=-1)
    np.testing.assert_allclose(power, expected, rtol=1e-5, atol=1e-6)
    assert np.all(power <= 0.0) and np.sum(power < -1e-3) >= q.shape[0] // 2
    back = np.sum((shield(q, -dq).torque - shield(q).torque) * -dq, axis=-1)
    np.testing.assert_allclose(back, -np.sum(c * np.maximum(rate, 0.0) ** 2, axis=-1), rtol=1e-5, atol=1e-6)
    approaching = np.all((rate < -1e-9) | ~inside, axis=-1)
    assert np.all(back[approaching] == 0.0)


@pytest.mark.parametrize("control", ["impedance", "torque"])
def test_the_energy_balance_is_exact_and_the_damper_only_removes_energy(control):
    """Closed loop (6) on the reference integrator with the damped shield: L(t) - L(0) equals the
    supplied work (the damper's power included, ``_accel``) to 1e-7 of L(0); with zero torque the
    loop loses energy where the paper shield's conserves it."""
    scene = mixed_scene()
    q0 = safe_configurations(APFShield(scene), np.random.default_rng(11), 1, min_active=3)[0]
    dq0 = np.random.default_rng(12).normal(0, 1.5, scene.nq)
    losses = {}
    for name in ("apf", "apf_damped"):
        sim = Simulator(scene, shield=name, control=control, integrator="reference", ctrl_dt=0.05, sim_dt=0.05)
        sim.reset(q0, dq0)
        target = q0 if control == "impedance" else np.zeros(scene.nq)
        L0 = sim.lyapunov(target)
        worst = 0.0
        for _ in range(8):
            sim.step(target)
            worst = max(worst, abs(sim.lyapunov(target) - L0 - sim.supplied))
        assert worst / L0 < 1e-7, (name, worst, L0)
        losses[name] = L0 - sim.lyapunov(target)
    assert losses["apf_damped"] > losses["apf"] + 1e-3 * abs(losses["apf"]) + 1e-6, losses


def test_with_torque_limits_it_keeps_apart_the_episode_the_paper_shield_loses():
    """The crossing task with the preset's torque limits, PD through each shield, on an episode
    (seed 10002) in which the paper shield asks for torque the motors lack and the arms touch
    (exact clearance < 0 within 60 periods). Through the damped shield the exact clearance stays
    positive over the 60 periods, and a period is uncertified only where a motor saturated (the
    torque premise, reported as such), never because the state left the safe set."""
    import gymnasium as gym

    from apf_envs import certificate as cert
    from apf_envs.pd import PDAgent

    runs = {}
    for name in ("apf", "apf_damped"):
        env = gym.make("apf_envs/PlanarArms-v0", **TaskArgs(shield=name, limits=True).env_kwargs())
        agent = PDAgent(env.unwrapped.scene, mode=env.unwrapped.config.control)
        obs, _ = env.reset(seed=10002)
        low, premises, steps = np.inf, [], 0
        while steps < 60:
            obs, _, term, trunc, info = env.step(agent.action(obs, env.unwrapped))
            steps += 1
            low = min(low, info["exact_clearance"])
            if info["certificate"] != cert.CODES.index("certified"):
                premises.append(int(info["certificate_premises"]))
            if term or trunc:
                break
        runs[name] = (low, premises, steps)
    assert runs["apf"][0] < 0.0, runs
    low, premises, steps = runs["apf_damped"]
    assert low > 0.0 and steps == 60 and len(premises) < 10, runs
    assert set(premises) == {cert.PREMISES["torque"]}, runs


def test_bad_damping_is_refused_naming_the_field():
    scene = paper_scene()
    for bad in (0.0, -1.0, float("nan"), float("inf"), "x"):
        cls = type("Bad", (DampedAPFShield,), {"damping": bad})
        with pytest.raises(ValueError, match="damping must be a finite number > 0"):
            cls(scene)

    class SpheresWithDamper(SphereShield):
        def kernel_data(self):
            return {**super().kernel_data(), "damping": 10.0}

    with pytest.raises(ValueError, match="'apf' family only"):
        kernel.pack(scene, SpheresWithDamper(scene), np.zeros(scene.nq), np.zeros(scene.nq))

    class NegativeDamper(APFShield):
        def kernel_data(self):
            return {"rho": self.rho, "damping": -5.0}

    with pytest.raises(ValueError, match=r"kernel_data\(\)\['damping'\] must be a finite number >= 0"):
        kernel.pack(scene, NegativeDamper(scene), np.zeros(scene.nq), np.zeros(scene.nq))
