"""Torque and joint limits (issue 12): the scene's data, its checks, and what the simulator does with them."""

import dataclasses
import math

import numpy as np
import pytest

from apf_envs.dynamics import gravity
from apf_envs.scene import arms8x6_scene, holding_torque_limits, paper_scene


def test_max_gravity_torque_is_the_supremum_over_configurations():
    """Arm.max_gravity_torque bounds |g_j(q)| over 2e4 random q and is reached stretched horizontally."""
    rng = np.random.default_rng(0)
    for arm in paper_scene().arms + arms8x6_scene().arms[:1]:
        bound = arm.max_gravity_torque(9.81)
        q = rng.uniform(-math.pi, math.pi, size=(20000, arm.dof))
        g = np.abs(gravity(arm, q, 9.81))
        assert np.all(g <= bound * (1 + 1e-12))
        flat = np.zeros(arm.dof)  # every link horizontal: the supremum
        np.testing.assert_allclose(np.abs(gravity(arm, flat, 9.81)), bound, rtol=1e-12)


def test_presets_with_limits():
    scene = paper_scene(limits=True)
    # issue 23: the presets carry joint limits by default (the first joint's keep each first link off
    # its pedestal); joint_limits=False is the paper's free arm
    assert scene.has_limits and not paper_scene(joint_limits=False).has_limits
    assert paper_scene().has_limits and paper_scene().arms[0].torque_limits is None
    assert paper_scene().arms[0].joint_limits == scene.arms[0].joint_limits
    for arm in scene.arms:
        assert np.all(np.asarray(arm.torque_limits) >= 2 * arm.max_gravity_torque(9.81))
    assert scene.arms[0].torque_limits == holding_torque_limits(scene.arms[0])
    lo, hi = scene.joint_limit_vectors()
    for q in (np.concatenate(scene.initial), np.concatenate(scene.goals)):
        assert np.all((lo < q) & (q < hi))
    assert np.all(np.isinf(paper_scene().torque_limit_vector()))
    assert arms8x6_scene(limits=True).has_limits


@pytest.mark.parametrize("limits, message", [
    ((10.0, 10.0, 10.0), "must have 4 entries"),
    ((10.0, 0.0, 10.0, 10.0), "must be > 0"),
    ((10.0, math.inf, 10.0, 10.0), "must be finite"),
    ((10.0, -1.0, 10.0, 10.0), "must be > 0"),
])
def test_bad_torque_limits_are_refused(limits, message):
    arm = paper_scene().arms[0]
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(arm, torque_limits=limits)


@pytest.mark.parametrize("limits, message", [
    (((0, 1),) * 3, r"4 pairs"),
    (((0, 1), (1, 0), (0, 1), (0, 1)), r"joint_limits\[1\].*lower < upper"),
    (((0, 1), (0, math.nan), (0, 1), (0, 1)), r"joint_limits\[1\].*finite"),
    ("abc", "pairs"),
])
def test_bad_joint_limits_are_refused(limits, message):
    arm = paper_scene().arms[0]
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(arm, joint_limits=limits)


def test_limits_too_small_to_hold_the_goal_name_arm_and_joint():
    scene = paper_scene(limits=True)
    weak = dataclasses.replace(scene.arms[1], torque_limits=(180.0, 5.0, 20.0, 10.0))
    with pytest.raises(ValueError, match=r"arm 1 joint 1: torque limit 5 N m cannot hold the goal"):
        dataclasses.replace(scene, arms=(scene.arms[0], weak))


def test_start_or_goal_outside_the_joint_limits_names_the_joint():
    scene = paper_scene(limits=True)
    narrow = dataclasses.replace(scene.arms[0], joint_limits=((0.6, 2.6), (-1.0, 1.0), (-3.0, 3.0), (-3.0, 3.0)))
    with pytest.raises(ValueError, match=r"Scene.initial\[0\] \(arm 0\) joint 1 is 1.5708 rad, outside"):
        dataclasses.replace(scene, arms=(narrow, scene.arms[1]))
    goal_only = dataclasses.replace(scene, initial=None)
    with pytest.raises(ValueError, match=r"Scene.goals\[0\] \(arm 0\) joint 1 is -1.5708 rad, outside"):
        dataclasses.replace(goal_only, arms=(narrow, scene.arms[1]))
    with pytest.raises(ValueError, match="rho_joint"):
        dataclasses.replace(scene, rho_joint=0.0)


def _admissible_states(scene, shield, rng, n):
    """n random (q, dq) of the scene within its joint limits (at least rho_joint inside them) with
    every guarded pair of ``shield`` at D - r > 0."""
    lo, hi = scene.joint_limit_vectors()
    lo, hi = np.maximum(lo, -math.pi) + scene.rho_joint, np.minimum(hi, math.pi) - scene.rho_joint
    out = []
    while len(out) < n:
        q = rng.uniform(lo, hi)
        if np.all(shield(q).gap > 0):
            out.append((q, rng.normal(0.0, 2.0, scene.nq)))
    return out


@pytest.mark.parametrize("control", ["torque", "impedance"])
def test_the_plant_receives_the_clipped_total_torque(control):
    """The compiled right-hand side equals M^-1 (clip(g + tau_avoid + tau_policy) - g - C dq), with
    the numpy dynamics and shield, and its power takes off what the motors could not deliver."""
    from apf_envs.dynamics import coriolis, mass_matrix
    from apf_envs.integrate import Simulator
    from apf_envs.shield import APFShield

    scene = paper_scene(limits=True)
    shield = APFShield(scene)
    sim = Simulator(scene, shield="apf", control=control, integrator="reference")
    lim = scene.torque_limit_vector()
    A, B = scene.gain_vectors()
    rng = np.random.default_rng(3)
    clipped = 0
    for q, dq in _admissible_states(scene, shield, rng, 40):
        action = rng.uniform(-300, 300, scene.nq) if control == "torque" else q + rng.uniform(-3, 3, scene.nq)
        y = np.concatenate([q, dq, [0.0]])
        d, _ = sim._kernel_rhs(y, action)
        pol = action if control == "torque" else -A * (q - action) - B * dq
        tau_avoid = shield(q).torque
        for arm, s in zip(scene.arms, scene.arm_slices):
            g = gravity(arm, q[s], scene.gravity)
            demand = g + tau_avoid[s] + pol[s]
            applied = np.clip(demand, -lim[s], lim[s])
            clipped += np.count_nonzero(applied != demand)
            ddq = np.linalg.solve(mass_matrix(arm, q[s]), applied - g - coriolis(arm, q[s], dq[s]))
            np.testing.assert_allclose(d[scene.nq:][s], ddq, rtol=1e-9, atol=1e-9)
        supplied = pol + (A * (q - action) if control == "impedance" else 0.0)
        demand_all = np.concatenate([gravity(a, q[s], scene.gravity) for a, s in zip(scene.arms, scene.arm_slices)])
        demand_all = demand_all + tau_avoid + pol
        excess_all = demand_all - np.clip(demand_all, -lim, lim)
        np.testing.assert_allclose(d[-1], dq @ (supplied - excess_all), rtol=1e-9, atol=1e-9)
    assert clipped > 20  # the case the test is about: many joints saturated


def _drive(env, steps, rng, num_envs):
    """Step a vector env with blocks of uniform, bang-bang and constant-push actions; yield infos."""
    shape = (num_envs,) + env.single_action_space.shape
    push = rng.choice([-1.0, 1.0], size=shape)
    env.reset(seed=1)
    for k in range(steps):
        kind = (k // 20) % 3
        a = rng.uniform(-1, 1, shape) if kind == 0 else (rng.choice([-1.0, 1.0], size=shape) if kind == 1 else push)
        yield env.step(a.astype(np.float32))[-1]


@pytest.mark.parametrize("control", ["torque", "impedance"])
def test_joint_limits_hold_inside_the_certificate(control):
    """Joint limits without torque limits: random, bang-bang and full-push actions never take a joint to
    its limit, the first links never reach their mounts, and the certificate (joint-limit terms
    included in W) holds on every step."""
    import gymnasium as gym

    import apf_envs  # noqa: F401

    base = paper_scene(limits=True)
    scene = dataclasses.replace(base, arms=tuple(dataclasses.replace(a, torque_limits=None) for a in base.arms))
    kw = dict(tau_max=100.0) if control == "torque" else {}
    env = gym.make_vec("apf_envs/PlanarArms-v0", num_envs=8, vectorization_mode="vector_entry_point", scene=scene,
                       task="random", control=control, **kw)
    rng = np.random.default_rng(5)
    lo = np.inf
    for info in _drive(env, 150, rng, 8):
        assert "applied_torque" not in info and "unguarded" not in info  # no torque limits: nothing to report
        lo = min(lo, float(np.min(info["joint_limit_clearance"])))
        assert np.all(info["joint_limit_clearance"] > 0)
        assert np.all(info["mount_clearance"] > 0)
        assert np.all(info["certificate_holds"])
        assert np.all(info["cost"] == 0)
    assert lo < base.rho_joint  # the joint-limit terms acted (a joint came within their range)


@pytest.mark.parametrize("control", ["torque", "impedance"])
def test_the_limited_env_never_raises_nor_exceeds_a_limit(control):
    """limits=True at a policy torque scale above the motors': no exception, every joint's applied
    torque within its limit on every accepted integrator evaluation, the saturation reported and the
    certificate's premise marked failed where it was."""
    import gymnasium as gym

    import apf_envs  # noqa: F401

    kw = dict(tau_max=200.0) if control == "torque" else {}
    env = gym.make_vec("apf_envs/PlanarArms-v0", num_envs=8, vectorization_mode="vector_entry_point", task="random",
                       control=control, limits=True, **kw)
    sim = env.unwrapped._task.sim
    lim = env.unwrapped.scene.torque_limit_vector()
    rng = np.random.default_rng(6)
    saturated, contact = 0, np.zeros(8, dtype=bool)
    for info in _drive(env, 150, rng, 8):
        assert np.all(sim.applied_torque <= lim * (1 + 1e-12))
        assert np.all(info["applied_torque"] <= lim.max())
        sat = info["torque_saturated"]
        np.testing.assert_array_equal(sat, info["torque_excess"] > 0)
        assert not np.any(info["certificate_holds"][sat])  # env-level infos: (N,)
        # unguarded: the brake failed too, or the env was already in contact (an earlier unguarded step)
        assert np.all(info["unguarded"] <= (info["fallback"] | contact))
        contact = info["cost"] > 0
        saturated += int(sat.sum())
    assert saturated > 0



def test_the_limited_acceleration_at_a_barriers_edge_comes_from_the_clipped_torque():
    """A state a hair outside an APF term's barrier (D - r about 1e-16 m after bisection), where
    tau_avoid is astronomical and the motors saturate: the compiled acceleration is the one the
    clipped motor torque gives, M ddq + C dq + g = clip(g + tau_avoid + tau_policy) (the tests' oracle
    dynamics). Formed as rhs + tau_policy, the clip cancelled tau_avoid in rounding: the acceleration
    was that of zero motor torque beyond g."""
    import gymnasium as gym

    import apf_envs  # noqa: F401  (registers the envs)
    from apf_envs import kernel
    from benchmarks.sampled_data import _rhs, barrier_edge_state
    from tests.oracle import dynamics as odyn

    env = gym.make("apf_envs/PlanarArms-v0", task="random", control="torque", tau_max=200.0, limits=True)
    env.reset(seed=0)
    core = env.unwrapped._task
    sim, scene = core.sim, core.scene
    nq = scene.nq
    lim = scene.torque_limit_vector()
    rng = np.random.default_rng(0)
    for _ in range(3):
        y = barrier_edge_state(core, rng, rng.uniform(-1.0, 1.0, nq))[None]
        cmd = rng.uniform(-200.0, 200.0, nq)
        ddq = _rhs(sim, sim._model, kernel.TORQUE, cmd)(0.0, y[0])[nq:2 * nq]
        q, dq = y[0, :nq], y[0, nq:2 * nq]
        parts = [(odyn.mass_matrix(arm, q[sl]) @ ddq[sl] + odyn.bias_forces(arm, q[sl], dq[sl], g0=scene.gravity),
                  odyn.gravity(arm, q[sl], g0=scene.gravity)) for arm, sl in zip(scene.arms, scene.arm_slices)]
        applied, g = (np.concatenate(p) for p in zip(*parts))
        expected = np.clip(g + sim.shield_torque[0] + cmd, -lim, lim)  # what the motors deliver
        np.testing.assert_allclose(applied, expected, rtol=1e-6, atol=1e-6)
