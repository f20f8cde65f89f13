"""The braking governor under a declared disturbance bound (issue 23, item 4): the disturbance's
power bound against sampled states, the uncapped brake against the theorem's rates under the
worst-case (power-maximizing) disturbance, a capped brake and a disturbance-blind rate caught by
the same checks, and the governed env under violent actions with a disturbance within its bound."""

import math

import gymnasium as gym
import numpy as np
import pytest

import apf_envs  # noqa: F401  (registers the envs)
from apf_envs import certificate as cert
from apf_envs.braking import BrakingGovernor
from apf_envs.dynamics import forward_kinematics, mass_matrix
from apf_envs.integrate import VecSimulator
from apf_envs.scene import arms8x6_scene, paper_scene
from tests.inject import failed_periods
from tests.oracle import dynamics as odyn

ID = "apf_envs/PlanarArms-v0"
D = 0.3  # [N m] on every joint: below the paper scene's 0.359 N m


@pytest.fixture(scope="module")
def scene():
    return paper_scene(limits=True)


@pytest.mark.parametrize("name", ["paper", "arms8x6"])
def test_the_disturbance_power_bound_holds_on_sampled_states(name):
    """|dq^T d| <= |d|_inf disturbance_gain sqrt(2 KE) for every q, dq and sign pattern."""
    scene = paper_scene(limits=True) if name == "paper" else arms8x6_scene(limits=True)
    gov = BrakingGovernor(scene, 0.005)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(200):
        blocks = [mass_matrix(arm, rng.uniform(-math.pi, math.pi, arm.dof)) for arm in scene.arms]
        for _ in range(5):
            dq = rng.standard_normal(scene.nq) * rng.uniform(0.01, 10)
            u = math.sqrt(sum(float(dq[sl] @ M @ dq[sl]) for sl, M in zip(scene.arm_slices, blocks)))
            worst = max(worst, float(np.sum(np.abs(dq))) / u)  # the sign pattern sign(dq) maximizes the power
    assert worst <= gov.disturbance_gain
    assert worst >= 0.05 * gov.disturbance_gain  # a bound, not a blanket


def test_the_disturbance_gain_is_attained_to_half_by_the_worst_sign_pattern(scene):
    """The exact worst case at a configuration: max over dq of sum |dq_j| / sqrt(dq^T M dq) is the
    dual norm, sqrt(sum over arms of max over signs s of s^T M_A^-1 s). Over 300 configurations it
    reaches 51 % of disturbance_gain: a gain half as large (a bound too small) fails here."""
    import itertools

    gov = BrakingGovernor(scene, 0.005)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(300):
        total = 0.0
        for arm in scene.arms:
            inv = np.linalg.inv(mass_matrix(arm, rng.uniform(-math.pi, math.pi, arm.dof)))
            total += max(float(np.array(s) @ inv @ np.array(s)) for s in itertools.product((-1.0, 1.0), repeat=arm.dof))
        worst = max(worst, math.sqrt(total))
    assert worst <= gov.disturbance_gain
    assert worst >= 0.5 * gov.disturbance_gain


def test_the_bound_the_brake_overcomes_is_refused_above_and_named(scene):
    gov = BrakingGovernor(scene, 0.005)
    top = gov.kappa / gov.disturbance_gain
    assert 0.3 < top < 0.4  # paper scene with its preset limits: 0.359 N m
    ok = BrakingGovernor(scene, 0.005, disturbance_bound=0.99 * top)
    assert ok.kappa_net == pytest.approx(0.01 * gov.kappa) and ok.k_max == math.inf and ok.ke_switch == 0
    with pytest.raises(ValueError, match=r"arm 1 joint 2.*below 0\.3589"):
        BrakingGovernor(scene, 0.005, disturbance_bound=top)
    with pytest.raises(ValueError, match="governor='braking' cannot certify a disturbance of bound 0.5 N m"):
        gym.make(ID, limits=True, governor="braking", disturbance=dict(kind="step", magnitude=0.5))
    for bad in (-0.1, math.nan, math.inf, True):
        with pytest.raises(ValueError, match="disturbance_bound"):
            BrakingGovernor(scene, 0.005, disturbance_bound=bad)
    # undisturbed: the constants and the stopping distance are those of the capped brake
    assert gov.kappa_net == gov.kappa and gov.k_max == pytest.approx(100.0)
    assert ok.stopping(2.0) == pytest.approx(2.0 / ok.kappa_net)


def _brake_run(scene, gov, action, sim_dt=0.005, periods=300):
    """Brake from a fast state under d = D sign(dq) (held per period: the power-maximizing sign),
    returning sqrt(KE) after each period, the largest link-point travel and the drift of the
    points between period 100 and the end."""
    sim = VecSimulator(scene, shield=None, control="torque", ctrl_dt=0.05, sim_dt=sim_dt, scheme="rk4")
    q0 = np.concatenate([np.asarray(q, float) for q in scene.initial])
    sim.reset(q0, np.array([1.0, -1.5, 2.0, -2.0, -1.0, 1.5, -2.0, 2.0]))

    def points(q):
        return np.concatenate([np.asarray(forward_kinematics(a, qi)[0]) for a, qi in
                               zip(scene.arms, scene.split(q))]).reshape(-1, 2)

    p0, travel, roots, ke0 = points(sim.q[0]), 0.0, [math.sqrt(sim.kinetic[0])], float(sim.kinetic[0])
    lim = np.concatenate([a.torque_limits for a in scene.arms])
    for k in range(periods):
        sim.disturb((D * np.where(sim.dq[0] >= 0, 1.0, -1.0))[None])
        sim.brake(np.ones(1, dtype=bool), action)
        assert np.all(sim.torque_excess == 0)
        assert np.all(sim.applied_torque[0] <= (1 - gov.torque_headroom) * lim + 1e-9)
        p = points(sim.q[0])
        travel = max(travel, float(np.max(np.linalg.norm(p - p0, axis=-1))))
        roots.append(math.sqrt(sim.kinetic[0]))
        if k == 99:
            stopped = p
    return np.array(roots), travel, float(np.max(np.linalg.norm(p - stopped, axis=-1))), ke0


def _theorem_holds(gov, roots, travel, drift, ke0):
    fast = roots[1:] ** 2 > 0.05 * ke0
    slope = (np.diff(roots) / 0.05)[fast]  # while moving (the chatter at rest is the integrator's)
    return (len(slope) >= 3 and bool(np.all(slope <= -gov.kappa_net / math.sqrt(2) * (1 - 1e-3)))
            and travel <= gov.alpha.max() * gov.stopping(ke0) and drift <= 0.15)


def test_the_uncapped_brake_stops_under_the_worst_disturbance_and_the_mutants_do_not(scene):
    """sqrt(KE) falls at least kappa_net / sqrt(2) per second, no point travels farther than
    alpha S(KE_0), and the stopped arms stay put to within the integrator's chatter (RK4 on the
    brake's discontinuity at rest: 7 cm over 10 s at sim_dt 5 ms, against 27 cm capped)."""
    gov = BrakingGovernor(scene, 0.005, disturbance_bound=D)
    assert _theorem_holds(gov, *_brake_run(scene, gov, gov.brake_action))
    # mutant 1: the brake capped at k_max = 0.5 / sim_dt, as without a disturbance: it drifts
    capped = gov.brake_action.copy()
    capped[1] = 0.5 / 0.005
    assert not _theorem_holds(gov, *_brake_run(scene, gov, capped))
    # mutant 2: a stopping rate blind to the disturbance (kappa_net = kappa): the measured fall is slower
    blind = BrakingGovernor(scene, 0.005, disturbance_bound=D)
    blind.kappa_net = blind.kappa
    assert not _theorem_holds(blind, *_brake_run(scene, gov, gov.brake_action))


@pytest.mark.parametrize("kind", ["step", "uniform"])
def test_governed_env_with_a_disturbance_in_its_bound_under_violent_actions(kind):
    env = gym.make(ID, task="random", limits=True, governor="braking", control="torque", tau_max=200.0,
                   max_cycles=200, disturbance=dict(kind=kind, magnitude=D))
    assert env.unwrapped._task.governor.disturbance_bound == D
    rng = np.random.default_rng(1)
    env.reset(seed=1)
    env.action_space.seed(1)
    braked = 0
    for k in range(240):
        a = (env.action_space.sample() if k % 3 == 0 else rng.choice([-1.0, 1.0], size=env.action_space.shape)
             if k % 3 == 1 else np.ones(env.action_space.shape))
        _, _, term, trunc, info = env.step(a.astype(np.float32))
        assert info["exact_clearance"] > 0 and info["joint_limit_clearance"] > 0
        assert info["braking_margin"] >= 0 and info["joint_braking_margin"] >= 0
        assert info["certificate"] == cert.CERTIFIED, cert.premise_names(info["certificate_premises"])
        assert info["disturbance_torque"] <= D
        braked += bool(info["braked"]) or info["governor_blend"] < 1.0
        if term or trunc:
            env.reset()
    assert braked > 0  # the brake took part (alone, or blended in)


def test_a_disturbance_past_its_declared_bound_voids_with_the_premise():
    env = gym.make(ID, limits=True, governor="braking",
                   disturbance=dict(kind="step", magnitude=0.3, bound=0.2, start=0.0))
    _, info = env.reset(seed=0)
    for _ in range(5):
        _, _, _, _, info = env.step(env.action_space.sample())
    assert info["disturbance_torque"] > 0.2
    assert info["certificate"] == cert.VOID and info["certificate_premises"] & cert.DISTURBANCE


def test_governed_vector_env_with_a_disturbance_on_the_threaded_loop_matches_the_serial_one():
    """N = 16 envs (``kernel.PARALLEL_MIN_BATCH``: the threaded loop) under a uniform disturbance in its
    bound and violent actions: certified, apart and within the joint limits at every step, and every
    env's trajectory bit for bit that of the serial loop (the first 15 envs of an N = 15 run with the
    same seeds and actions; the threaded loop once lost failed periods, issue 23)."""
    from apf_envs import kernel

    kwargs = dict(task="random", limits=True, governor="braking", control="torque", tau_max=200.0, max_cycles=200,
                  disturbance=dict(kind="uniform", magnitude=D))
    runs = {}
    for n in (kernel.PARALLEL_MIN_BATCH - 1, kernel.PARALLEL_MIN_BATCH):
        env = gym.make_vec(ID, num_envs=n, vectorization_mode="vector_entry_point", **kwargs)
        rng = np.random.default_rng(3)
        env.reset(seed=list(range(n)))
        qs, braked = [], 0
        for _ in range(60):
            a = rng.choice([-1.0, 1.0], size=(kernel.PARALLEL_MIN_BATCH,) + env.single_action_space.shape)[:n]
            _, _, _, _, info = env.step(a.astype(np.float32))
            assert np.all(info["certificate"] == cert.CERTIFIED)
            assert np.all(info["exact_clearance"] > 0) and np.all(info["joint_limit_clearance"] > 0)
            braked += int(np.sum(info["braked"]))
            qs.append(env.unwrapped._task.sim.state_array[:kernel.PARALLEL_MIN_BATCH - 1].copy())
        assert braked > 0
        runs[n] = np.stack(qs)
        env.close()
    np.testing.assert_array_equal(runs[kernel.PARALLEL_MIN_BATCH], runs[kernel.PARALLEL_MIN_BATCH - 1])


def test_the_governed_arms_stay_in_the_safe_set_under_a_disturbance():
    """Issue 23's long audit: under a 0.3 N m step disturbance the integrated brake chatters at rest, and
    with a governor that braked whole periods the arms crept (7 cm in 10 s) out of the safe set and
    into contact over 5,000 steps (void, never certified). Under the blend (the brake mixed in near
    the boundary of S) and the holding brake of a period braked alone, the arms move under random
    actions for the whole episode (10 s or more) and every step is certified, in S and apart."""
    env = gym.make(ID, task="random", limits=True, governor="braking", control="torque", tau_max=200.0,
                   max_cycles=2000, disturbance=dict(kind="step", magnitude=D, start=0.0))
    core = env.unwrapped._task
    env.reset(seed=0)
    env.action_space.seed(0)
    q0 = core.sim.q[0].copy()
    steps = blended = 0
    term = trunc = False
    while not (term or trunc):
        _, _, term, trunc, info = env.step(env.action_space.sample())
        assert info["certificate"] == cert.CERTIFIED, cert.premise_names(info["certificate_premises"])
        assert info["exact_clearance"] > 0
        assert info["braking_margin"] >= 0 and info["joint_braking_margin"] >= 0
        steps += 1
        blended += info["governor_blend"] < 1.0
    assert steps >= 1000 and blended > steps // 2
    assert np.abs(core.sim.q[0] - q0).max() > 0.1  # the arms were not simply held


def test_the_holding_brake_engages_on_an_arm_braked_to_within_one_period_of_rest():
    """The holding brake's engaging speed (``kappa_net ctrl_dt`` on sqrt(2 KE)): an arm moving
    slower than that when its period is braked is stopped by that period (dq exactly 0) and held
    by it. The period is braked alone by injection (its policy run reported failed); the arm starts
    moving at half the engaging speed, and an engaging speed of 0 (only an arm already at rest held)
    leaves the integrated brake chattering: dq is not 0 after the period."""
    env = gym.make(ID, task="random", limits=True, governor="braking", control="torque", tau_max=200.0,
                   max_cycles=200, disturbance=dict(kind="step", magnitude=D, start=0.0))
    core = env.unwrapped._task
    env.reset(seed=0)
    env.action_space.seed(0)
    engaging = core._governing.kappa_net * core.sim.ctrl_dt
    assert engaging > 0
    nq = core.scene.nq
    Y = core.sim.state_array
    q, dq = Y[0, :nq], np.linspace(1.0, -1.0, nq)
    speed = odyn.scene_speed(core.scene, q, dq)  # sqrt(2 KE)
    Y[0, nq:2 * nq] = dq * 0.5 * engaging / speed  # half the engaging speed
    core.sim.restore(Y, np.array([True]))
    with failed_periods(core.sim):  # the period braked alone: its policy run reported failed
        _, _, term, trunc, info = env.step(env.action_space.high)
    assert info["braked"] and info["certificate"] == cert.CERTIFIED
    np.testing.assert_array_equal(core.sim.dq[0], 0.0)  # stopped by the braked period
    for _ in range(50):  # and free to move again under the blend, certified
        _, _, term, trunc, info = env.step(env.action_space.sample())
        assert info["certificate"] == cert.CERTIFIED, cert.premise_names(info["certificate_premises"])


@pytest.mark.parametrize("name", ["paper", "arms8x6"])
def test_the_brake_overcoming_a_disturbance_implies_the_holding_torque(name):
    """The holding brake's premise (a held joint resists gravity plus the disturbance within the
    brake's share of its limit, ``(1 - h) tau_lim_j - max|g_j| - D > 0``) follows from the refusal
    of a bound the brake cannot overcome: spare_j >= kappa gamma_j > D G gamma_j >= D, as
    G gamma_j >= 1 (``BrakingGovernor.holding_margin``). Checked just below the largest bound
    accepted, where the margin is smallest."""
    scene = paper_scene(limits=True) if name == "paper" else arms8x6_scene(limits=True)
    largest = BrakingGovernor(scene, 0.005)
    bound = 0.999 * largest.kappa / largest.disturbance_gain
    gov = BrakingGovernor(scene, 0.005, disturbance_bound=bound)
    assert gov.holding_margin > 0
    usable = (1 - gov.torque_headroom) * np.concatenate([np.asarray(a.torque_limits, float) for a in scene.arms])
    assert gov.holding_margin == pytest.approx(float(np.min(usable - gov.gravity_bound - bound)))
    assert np.all(gov.disturbance_gain * gov.gamma >= 1.0)  # the lemma's step G gamma_j >= 1


def test_the_holding_brake_stops_exactly_the_arms_it_leaves_below_the_engaging_speed():
    """``VecSimulator.brake(hold=h)``: after the integrated braked period, an env with sqrt(2 KE) <= h
    is stopped (dq = 0), one above it is left as the integration left it. From 16 start speeds
    between 1 and 40 times h (the uncapped brake removes kappa / kappa_net, about 6 h, a period), each run
    twice from the same state, without and with the hold: the arms ending above h keep their
    velocity bit for bit. Kills an engaging speed larger than declared (x 10)."""
    scene = paper_scene(limits=True)
    gov = BrakingGovernor(scene, 0.01, disturbance_bound=D)
    n = 16
    sim = VecSimulator(scene, None, control="torque", num_envs=n)
    q = np.tile(scene.flat(scene.initial), (n, 1))
    sim.reset(q)
    h = gov.kappa_net * sim.ctrl_dt
    dq = np.tile(np.linspace(1.0, -1.0, scene.nq), (n, 1))
    speed = odyn.scene_speed(scene, q[0], dq[0])
    dq *= (h * np.linspace(1.0, 40.0, n) / speed)[:, None]
    start = sim.state_array
    start[:, scene.nq:2 * scene.nq] = dq
    envs = np.ones(n, dtype=bool)
    ends = []
    for hold in (None, h):
        sim.restore(start, envs)
        sim.brake(envs, gov.brake_action, hold=hold)
        ends.append((np.sqrt(2.0 * np.maximum(sim.kinetic, 0.0)), sim.dq.copy()))
    (free_speed, free_dq), (_, held_dq) = ends
    above = free_speed > h
    assert np.any(above & (free_speed < 10 * h)), "no arm ends between h and 10 h: the test would not see x 10"
    np.testing.assert_array_equal(held_dq[above], free_dq[above])
    np.testing.assert_array_equal(held_dq[~above], 0.0)


def test_an_arm_at_rest_whose_period_is_braked_alone_is_held_where_it_is():
    """Under the disturbance, a period braked alone from rest (its policy run injected as failed) holds
    the arm where it is, dq and q exactly unchanged, for ten such periods: the integrated brake would
    chatter on its discontinuity at rest and let the disturbance move it. Kills the mutant that holds
    no arm at rest."""
    env = gym.make(ID, task="random", limits=True, governor="braking", control="torque", tau_max=200.0,
                   max_cycles=200, disturbance=dict(kind="step", magnitude=D, start=0.0))
    core = env.unwrapped._task
    env.reset(seed=0)
    sim = core.sim
    q0 = sim.q[0].copy()
    assert np.all(sim.dq[0] == 0.0)
    with failed_periods(sim):
        for _ in range(10):
            _, _, _, _, info = env.step(env.action_space.high)
            assert info["braked"] and info["certificate"] == cert.CERTIFIED
            np.testing.assert_array_equal(sim.dq[0], 0.0)
            np.testing.assert_array_equal(sim.q[0], q0)
