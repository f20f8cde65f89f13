"""Every constant of the braking certificate against Pinocchio, at sampled and at worst-case
configurations: each bound must hold (a bound too small fails) and the tight ones must be
attained (a bound too large fails too). Issue 23: ``test_braking.py`` still passed with kappa
x 1.5, alpha x 0.25 or sigma x 0.1; these tests do not (the mutants are run in the last test)."""

import math

import numpy as np
import pinocchio as pin
import pytest

from apf_envs.braking import TORQUE_HEADROOM, BrakingGovernor
from apf_envs.scene import arms8x6_scene, paper_scene
from tests.test_dynamics import pinocchio_model

SCENES = {"paper": lambda: paper_scene(limits=True), "arms8x6": lambda: arms8x6_scene(limits=True)}


def _arm_terms(arm, q):
    """Pinocchio's M(q), g(q) and the link frames' joint origins of one arm at q (n,)."""
    model = pinocchio_model(arm)
    data = model.createData()
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    g = pin.computeGeneralizedGravity(model, data, q)
    pin.forwardKinematics(model, data, q)
    origins = np.array([data.oMi[j + 1].translation[:2] for j in range(arm.dof)])
    return M, g, origins


def _point_speed_gain(arm, q, M, origins, link, point):
    """max over dq of |v_point| / sqrt(dq^T M dq) for a point of ``link``: sqrt(lambda_max(J M^-1 J^T))."""
    J = np.zeros((2, arm.dof))
    for k in range(link + 1):
        r = point - origins[k]
        J[:, k] = (-r[1], r[0])  # z x r
    return math.sqrt(max(np.linalg.eigvalsh(J @ np.linalg.solve(M, J.T))))


def _corners(arm, q, origins, link):
    phi = float(np.sum(q[:link + 1]))
    u, n = np.array([math.cos(phi), math.sin(phi)]), np.array([-math.sin(phi), math.cos(phi)])
    o, length, w = origins[link], arm.lengths[link], arm.widths[link]
    return [o + a * length * u + b * 0.5 * w * n for a in (0.0, 1.0) for b in (-1.0, 1.0)]


def _samples(arm, rng, k=60):
    lo, hi = np.array(arm.joint_limits).T
    qs = rng.uniform(lo, hi, (k, arm.dof))
    straight = np.zeros(arm.dof)
    return np.vstack([qs, straight[None], np.r_[math.pi / 2, np.zeros(arm.dof - 1)][None]])


@pytest.mark.parametrize("name", sorted(SCENES))
def test_gamma_and_gravity_bounds_hold_and_are_attained(name):
    scene = SCENES[name]()
    gov = BrakingGovernor(scene, 0.01)
    rng = np.random.default_rng(0)
    start = 0
    for arm in scene.arms[:2]:
        n = arm.dof
        gamma, gmax = gov.gamma[start:start + n], gov.gravity_bound[start:start + n]
        worst_m, worst_g = np.zeros(n), np.zeros(n)
        for q in _samples(arm, rng):
            M, g, _ = _arm_terms(arm, q)
            worst_m = np.maximum(worst_m, np.sqrt(np.diag(M)))
            worst_g = np.maximum(worst_g, np.abs(g))
        assert np.all(worst_m <= gamma * (1 + 1e-12)), "gamma_j^2 must bound M_jj(q)"
        assert np.all(worst_g <= gmax * (1 + 1e-12)), "gmax_j must bound |g_j(q)|"
        # attained: M_jj is largest with the links beyond j straight, |g_j| with them horizontal
        M, g, _ = _arm_terms(arm, np.zeros(n))
        np.testing.assert_allclose(np.sqrt(np.diag(M)), gamma, rtol=1e-12)
        np.testing.assert_allclose(np.abs(g), gmax, rtol=1e-12)
        start += n


@pytest.mark.parametrize("name", sorted(SCENES))
def test_the_brake_demands_at_most_the_usable_torque_and_reaches_it(name):
    """The brake's motor torque before any clipping, g(q) - k M(q) dq with k = min(kappa /
    sqrt(2 KE), k_max), over sampled states and the worst one (q stretched horizontal, dq = e_j,
    which makes |(M dq)_j| = sqrt(M_jj) sqrt(2 KE)): within (1 - headroom) of every limit,
    and equal to it at the joint that sets kappa."""
    scene = SCENES[name]()
    gov = BrakingGovernor(scene, 0.01)
    rng = np.random.default_rng(1)
    lim = scene.torque_limit_vector()
    usable = (1 - TORQUE_HEADROOM) * lim
    peak = np.zeros(scene.nq)
    start = 0
    for arm in scene.arms[:2]:
        n = arm.dof
        sl = slice(start, start + n)
        for q in _samples(arm, rng, 40):
            M, g, _ = _arm_terms(arm, q)
            for dq in list(rng.standard_normal((20, n))) + list(np.eye(n)):
                for scale in (1e-3, 1.0, 30.0):
                    v = scale * dq
                    s = math.sqrt(float(v @ M @ v))
                    for sign in (1.0, -1.0):
                        k = min(gov.kappa / s, gov.k_max)
                        tau = g - k * M @ (sign * v)
                        peak[sl] = np.maximum(peak[sl], np.abs(tau))
        start += n
    checked = slice(0, start)
    assert np.all(peak[checked] <= usable[checked] * (1 + 1e-9)), (peak[checked], usable[checked])
    binding = int(np.argmin((usable - gov.gravity_bound) / gov.gamma)[()])
    if binding < start:
        assert peak[binding] >= usable[binding] * (1 - 1e-9), "kappa leaves torque unused at its binding joint"


@pytest.mark.parametrize("name", sorted(SCENES))
def test_point_speed_and_joint_rate_bounds_hold(name):
    """Every corner of every link moves at most alpha_A sqrt(2 KE), and at most its own link's
    alpha_l sqrt(2 KE) (the split set's), every joint turns at most sigma_j sqrt(2 KE): max over dq
    of |v| / sqrt(dq^T M dq) from Pinocchio's M, at sampled q. Every link's alpha_l is reached to
    more than half at some sampled state, so half of it would be exceeded."""
    scene = SCENES[name]()
    gov = BrakingGovernor(scene, 0.01)
    rng = np.random.default_rng(2)
    start, ratio, link_ratio = 0, [], {}
    for i, arm in enumerate(scene.arms[:2]):
        n = arm.dof
        sigma = gov.sigma[start:start + n]
        for q in _samples(arm, rng, 30):
            M, _, origins = _arm_terms(arm, q)
            rate = np.sqrt(np.diag(np.linalg.inv(M)))
            assert np.all(rate <= sigma * (1 + 1e-12)), "sigma_j must bound |dq_j| / sqrt(2 KE)"
            for link in range(n):
                for p in _corners(arm, q, origins, link):
                    gain = _point_speed_gain(arm, q, M, origins, link, p)
                    assert gain <= gov.alpha[i] * (1 + 1e-12), "alpha must bound a point's speed / sqrt(2 KE)"
                    ratio.append(gain / gov.alpha[i])
                    own = gov.link_alpha[start + link]
                    assert gain <= own * (1 + 1e-12), "alpha_l must bound its link's points' speed / sqrt(2 KE)"
                    link_ratio[start + link] = max(link_ratio.get(start + link, 0.0), gain / own)
        start += n
    assert max(ratio) > 0.3  # how tight the bound is: a quarter of it would be exceeded
    assert min(link_ratio.values()) > 0.5, link_ratio


def test_the_mutated_constants_fail_these_checks():
    """The mutants issue 23 found alive: each, applied to a fresh governor, breaks one of the
    checks above (so those checks can fail)."""
    scene = paper_scene(limits=True)
    arm = scene.arms[0]
    n = arm.dof
    M, g, origins = _arm_terms(arm, np.zeros(n))
    usable = (1 - TORQUE_HEADROOM) * np.asarray(arm.torque_limits)
    gov = BrakingGovernor(scene, 0.01)
    # kappa x 1.5: the worst-case brake torque exceeds the usable torque at some joint
    worst = np.abs(g) + 1.5 * gov.kappa * np.sqrt(np.diag(M))
    assert np.any(worst > usable[:n] * (1 + 1e-9))
    # alpha x 0.25 and sigma x 0.1: some configuration's gain exceeds them
    rng = np.random.default_rng(3)
    alpha_ok = sigma_ok = True
    for q in _samples(arm, rng, 10):
        M, _, origins = _arm_terms(arm, q)
        sigma_ok &= bool(np.all(np.sqrt(np.diag(np.linalg.inv(M))) <= 0.1 * gov.sigma[:n]))
        alpha_ok &= all(_point_speed_gain(arm, q, M, origins, link, p) <= 0.25 * gov.alpha[0]
                        for link in range(n) for p in _corners(arm, q, origins, link))
    assert not alpha_ok and not sigma_ok


def test_margins_are_the_safe_sets_slacks():
    """``margins`` against the formula of the module docstring, arm by arm, on arms8x6 (alpha 3.65,
    so alpha_A + alpha_max differs from alpha_A * alpha_max) with random clearances, states and
    kinetic energies in both regimes of S."""
    scene = arms8x6_scene(limits=True)
    gov = BrakingGovernor(scene, 0.01)
    rng = np.random.default_rng(4)
    N, n_arms = 6, len(scene.arms)
    lo, hi = scene.joint_limit_vectors()
    q = rng.uniform(lo, hi, (N, scene.nq))
    guarded = rng.uniform(0.0, 2.0, (N, n_arms))
    ke = np.array([0.0, 0.5 * gov.ke_switch, gov.ke_switch, 2.0 * gov.ke_switch, 0.3, 3.0])
    pair, joint = gov.margins(guarded, q, ke)
    for b in range(N):
        s = float(gov.stopping(ke[b]))
        for i, sl in enumerate(scene.arm_slices):
            expect = guarded[b, i] - gov.margin - (gov.alpha[i] + gov.alpha.max()) * s
            assert pair[b, i] == pytest.approx(expect, rel=1e-12, abs=1e-12)
            room = np.minimum(q[b, sl] - lo[sl], hi[sl] - q[b, sl])
            assert joint[b, i] == pytest.approx(float(np.min(room - gov.joint_margin - gov.sigma[sl] * s)),
                                                rel=1e-12, abs=1e-12)


def test_stopping_is_the_brakes_travel_integral():
    """S(KE) = int sqrt(2 KE(t)) dt along dKE/dt = -2 k KE, k = min(kappa / sqrt(2 KE), k_max),
    integrated numerically (scipy, tight tolerances), in both regimes."""
    from scipy.integrate import solve_ivp

    gov = BrakingGovernor(paper_scene(limits=True), 0.01)
    kappa, kmax = gov.kappa, gov.k_max

    def f(t, y):
        ke = max(y[0], 0.0)
        s = math.sqrt(2 * ke)
        k = kmax if s == 0 else min(kappa / s, kmax)
        return [-2 * k * ke, s]

    for ke0 in (0.1 * gov.ke_switch, gov.ke_switch, 4 * gov.ke_switch, 0.7, 5.0):
        sol = solve_ivp(f, (0.0, 60.0 / kmax + 2 * math.sqrt(2 * ke0) / kappa), [ke0, 0.0], rtol=1e-11, atol=1e-13,
                        method="LSODA")
        assert sol.y[0, -1] < 1e-12 * max(ke0, 1.0)
        assert float(gov.stopping(ke0)) == pytest.approx(sol.y[1, -1], rel=1e-6)


@pytest.mark.parametrize("name, value", [("sim_dt", 0.0), ("sim_dt", -0.01), ("margin", -0.005), ("margin", 0.0),
                                         ("joint_margin", -0.01), ("torque_headroom", -0.1),
                                         ("torque_headroom", 1.0)])
def test_bad_constants_are_refused(name, value):
    kwargs = dict(sim_dt=0.01)
    kwargs[name] = value
    with pytest.raises(ValueError, match=name):
        BrakingGovernor(paper_scene(limits=True), **kwargs)


def test_an_arm_on_no_mount_without_joint_limits_has_no_joint_margin():
    import dataclasses

    base = paper_scene(limits=True)
    free = dataclasses.replace(base, arms=tuple(dataclasses.replace(a, joint_limits=None, mount=None)
                                                for a in base.arms))
    gov = BrakingGovernor(free, 0.01)
    assert np.all(gov.lower == -math.inf) and np.all(gov.upper == math.inf)
    _, joint = gov.margins(np.ones((1, 2)), free.flat(free.initial)[None], np.array([0.5]))
    assert np.all(joint == math.inf)


def test_alpha_is_the_uniform_rectangles_closed_form_and_batch_stacks_each_envs_constants():
    """For a uniform rectangle I = m (l^2 + w^2) / 12 and rho^2 = (l^2 + w^2) / 4, so
    alpha_l = sqrt(1/m + rho^2/I) = 2 / sqrt(m_l): alpha_A is 2 / sqrt(min_l m_l)."""
    import dataclasses

    for scene in (paper_scene(limits=True), arms8x6_scene(limits=True)):
        gov = BrakingGovernor(scene, 0.01)
        expect = [2.0 / math.sqrt(min(arm.masses)) for arm in scene.arms]
        np.testing.assert_allclose(gov.alpha, expect, rtol=1e-12)
    base = paper_scene(limits=True)
    heavy = dataclasses.replace(base, arms=tuple(dataclasses.replace(a, masses=tuple(1.1 * m for m in a.masses))
                                                 for a in base.arms))
    g1, g2 = BrakingGovernor(base, 0.01), BrakingGovernor(heavy, 0.01)
    both = BrakingGovernor.batch([g1, g2])
    for name in ("kappa", "ke_switch", "alpha", "pair_alpha", "sigma"):
        np.testing.assert_array_equal(getattr(both, name), np.stack([getattr(g1, name), getattr(g2, name)]))
    assert g1.kappa != g2.kappa


def test_headroom_bounds_and_the_refusal_names_the_travel():
    import dataclasses

    assert BrakingGovernor(paper_scene(limits=True), 0.01, torque_headroom=0.0).torque_headroom == 0.0
    limited = paper_scene(limits=True)
    wide = dataclasses.replace(limited, arms=tuple(dataclasses.replace(a, joint_limits=((0.1, math.pi - 0.1),) + tuple(
        a.joint_limits[1:])) for a in limited.arms))
    with pytest.raises(ValueError, match=r"arm 0: .*mount \(obstacle 1\) and its joint 0 travel \(0\.1, 3\.04159\) "
                                         r"rad lets it come within -"):
        BrakingGovernor(wide, 0.01)


def test_mount_guard_is_the_grid_minimum_less_the_lipschitz_slack():
    """``mount_guard`` is exactly min over its 4,097-point grid of the oracle's exact distance less
    reach h / 2 (h the grid step, reach the joint-to-far-corner distance)."""
    from apf_envs.certificate import mount_guard
    from tests.test_certificate import _dense_mount_distance

    scene = paper_scene()
    guard = mount_guard(scene)
    for i, arm in enumerate(scene.arms):
        d, h = _dense_mount_distance(scene, i, n=4097)
        reach = math.hypot(arm.lengths[0], 0.5 * arm.widths[0])
        assert guard[i] == pytest.approx(d.min() - reach * h / 2, abs=1e-12)


def test_sigma_is_its_closed_form_and_headroom_above_one_is_refused():
    """sigma_j = sqrt(1 / I_j + 1 / I_{j-1}), and sigma_0 = 1 / sqrt(I_0 + m_0 l_0^2 / 4) (link 0 turns
    about the fixed base; ``test_point_speed_and_joint_rate_bounds_hold`` holds it to Pinocchio's M);
    a headroom of 1 or more is refused by name, not by the spare-torque check it would fail later."""
    scene = paper_scene(limits=True)
    gov = BrakingGovernor(scene, 0.01)
    expect = []
    for arm in scene.arms:
        inv = 1.0 / np.asarray(arm.inertias)
        rates = np.sqrt(inv + np.concatenate([[0.0], inv[:-1]]))
        rates[0] = 1.0 / np.sqrt(arm.inertias[0] + arm.masses[0] * arm.lengths[0] ** 2 / 4)
        expect.extend(rates)
    np.testing.assert_allclose(gov.sigma, expect, rtol=1e-12)
    for h in (1.0, 1.5):
        with pytest.raises(ValueError, match="torque_headroom must be a fraction"):
            BrakingGovernor(scene, 0.01, torque_headroom=h)


def test_mount_guard_of_a_mounted_arm_after_an_unmounted_one():
    import dataclasses

    from apf_envs.certificate import mount_guard

    scene = paper_scene()
    mixed = dataclasses.replace(scene, arms=(dataclasses.replace(scene.arms[0], mount=None), scene.arms[1]))
    guard = mount_guard(mixed)
    assert guard[0] == math.inf and guard[1] == mount_guard(scene)[1] > 0


@pytest.mark.parametrize("spare", [-0.5, 0.0, 0.5])
def test_a_limit_that_leaves_no_torque_beyond_gravity_is_refused_and_a_small_spare_is_not(spare):
    """The brake needs ``(1 - h) tau_lim_j - max|g_j| > 0`` on every joint: a limit at the worst
    gravity torque, or 0.5 N m under it, is refused naming the arm, joint and both torques; 0.5 N m
    over it is accepted (and then sets kappa). The mutation run's survivors ``<= 0 -> == 0`` and
    ``<= 0 -> <= +-1`` die here."""
    import dataclasses

    base = paper_scene(limits=True)
    arm = base.arms[1]
    worst = arm.max_gravity_torque(base.gravity)
    limits = list(arm.torque_limits)
    limits[2] = float((worst[2] + spare) / (1.0 - TORQUE_HEADROOM))
    scene = dataclasses.replace(base, arms=(base.arms[0], dataclasses.replace(arm, torque_limits=tuple(limits))))
    if spare <= 0:
        with pytest.raises(ValueError, match=r"arm 1 joint 2: torque limit .* leaves no torque to brake with beyond "
                                             r"the worst gravity torque"):
            BrakingGovernor(scene, 0.01)
    else:
        gov = BrakingGovernor(scene, 0.01)
        assert 0 < gov.kappa <= spare / gov.gamma[4 + 2] * (1 + 1e-12)


def test_kappa_is_the_smallest_spare_per_gamma_over_random_limits():
    """kappa = min_j ((1 - h) tau_lim_j - max|g_j|) / gamma_j, recomputed here for 20 random sets
    of torque limits (each 1.2 to 4 times the worst gravity torque plus 1 N m): the argmin's
    comparison is exact (the mutation run's ``/`` -> ``//`` in it picked a larger kappa). The
    stopping distance of a kinetic energy rounded below 0 is 0 (the clamp's survivor)."""
    import dataclasses

    base = paper_scene(limits=True)
    rng = np.random.default_rng(5)
    for _ in range(20):
        arms, expect = [], math.inf
        for arm in base.arms:
            worst = arm.max_gravity_torque(base.gravity)
            lim = (worst + 1.0) * rng.uniform(1.2, 4.0, arm.dof)
            arms.append(dataclasses.replace(arm, torque_limits=tuple(float(x) for x in lim)))
        scene = dataclasses.replace(base, arms=tuple(arms))
        gov = BrakingGovernor(scene, 0.01)
        spare = np.concatenate([(1 - TORQUE_HEADROOM) * np.asarray(a.torque_limits) - a.max_gravity_torque(base.gravity)
                                for a in scene.arms])
        expect = float(np.min(spare / gov.gamma))
        assert gov.kappa == pytest.approx(expect, rel=1e-15)
    assert float(gov.stopping(-1e-15)) == 0.0 and float(gov.stopping(0.0)) == 0.0
