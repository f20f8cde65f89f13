"""The split-travel braking governor (``governor="braking_split"``; ``apf_envs.braking``, "Split
travel"): the one-gain brake, with every guarded pair charged only its two bodies' own travel,
alpha_a S_A + alpha_b S_B, S_A = sqrt(KE_A / KE) S(KE) its arm's share. Checked against the tests'
oracle geometry and dynamics and the Radau reference: the shares stay constant along the brake, the
compiled blend is the oracle's lambda, the continuous trajectory stays in the split set from its
boundary, and a blend that charges half the travel leaves it."""

import math

import gymnasium as gym
import numpy as np
import pytest

import apf_envs  # noqa: F401  (registers the envs)
from apf_envs import kernel
from apf_envs.braking import BrakingGovernor
from apf_envs.scene import paper_scene
from benchmarks.certificate_audit import oracle_distances
from benchmarks.sampled_data import _rhs, boundary_state
from tests.oracle import dynamics as odyn
from tests.test_braking_per_arm import onto_boundary
from tests.test_sampled_data import _run as sampled_run

GOVERNED = dict(task="paper", control="torque", tau_max=30.0, limits=True, governor="braking_split")
PERIODS = 30
TOL = 1e-9


def _env(**over):
    env = gym.make("apf_envs/PlanarArms-v0", **{**GOVERNED, **over})
    env.reset(seed=0)
    return env, env.unwrapped._task


def _arm_ke(scene, y):
    q, dq = y[:scene.nq], y[scene.nq:2 * scene.nq]
    return np.array([float(odyn.kinetic_energy(arm, q[sl], dq[sl])) for arm, sl in zip(scene.arms, scene.arm_slices)])


def arm_margins(gov, scene, y):
    """(pair (n_arms,), joint (n_arms,)): the split margins of state y from the oracle's exact distance
    of every guarded pair and each arm's kinetic energy by the oracle's mass matrix."""
    q = y[:scene.nq]
    pair, joint = gov.margins(oracle_distances(scene, q, scene.pairs())[None], q[None], _arm_ke(scene, y)[None])
    return pair[0], joint[0]


def mixed_boundary_state(core, gov, rng, speed, mixed=True):
    """A state on the split set's boundary: ``boundary_state``'s configuration and fastest approach
    (with ``mixed``, plus a random velocity of every joint as large on average: both arms moving),
    scaled by bisection so that the smallest split margin is 0, then times ``speed``."""
    scene = core.scene
    nq = scene.nq
    y = boundary_state(core, gov, rng)
    q, dq = y[:nq], y[nq:2 * nq]
    if mixed:
        dq = dq + rng.standard_normal(nq) * np.linalg.norm(dq) / math.sqrt(nq)
    return onto_boundary(arm_margins, gov, scene, q, dq, speed)


def test_the_split_margins_by_hand_and_against_the_one_brake():
    """S_A = sqrt(KE_A / KE) S(KE); each arm's pair margin is the smallest d_p - margin - alpha_a S_A -
    alpha_b S_B over its guarded pairs (alpha_l each link's own; an obstacle travels nothing), written
    out pair by pair; the joint margin room_j - joint_margin - sigma_j S_A. At every state the split
    margins are at least the one brake's (each pair's travel is at most (alpha_A + alpha_max) S); an arm
    at rest pays nothing against an obstacle; a per-arm clearance is refused, naming the shape."""
    scene = paper_scene(limits=True)
    split, one = BrakingGovernor(scene, 0.005, split=True), BrakingGovernor(scene, 0.005)
    link_alpha = np.concatenate([np.sqrt(1 / np.asarray(a.masses) + 0.25 * (np.asarray(a.lengths) ** 2
                                                                            + np.asarray(a.widths) ** 2)
                                         / np.asarray(a.inertias)) for a in scene.arms])
    np.testing.assert_allclose(split.link_alpha, link_alpha, rtol=1e-12)
    owner = np.concatenate([scene.link_owner(), np.full(len(scene.obstacles), -1)])
    pairs = scene.pairs()
    rng = np.random.default_rng(0)
    for ke in ([0.3, 1.2], [2.0, 0.0], [0.0, 0.0], [1e-7, 3e-7]):
        ke = np.array([ke])
        s_total = float(split.stopping(ke.sum()))
        share = np.sqrt(ke[0] / ke.sum()) if ke.sum() > 0 else np.zeros(2)
        s = split.split_stopping(ke)[0]
        if ke.sum() > split.ke_switch:
            np.testing.assert_allclose(s, share * s_total, rtol=1e-12)
        else:  # below KE_s, S(KE) = sqrt(2 KE) / k_max: S_A = sqrt(2 KE_A) / k_max, 0 at rest
            np.testing.assert_allclose(s, np.sqrt(2 * ke[0]) / split.k_max, rtol=1e-12)
        q = rng.uniform(split.lower, split.upper)
        d = rng.uniform(0.1, 0.5, (1, len(pairs)))
        pair, joint = split.margins(d, q[None], ke)
        expect = np.full(2, np.inf)
        for (a, b), dist in zip(pairs, d[0]):
            travel = link_alpha[a] * s[owner[a]] + (link_alpha[b] * s[owner[b]] if owner[b] >= 0 else 0.0)
            for i in {owner[a], owner[b]} - {-1}:
                expect[i] = min(expect[i], dist - split.margin - travel)
        np.testing.assert_allclose(pair[0], expect, rtol=1e-12)
        for a in range(2):
            sl = scene.arm_slices[a]
            room = np.minimum(q[sl] - split.lower[sl], split.upper[sl] - q[sl])
            assert math.isclose(joint[0, a], np.min(room - split.joint_margin - split.sigma[sl] * s[a]),
                                rel_tol=1e-12)
        clear = np.array([[d[0, [k for k, (a, b) in enumerate(pairs) if i in (owner[a], owner[b])]].min()
                           for i in range(2)]])
        pair1, joint1 = one.margins(clear, q[None], ke.sum(axis=1))
        assert np.all(pair >= pair1 - 1e-15) and np.all(joint >= joint1 - 1e-15)
        if ke[0, 1] == 0 and ke[0, 0] > 0:  # arm 1 at rest: its pairs with obstacles cost it nothing
            far = np.full((1, len(pairs)), 1.0)
            wall = [k for k, (a, b) in enumerate(pairs) if owner[a] == 1 and owner[b] == -1][0]
            far[0, wall] = 0.2
            assert math.isclose(split.margins(far, q[None], ke)[0][0, 1], 0.2 - split.margin, rel_tol=1e-12)
    with pytest.raises(ValueError, match=r"every guarded pair's exact distance, \(N, 44\)"):
        split.margins(np.ones((1, 2)), np.zeros((1, scene.nq)), np.ones((1, 2)))


def test_the_shares_stay_constant_along_the_brake():
    """The premise of the split travel: under the one-gain brake every arm's KE falls at the same
    rate 2 k KE_A, so KE_A / KE is constant. The compiled brake (``kernel.BRAKE``) from states on
    the split set's boundary, integrated by Radau at 1e-10 for 0.3 s: each arm's share of the
    oracle's KE stays within 1e-6 of its start."""
    from scipy.integrate import solve_ivp

    env, core = _env(shield=None)
    sim, gov, scene = core.sim, core.governor, core.scene
    rng = np.random.default_rng(2)
    act = np.zeros(scene.nq)
    act[:2] = gov.brake_action
    f = _rhs(sim, sim._governor_model, kernel.BRAKE, act)
    for _ in range(4):
        y = mixed_boundary_state(core, gov, rng, 1.0)
        ke0 = _arm_ke(scene, y)
        assert ke0.min() > 1e-3 * ke0.max()  # both arms moving
        sol = solve_ivp(f, (0.0, 0.3), y, method="Radau", rtol=1e-10, atol=1e-10, dense_output=True)
        for t in (0.05, 0.1, 0.2):
            ke = _arm_ke(scene, sol.sol(t))
            assert ke.sum() < ke0.sum()
            np.testing.assert_allclose(ke / ke.sum(), ke0 / ke0.sum(), atol=1e-6)


def test_the_blend_is_the_oracles_lambda():
    """At states around the split set's boundary, the compiled acceleration is lambda ddq_policy +
    (1 - lambda) ddq_brake with one lambda = clip(min over the arms of pair / blend and joint /
    joint_blend, 0, 1) from the oracle's margins; the brake took part and was mixed in between."""
    env, core = _env(shield="apf")
    sim, gov, scene, nq = core.sim, core.governor, core.scene, core.scene.nq
    rng = np.random.default_rng(5)
    act = np.zeros(nq)
    act[:2] = gov.brake_action  # what kernel.BRAKE reads of the one brake: (kappa, k_max)
    lams = []
    for k in range(24):
        speed = 1.2 if k % 4 == 0 else 0.999 if k % 4 == 1 else float(rng.uniform(0.0, 1.0))
        y = mixed_boundary_state(core, gov, rng, speed, mixed=bool(k % 2))
        cmd = rng.uniform(-30.0, 30.0, nq)
        mixed = _rhs(sim, sim._model, kernel.TORQUE, cmd)(0.0, y)[nq:2 * nq]
        policy = _rhs(sim, sim._model, kernel.TORQUE, cmd, gov_row=())(0.0, y)[nq:2 * nq]
        brake = _rhs(sim, sim._governor_model, kernel.BRAKE, act)(0.0, y)[nq:2 * nq]
        pair, joint = arm_margins(gov, scene, y)
        lam = float(np.clip(min(pair.min() / gov.blend, joint.min() / gov.joint_blend), 0.0, 1.0))
        np.testing.assert_allclose(mixed, lam * policy + (1.0 - lam) * brake, rtol=1e-9, atol=1e-9)
        lams.append(lam)
    lams = np.array(lams)
    assert np.any(lams == 0.0) and np.any((lams > 0.0) & (lams < 1.0)) and np.any(lams == 1.0)


def _run(shield, policy, row=None, seed=3):
    """``tests/test_sampled_data._run`` under the split governor: starts on the split set's
    boundary with both arms moving (``mixed_boundary_state``), margins per arm."""
    return sampled_run(shield, policy, row=row, seed=seed, governor="braking_split", periods=PERIODS,
                       start=lambda core, gov, rng: mixed_boundary_state(core, gov, rng, float(rng.uniform())),
                       margin=lambda gov, scene, y: min(min(m) for m in arm_margins(gov, scene, y)))


@pytest.mark.parametrize("shield", [None, "apf"])
@pytest.mark.parametrize("policy", ["uniform", "push"])
def test_the_continuous_trajectory_stays_in_the_split_set(shield, policy):
    worst, overlaps, braked, blended = _run(shield, policy)
    assert blended >= 8, blended
    assert overlaps == 0
    assert worst.min() >= -TOL, (worst.min(), int(np.sum(worst < -TOL)))


def test_a_blend_with_half_the_travel_leaves_the_set():
    """The mutant: the compiled blend charges every link half its speed bound (the row's link alphas
    halved), while the set is the split one; started on that set's boundary and pushed, Radau finds it
    outside."""
    env, core = _env(shield=None)
    row = core._governing.kernel_row().copy()[0]
    n_arms, nq = len(core.scene.arms), core.scene.nq
    la = kernel.governor_arm_columns(n_arms, nq) + 1 + 4 * n_arms + n_arms * n_arms
    np.testing.assert_array_equal(row[la:la + nq], core._governing.link_alpha.ravel())
    row[la:la + nq] *= 0.5
    worst, _, _, _ = _run(None, "push", row=row)
    assert np.sum(worst < -1e-6) > 0


def test_an_env_under_the_split_governor_certifies_and_keeps_apart():
    """PD through the shield with the preset's limits on the crossing task, 120 periods: every
    period's end is in the split set, no exact clearance is negative, the certificate names only
    the torque premise when void, and the brake is blended in less often than under the one-brake
    governor on the same episode."""
    from apf_envs import certificate as cert
    from apf_envs.pd import PDAgent

    blended = {}
    for governor in ("braking_split", "braking"):
        env = gym.make("apf_envs/PlanarArms-v0", task="crossing", limits=True, governor=governor,
                       ctrl_dt=0.05, target_range=1.0, base_separation=2.5, max_cycles=120)
        agent = PDAgent(env.unwrapped.scene)
        obs, _ = env.reset(seed=10000)
        blended[governor] = 0
        for _ in range(120):
            obs, _, term, trunc, info = env.step(agent.action(obs, env.unwrapped))
            assert info["braking_margin"] >= 0 and info["joint_braking_margin"] >= 0
            assert info["exact_clearance"] > 0
            if info["certificate"] != cert.CODES.index("certified"):
                assert info["certificate_premises"] == cert.PREMISES["torque"], info["certificate_premises"]
            blended[governor] += info["governor_blend"] < 1.0
            if term or trunc:
                break
    assert 0 < blended["braking_split"] < blended["braking"], blended


def test_split_refuses_a_disturbance_and_the_per_arm_brake():
    scene = paper_scene(limits=True)
    with pytest.raises(ValueError, match="split=True"):
        BrakingGovernor(scene, 0.005, split=True, per_arm=True)
    with pytest.raises(ValueError, match="split=True"):
        BrakingGovernor(scene, 0.005, split=True, disturbance_bound=0.1)
    with pytest.raises(ValueError, match="split must be True or False"):
        BrakingGovernor(scene, 0.005, split=1)
    with pytest.raises(ValueError, match="governor='braking_split' does not take a disturbance"):
        gym.make("apf_envs/PlanarArms-v0", limits=True, governor="braking_split",
                 disturbance=dict(kind="step", magnitude=0.1))
