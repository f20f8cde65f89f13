"""The braking governor (apf_envs.braking): its constants, the kernel's brake against the theorem's
rates, and the envs under random and full-push actions: no overlap, no joint past its limit, no
motor torque past its limit, every state in the safe set, no exception."""

import math

import gymnasium as gym
import numpy as np
import pytest

import apf_envs  # noqa: F401  (registers the envs)
from apf_envs.braking import BrakingGovernor
from apf_envs.integrate import VecSimulator
from apf_envs.scene import paper_scene


@pytest.fixture(scope="module")
def scene():
    return paper_scene(limits=True)


def test_constants_and_stopping(scene):
    gov = BrakingGovernor(scene, sim_dt=0.01)
    assert gov.kappa > 0 and gov.k_max == pytest.approx(50.0)
    ke = np.array([0.0, 0.5 * gov.ke_switch, gov.ke_switch, 2 * gov.ke_switch, 1.0, 10.0])
    s = gov.stopping(ke)
    assert s[0] == 0 and np.all(np.diff(s) > 0)  # zero at rest, increasing
    eps = 1e-9 * gov.ke_switch
    assert gov.stopping(gov.ke_switch - eps) == pytest.approx(gov.stopping(gov.ke_switch + eps), rel=1e-6)
    # far above the switch the brake decelerates at constant torque: distance grows like KE / kappa
    assert gov.stopping(11.0) - gov.stopping(10.0) == pytest.approx(1.0 / gov.kappa)


def test_refuses_what_it_cannot_certify(scene):
    with pytest.raises(ValueError, match="torque limits"):
        BrakingGovernor(paper_scene(), sim_dt=0.01)
    with pytest.raises(ValueError, match="sim_dt"):
        BrakingGovernor(scene, sim_dt=0.0)
    with pytest.raises(ValueError, match="governor"):
        gym.make("apf_envs/PlanarArms-v0", limits=True, governor="energy")
    with pytest.raises(ValueError, match="exact_audit"):
        gym.make("apf_envs/PlanarArms-v0", limits=True, governor="braking", exact_audit=False)
    with pytest.raises(ValueError, match="torque limits"):
        gym.make("apf_envs/PlanarArms-v0", governor="braking").reset(seed=0)


def test_the_brake_follows_the_theorem(scene):
    """From a fast state, the kernel's brake keeps every motor torque inside its limit, makes
    sqrt(KE) fall at kappa / sqrt(2) per second while KE > KE_s, stops the arms, and no link point
    travels farther than alpha S(KE_0)."""
    gov = BrakingGovernor(scene, sim_dt=0.005)
    sim = VecSimulator(scene, shield=None, control="torque", ctrl_dt=0.05, sim_dt=0.005, scheme="rk4")
    q0 = np.concatenate([np.asarray(q, float) for q in scene.initial])
    dq0 = np.array([1.0, -1.5, 2.0, -2.0, -1.0, 1.5, -2.0, 2.0])
    sim.reset(q0, dq0)
    ke0 = float(sim.kinetic[0])
    assert ke0 > 10 * gov.ke_switch
    from apf_envs.dynamics import forward_kinematics

    def points(q):
        return np.concatenate([np.asarray(forward_kinematics(arm, qi)[0]) for arm, qi in
                               zip(scene.arms, scene.split(q))]).reshape(-1, 2)

    p0, travel, kes = points(sim.q[0]), 0.0, [ke0]
    prev = p0
    for _ in range(60):
        sim.brake(np.ones(1, dtype=bool), gov.brake_action)
        assert np.all(sim.torque_excess == 0), "the brake's torque was clipped"
        lim = np.concatenate([a.torque_limits for a in scene.arms])
        assert np.all(sim.applied_torque[0] <= lim + 1e-9)
        p = points(sim.q[0])
        travel = max(travel, float(np.max(np.linalg.norm(p - p0, axis=-1))))
        prev = p
        kes.append(float(sim.kinetic[0]))
    del prev
    roots = np.sqrt(np.array(kes))
    fast = np.flatnonzero(np.array(kes[1:]) > 4 * gov.ke_switch)
    assert len(fast) >= 2
    slope = np.diff(roots[: fast[-1] + 2]) / 0.05
    assert np.allclose(slope[:-1], -gov.kappa / math.sqrt(2), rtol=1e-3)
    assert kes[-1] < 1e-8 * ke0  # at rest
    assert travel <= gov.alpha.max() * gov.stopping(ke0)


@pytest.mark.parametrize("control", ["torque", "impedance"])
def test_governed_env_under_violent_actions(control):
    env = gym.make("apf_envs/PlanarArms-v0", task="random", limits=True, governor="braking", control=control,
                   tau_max=200.0, max_cycles=200)
    core = env.unwrapped._task
    lim = np.concatenate([a.torque_limits for a in core.scene.arms])
    rng = np.random.default_rng(1)
    obs, info = env.reset(seed=1)
    braked = 0
    for k in range(300):
        kind = k % 3
        a = (env.action_space.sample() if kind == 0 else rng.choice([-1.0, 1.0], size=env.action_space.shape)
             if kind == 1 else np.ones(env.action_space.shape))
        obs, r, term, trunc, info = env.step(a.astype(np.float32))
        assert info["exact_clearance"] > 0, "an overlap"
        assert info["joint_limit_clearance"] > 0, "a joint past its limit"
        assert info["braking_margin"] >= 0 and info["joint_braking_margin"] >= 0, "outside the safe set"
        assert info["certificate_holds"]
        assert np.all(core.sim.applied_torque[0] <= lim + 1e-9)
        braked += bool(info["braked"]) or info["governor_blend"] < 1.0
        if term or trunc:
            obs, info = env.reset()
    assert braked > 0  # the test exercised the brake (alone, or blended in)


def test_per_env_worlds_get_their_own_constants():
    """With randomized masses every env's governor is built from its own world's masses, and the
    batch still stays in the safe set under full push."""
    from apf_envs.envs import PlanarArmsVectorEnv

    env = PlanarArmsVectorEnv(num_envs=4, task="random", limits=True, governor="braking", control="torque",
                              tau_max=200.0, randomize=dict(mass_scale=(0.7, 1.3)))
    env.reset(seed=3)
    core = env._task
    kappas = {g.kappa for g in core._governors}
    assert len(kappas) > 1  # the worlds' masses differ, so do their brakes
    for b, g in enumerate(core._governors):
        ref = BrakingGovernor(core.world_scene(b), core.sim.sim_dt)
        assert g.kappa == ref.kappa and np.array_equal(g.alpha, ref.alpha)
    for _ in range(60):
        _, _, term, trunc, info = env.step(np.ones(env.action_space.shape, np.float32))
        assert np.all(info["braking_margin"] >= 0) and np.all(info["joint_braking_margin"] >= 0)
        assert np.all(info["exact_clearance"] > 0)


def test_govern_refuses_a_simulator_without_torque_limits():
    """The blend mixes two torques within the limits; a scene without them is refused by name."""
    sim = VecSimulator(paper_scene(), shield="apf", control="torque")
    with pytest.raises(ValueError, match="govern needs torque limits"):
        sim.govern(np.zeros(8))
