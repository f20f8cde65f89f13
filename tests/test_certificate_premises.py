"""Each premise of the certificate, violated on purpose at a state built for it, voids the
certificate with its own bit (issue 23, item 6: the hand mutants of ``envs/core.py``'s
certificate code that ``tests/test_certificate.py`` let live die here). Every case reads the
env's own info at the built state: ``ArmsCore._info`` of the current states, as a reset does."""

import math

import gymnasium as gym
import numpy as np
import pytest

import apf_envs  # noqa: F401  (registers the gym ids)
from apf_envs import certificate as cert
from apf_envs import kernel
from apf_envs.scene import paper_scene
from tests.inject import failed_periods
from tests.oracle import dynamics as odyn

ID = "apf_envs/PlanarArms-v0"


def _info(core):
    N = core.num_envs
    return core._info(np.ones(N, dtype=bool), np.zeros((N, core.n_arms), dtype=bool), None)


def _with_speed(core, speed, direction=None):
    """Put env 0 at its current q with sqrt(2 KE) = speed along ``direction`` (default: every joint)."""
    scene, nq = core.scene, core.scene.nq
    Y = core.sim.state_array
    q = Y[0, :nq]
    dq = np.ones(nq) if direction is None else np.asarray(direction, float)
    Y[0, nq:2 * nq] = dq * speed / odyn.scene_speed(scene, q, dq)
    core.sim.restore(Y, np.array([True] + [False] * (core.num_envs - 1)))
    core.sim._report(np.array([True] + [False] * (core.num_envs - 1)))  # the kinetic energy and gaps of the new state


def _speed_for_margin(gov, guarded, target):
    """sqrt(2 KE) at which the pair margin c - margin - pa S(KE) equals ``target`` (the paper preset:
    pa is the same for both arms)."""
    s = (float(np.min(guarded)) - gov.margin - target) / float(np.max(gov.pair_alpha))
    knee = math.sqrt(2 * gov.ke_switch) / gov.k_max
    ke = gov.ke_switch + gov.kappa_net * (s - knee) if s >= knee else 0.5 * (s * gov.k_max) ** 2
    return math.sqrt(2 * ke)


@pytest.fixture
def governed():
    env = gym.make(ID, task="paper", limits=True, governor="braking", control="torque")
    env.reset(seed=0)
    return env.unwrapped._task


@pytest.mark.parametrize("target", [-5e-4, 5e-4])
def test_a_state_just_outside_the_braking_set_is_void_with_in_set(governed, target):
    """Half a millimetre outside S (pair margin -0.5 mm, every joint margin positive): void, premise
    ``in_set``; half a millimetre inside: certified. Kills ``&`` -> ``|`` of the two margins and a
    1 mm slack."""
    core = governed
    guarded = _info(core)["braking_margin"] + core.governor.margin  # at rest: S(0) = 0, margin = c - margin
    _with_speed(core, _speed_for_margin(core.governor, guarded[0], target))
    info = _info(core)
    assert float(np.min(info["braking_margin"])) == pytest.approx(target, abs=1e-9)
    assert np.all(info["joint_braking_margin"] > 0)
    worst = int(np.argmin(info["braking_margin"][0]))
    if target < 0:
        assert info["certificate"][0, worst] == cert.VOID and info["certificate_premises"][0, worst] & cert.IN_SET
    else:
        assert np.all(info["certificate"] == cert.CERTIFIED)


def test_a_braked_period_whose_brake_saturates_is_void_with_torque(governed):
    """A brake gain 50 times what the limits allow saturates the motors on a fast braked period:
    the braking certificate's torque premise fails. Kills the mutant that ignores a braked
    period's saturation."""
    core = governed
    core._governing.kappa = 50.0 * core._governing.kappa
    _with_speed(core, 2.0)
    rewards, term, trunc, info = core.step(np.zeros((1, core.scene.nq)))
    assert info["braked"][0] and info["torque_saturated"][0].any()
    assert np.all(info["certificate_premises"][0] & cert.TORQUE) and np.all(info["certificate"][0] == cert.VOID)


@pytest.mark.parametrize("scale, holds", [(1.0, True), (50.0, False)])
def test_a_blended_brake_that_would_exceed_a_limit_is_void_with_torque(governed, scale, holds):
    """The blend's torque premise: the compiled brake's gain set 50 times what the limits allow
    (``World.gov``'s kappa; k_max and the set unchanged), at a speed where the brake is blended in: its demand exceeds a
    limit (``VecSimulator.brake_demand`` > 1) and the certificate is void with ``torque``, where
    the true constants certify the same period. Kills the mutant that ignores the blended brake's
    demand."""
    core = governed
    row = core._governing.kernel_row().copy()
    row[..., kernel.G_KAPPA] *= scale
    core.sim.govern(row)
    guarded = _info(core)["braking_margin"] + core.governor.margin
    _with_speed(core, _speed_for_margin(core.governor, guarded, 0.5 * core.governor.blend))
    _, _, _, info = core.step(np.zeros((1, core.scene.nq)))
    assert 0.0 < info["governor_blend"][0] < 1.0 and not info["braked"][0]
    assert (core.sim.brake_demand[0] <= 1.0) == holds
    assert bool(np.all(info["certificate_premises"][0] & cert.TORQUE)) != holds
    assert bool(np.all(info["certificate"][0] == cert.CERTIFIED)) == holds


def test_a_term_below_its_certified_floor_is_void_with_in_set():
    """The energy certificate: V_bar set below the scene's W (every term's floor then above its
    gap for the nearest term): void, premise ``in_set``, for that term's arms. Kills the mutant
    that ignores ``holds``."""
    env = gym.make(ID, task="random")
    core = env.unwrapped._task
    for seed in range(50):  # a start with a term inside its range
        env.reset(seed=seed)
        info = _info(core)
        if np.any(info["clearance"] < core._rho):
            break
    assert np.all(info["certificate"] == cert.CERTIFIED)
    # the floor of a term at gap g is >= g when sqrt(V_bar) is small enough: V_bar = 0 puts every floor at rho
    core.V_bar[:] = 0.0
    info = _info(core)
    near = info["clearance"] < core._rho  # an arm with a term inside its range: its floor rho is above it
    assert near.any()
    assert np.all(info["certificate_premises"][near] & cert.IN_SET) and np.all(info["certificate"][near] == cert.VOID)


def test_an_unguarded_period_is_void_with_period():
    """Limits without the governor, full push: a period the brake cannot make safe runs unguarded
    and its certificate is void with the ``period`` premise. Kills the mutant that ignores it."""
    env = gym.make(ID, task="random", limits=True, control="torque", tau_max=200.0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    seen = 0
    push = np.sign(rng.standard_normal(env.action_space.shape)).astype(np.float32)
    for k in range(600):
        if k % 100 == 0:
            push = np.sign(rng.standard_normal(env.action_space.shape)).astype(np.float32)
        _, _, term, trunc, info = env.step(push)
        if info["unguarded"]:
            seen += 1
            assert info["certificate_premises"] & cert.PERIOD and info["certificate"] == cert.VOID
        if term or trunc:
            env.reset()
    assert seen > 0, "no unguarded period: the test would not see the premise"


def _put(core, q):
    """Env 0 at rest at configuration q (the guard bypassed: a built state, not a simulated one)."""
    nq = core.scene.nq
    Y = core.sim.state_array
    Y[0, :nq], Y[0, nq:2 * nq] = q, 0.0
    mask = np.array([True] + [False] * (core.num_envs - 1))
    core.sim.restore(Y, mask)
    core.sim._report(mask)


@pytest.mark.parametrize("depth", [5e-4, 0.05])
def test_an_overlap_is_void_with_audit(depth):
    """Arm 0's first joint turned until a link overlaps another body by ``depth`` (0.5 mm and 5 cm,
    by bisection on the angle against the env's exact audit): premise ``audit``. Kills the mutants
    that ignore the audit or give it 1 mm of slack."""
    env = gym.make(ID, task="paper", scene=paper_scene(joint_limits=False))  # no joint term joins the audit
    env.reset(seed=0)
    core = env.unwrapped._task
    q0 = core.sim.q[0].copy()

    def clearance(t):
        q = q0.copy()
        q[0] -= t  # arm 0 turns toward the floor and its pedestal's side
        _put(core, q)
        return float(np.min(_info(core)["exact_clearance"]))

    lo, hi = 0.0, 0.05
    while clearance(hi) > -depth:
        hi += 0.05
        assert hi < math.pi, "no overlap found"
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if clearance(mid) > -depth else (lo, mid)
    assert clearance(hi) == pytest.approx(-depth, abs=1e-6)
    info = _info(core)
    arm = int(np.argmin(info["exact_clearance"][0]))
    assert info["certificate_premises"][0, arm] & cert.AUDIT and info["certificate"][0, arm] == cert.VOID


def test_a_joint_past_its_limit_is_void_with_audit():
    """A joint 1 mrad past its limit: premise ``audit`` (with ``in_set``: the joint term's gap is
    negative). Kills the mutant whose audit ignores the joints."""
    env = gym.make(ID, task="paper")
    env.reset(seed=0)
    core = env.unwrapped._task
    lo, hi = core._joint_limits
    q = core.sim.q[0].copy()
    j = core._arm_starts[1] - 1  # arm 0's last joint: folded past its limit onto the link before it, no body
    q[j] = hi[j] + 1e-3  # touches (that pair is adjacent); a first joint would drive its link into its mount
    _put(core, q)
    info = _info(core)
    arm = int(np.searchsorted(core._arm_starts, j, side="right") - 1)
    assert info["joint_limit_clearance"][0, arm] == pytest.approx(-1e-3)
    assert np.all(info["exact_clearance"] > 0)  # the joint alone is past its limit
    assert info["certificate_premises"][0, arm] & cert.AUDIT


def test_a_mount_within_reach_of_a_limited_first_link_is_void_with_guarded():
    """Joint-0 limits too wide to keep a first link off its pedestal (proven bound -2 cm or so,
    ``certificate.mount_guard``): premise ``guarded`` on that arm, every step. (A free arm's bound
    is -inf; this one is finite, which kills the mutant that tolerates a bound above -1.)"""
    import dataclasses

    base = paper_scene()
    wide = dataclasses.replace(base, arms=tuple(dataclasses.replace(a, joint_limits=((0.1, math.pi - 0.1),) + tuple(
        a.joint_limits[1:])) for a in base.arms))
    guard = cert.mount_guard(wide)
    assert np.all((-1.0 < guard) & (guard < 0))
    env = gym.make(ID, scene=wide, task="paper")
    _, info = env.reset(seed=0)
    assert info["certificate"] == cert.VOID and "guarded" in cert.premise_names(info["certificate_premises"])


def test_the_governor_brakes_a_period_the_integrator_could_not_make_safe(governed):
    """A policy period that comes back failed (``VecStepInfo.failed``: no safe step, the state not
    advanced) is braked, whatever its (unchanged, in-set) end state says. The failure is injected:
    the simulator's step is wrapped to report it. Kills the mutant that brakes on the margins alone."""
    core = governed
    with failed_periods(core.sim):
        _, _, _, info = core.step(np.zeros((1, core.scene.nq)))
    assert info["braked"][0]


def test_a_period_that_ends_outside_the_set_is_braked_from_its_start(governed):
    """A blended period whose simulated end leaves S (injected: the end's speeds raised by 50 rad/s,
    as RK4's error can put it outside) is run again under the brake alone from the period's start,
    the state the theorem covers, not from that end. Kills the mutant that brakes from the policy's end."""
    core = governed
    sim, nq = core.sim, core.scene.nq
    one = np.ones(core.num_envs, dtype=bool)
    start = sim.state_array.copy()
    step = sim.step

    def overshoot(*args, **kwargs):
        out = step(*args, **kwargs)
        y = sim.state_array
        y[:, nq:2 * nq] += 50.0
        sim.restore(y, one)
        return out

    sim.step = overshoot
    try:
        _, _, _, info = core.step(np.zeros((1, nq)))
    finally:
        sim.step = step
    assert info["braked"][0] and info["certificate"][0, 0] == cert.CERTIFIED
    end = sim.state_array[0].copy()
    sim.restore(start, one, rewind=True)
    sim.brake(one, core._governing.brake_action)
    np.testing.assert_array_equal(sim.state_array[0, :2 * nq], end[:2 * nq])


def test_an_unguarded_governed_period_is_certified_on_the_blends_premises():
    """Under the governor, full push (16 envs): periods run unguarded (a state inside an APF envelope
    after a braked one) and are certified when in S with the audit clear, since the blend's theorem
    does not need the integrator's guard; every such step has no overlap by the env's exact audit."""
    env = gym.make_vec(ID, num_envs=16, vectorization_mode="vector_entry_point", task="random", limits=True,
                       governor="braking", control="torque", tau_max=200.0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    shape = (16,) + env.single_action_space.shape
    seen = 0
    for k in range(300):
        if k % 100 == 0:
            push = np.where(rng.random(shape) < 0.5, -1.0, 1.0).astype(np.float32)
        _, _, _, _, info = env.step(push)
        arms = np.stack([info["arms"][a]["certificate"] for a in env.unwrapped._task.agents], axis=1)
        prem = np.stack([info["arms"][a]["certificate_premises"] for a in env.unwrapped._task.agents], axis=1)
        for b in np.flatnonzero(info["unguarded"]):
            seen += 1
            assert not np.any(prem[b] & cert.PERIOD)
            assert info["exact_clearance"][b] > 0
            assert np.all(arms[b] == cert.CERTIFIED), cert.premise_names(int(np.bitwise_or.reduce(prem[b])))
    assert seen > 0, "no unguarded period: the test would not see the premise"
