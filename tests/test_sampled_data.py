"""The governor's blend (issue 23, item 3; ``apf_envs.braking``, "The blend") against the reference
integrator and an independent computation: periods started on the safe set's boundary at the
fastest approach (``benchmarks.sampled_data.boundary_state``, the speed scaled by a uniform draw),
under uniform and constant-push policies, each re-integrated by Radau at 1e-10 from its start under
the law it ran. The continuous trajectory stays in S at every instant checked inside the period,
by the tests' oracle geometry, and no pair overlaps. A blend keyed to the wrong set (its margin 2 cm
short of the governor's), or no blend at all, leaves S from the same starts: the test can fail."""

import gymnasium as gym
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import apf_envs  # noqa: F401  (registers the envs)
from apf_envs import kernel
from benchmarks.certificate_audit import oracle_contacts
from benchmarks.sampled_data import _rhs, barrier_edge_state, boundary_state, margins

PERIODS = 40
INSTANTS = 12  # inside each period, besides its end
TOL = 1e-9  # Radau's own error in a margin at 1e-10 is about this


def _start(core, gov, rng):
    return boundary_state(core, gov, rng, speed=float(rng.uniform()))


def _margin(gov, scene, y):
    return min(margins(gov, scene, y))


def _run(shield, policy, row=None, seed=3, governor="braking", start=_start, margin=_margin, periods=PERIODS):
    """Every period's smallest oracle margin over its instants and end, and whether a pair
    overlapped, re-integrated under the law it ran; ``row``: integrate kept periods under a
    ``World.gov`` row of one's own instead (the mutants; () for no blend). ``governor``, ``start``
    (core, governor, rng) -> a start state and ``margin`` (governor, scene, y) -> its smallest
    margin: the per-arm governor's (``tests/test_braking_per_arm.py``)."""
    env = gym.make("apf_envs/PlanarArms-v0", task="paper", control="torque", tau_max=30.0, limits=True,
                   governor=governor, shield=shield)
    env.reset(seed=0)
    core = env.unwrapped._task
    sim, gov, scene = core.sim, core.governor, core.scene
    nq = scene.nq
    rng = np.random.default_rng(seed)
    one = np.ones(1, dtype=bool)
    push = np.sign(rng.standard_normal(env.action_space.shape)).astype(np.float32)
    worst, overlaps, braked, blended = [], 0, 0, 0
    for _ in range(periods):
        y = sim.state_array
        y[0] = start(core, gov, rng)
        sim.restore(y, one)
        y0 = sim.state_array[0].copy()
        a = push if policy == "push" else rng.uniform(-1.0, 1.0, env.action_space.shape).astype(np.float32)
        cmd = core.command(core.check_actions(a[None], ~core.done)[0])[0]  # a done arm's entries are 0
        _, _, term, trunc, info = env.step(a)
        if info["braked"]:
            braked += 1
            act = np.zeros(nq)
            act[:2] = np.broadcast_to(gov.brake_action, (2,))
            f = _rhs(sim, sim._governor_model, kernel.BRAKE, act)
        else:
            blended += info["governor_blend"] < 1.0
            f = _rhs(sim, sim._model, kernel.TORQUE, cmd, gov_row=row)
        sol = solve_ivp(f, (0.0, sim.ctrl_dt), y0, method="Radau", rtol=1e-10, atol=1e-10, dense_output=True)
        assert sol.success
        low = np.inf
        for t in np.linspace(0.0, sim.ctrl_dt, INSTANTS + 2)[1:]:
            yt = sol.sol(t)
            low = min(low, margin(gov, scene, yt))
            overlaps += int(oracle_contacts(scene, yt[:nq])[0] <= 0)
        worst.append(low)
        if term or trunc:
            env.reset(seed=int(rng.integers(1 << 30)))
    return np.array(worst), overlaps, braked, blended


@pytest.mark.parametrize("shield", [None, "apf"])
@pytest.mark.parametrize("policy", ["uniform", "push"])
def test_the_continuous_trajectory_stays_in_the_safe_set(shield, policy):
    worst, overlaps, braked, blended = _run(shield, policy)
    assert blended >= 10, blended  # the brake took part
    assert overlaps == 0
    assert worst.min() >= -TOL, (worst.min(), int(np.sum(worst < -TOL)))


def _mutant_row(core, shift):
    row = core._governing.kernel_row().copy()
    row[..., kernel.G_MARGIN] -= shift
    return row[0]


def test_a_blend_keyed_to_the_wrong_set_or_none_leaves_it():
    """The mutants: the blend's boundary 2 cm outside S (the brake then comes in too late), and no
    blend (the policy's law alone), from the same boundary starts under full push."""
    env = gym.make("apf_envs/PlanarArms-v0", task="paper", control="torque", tau_max=30.0, limits=True,
                   governor="braking", shield=None)
    row = _mutant_row(env.unwrapped._task, 0.02)
    for mutant in (row, ()):
        worst, _, _, _ = _run(None, "push", row=mutant)
        assert np.sum(worst < -1e-6) > 0


def _governed(**kwargs):
    """A governed torque env reset at seed 0: (core, sim, governor, scene, nq, the brake's action)."""
    env = gym.make("apf_envs/PlanarArms-v0", control="torque", limits=True, governor="braking", **kwargs)
    env.reset(seed=0)
    core = env.unwrapped._task
    gov = core.governor
    act = np.zeros(core.scene.nq)
    act[:2] = np.broadcast_to(gov.brake_action, (2,))
    return core, core.sim, gov, core.scene, core.scene.nq, act


def test_the_blend_mixes_the_two_laws_by_the_oracles_lambda():
    """At states around S's boundary, the compiled closed loop's acceleration under the blend is
    lambda ddq_policy + (1 - lambda) ddq_brake, with lambda = clip(min(pair margin / BLEND, joint
    margin / JOINT_BLEND), 0, 1) from the oracle's exact clearances (``margins``): an independent
    check of the compiled clearances, S(KE), the brake and the mix."""
    core, sim, gov, scene, nq, act = _governed(task="paper", tau_max=30.0, shield="apf")
    rng = np.random.default_rng(5)
    lams = []
    for k in range(40):  # a fourth outside S (lambda 0), a fourth a hair inside (in the blend), the others inside
        speed = 1.2 if k % 4 == 0 else 0.999 if k % 4 == 1 else float(rng.uniform(0.0, 1.0))
        y = boundary_state(core, gov, rng, speed=speed)
        cmd = rng.uniform(-30.0, 30.0, nq)
        mixed = _rhs(sim, sim._model, kernel.TORQUE, cmd)(0.0, y)[nq:2 * nq]
        policy = _rhs(sim, sim._model, kernel.TORQUE, cmd, gov_row=())(0.0, y)[nq:2 * nq]
        brake = _rhs(sim, sim._governor_model, kernel.BRAKE, act)(0.0, y)[nq:2 * nq]
        pair, joint = margins(gov, scene, y)
        lam = float(np.clip(min(pair / gov.blend, joint / gov.joint_blend), 0.0, 1.0))
        lams.append(lam)
        np.testing.assert_allclose(mixed, lam * policy + (1.0 - lam) * brake, rtol=1e-9, atol=1e-9)
    lams = np.array(lams)
    assert np.any(lams == 0.0) and np.any((lams > 0.0) & (lams < 1.0))


def test_the_blend_at_a_barriers_edge_is_the_brake_exactly():
    """A state a hair outside an APF term's barrier (D - r about 1e-16 m after bisection: tau_avoid
    astronomical) and far outside S (lambda = 0): the blended acceleration is the brake's, to
    rounding. Found by the governor's stress run, where unguarded periods pass such states: the mix
    taken as rhs + tau_policy cancelled tau_avoid in rounding (motor torques of 8.6e9 N m reported)."""
    core, sim, gov, scene, nq, act = _governed(task="random", tau_max=200.0)
    rng = np.random.default_rng(0)
    for _ in range(3):
        y = barrier_edge_state(core, rng, 3.0)[None]  # fast: far outside S
        mixed = _rhs(sim, sim._model, kernel.TORQUE, rng.uniform(-200.0, 200.0, nq))(0.0, y[0])[nq:2 * nq]
        brake = _rhs(sim, sim._governor_model, kernel.BRAKE, act)(0.0, y[0])[nq:2 * nq]
        assert min(margins(gov, scene, y[0])) < 0
        np.testing.assert_allclose(mixed, brake, rtol=1e-9, atol=1e-9)
