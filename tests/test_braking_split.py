"""The split-travel braking governor (``governor="braking_split"``; ``apf_envs.braking``, "Split
travel"): the one-gain brake, with each arm's pairs and joints charged only its own share
S_A = sqrt(KE_A / KE) S(KE) of the stopping travel. Checked against the tests' oracle geometry and
dynamics and the Radau reference: the shares stay constant along the brake, the compiled blend is
the oracle's lambda, the continuous trajectory stays in the split set from its boundary, and a
blend that leaves out the partner's travel leaves it."""

import math

import gymnasium as gym
import numpy as np
import pytest

import apf_envs  # noqa: F401  (registers the envs)
from apf_envs import kernel
from apf_envs.braking import BrakingGovernor
from apf_envs.scene import paper_scene
from benchmarks.sampled_data import _rhs
from tests.oracle import dynamics as odyn
from tests.test_braking_per_arm import arm_margins, per_arm_boundary_state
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


def mixed_boundary_state(core, gov, rng, speed):
    """A state on the split set's boundary with both arms moving: ``per_arm_boundary_state``'s
    configuration and approach plus a random velocity of every joint as large on average, scaled
    by bisection so that the smallest margin is 0, then times ``speed``."""
    scene = core.scene
    nq = scene.nq
    y = per_arm_boundary_state(core, gov, rng, 1.0)
    q, dq = y[:nq], y[nq:2 * nq]
    dq = dq + rng.standard_normal(nq) * np.linalg.norm(dq) / math.sqrt(nq)

    def low(f):
        return min(min(m) for m in arm_margins(gov, scene, np.concatenate([q, f * dq, [0.0]])))

    lo, hi = 0.0, 1.0
    while low(hi) > 0:
        hi *= 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if low(mid) > 0 else (lo, mid)
    return np.concatenate([q, speed * lo * dq, [0.0]])


def test_the_split_margins_by_hand_and_against_the_one_brake():
    """S_A = sqrt(KE_A / KE) S(KE); the pair margin is c_A - margin - alpha_A S_A - max_B N[A, B]
    alpha_B S_B (the paper scene: every N entry 1), the joint margin room_j - joint_margin - sigma_j
    S_A; an arm at rest is charged only its partner's travel (the one brake: twice that); and
    at every state the split margins are at least the one-brake governor's (each arm's share is at
    most the whole)."""
    scene = paper_scene(limits=True)
    split, one = BrakingGovernor(scene, 0.005, split=True), BrakingGovernor(scene, 0.005)
    np.testing.assert_array_equal(split.neighbours, np.ones((2, 2)))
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
        clear = rng.uniform(0.1, 0.5, (1, 2))
        pair, joint = split.margins(clear, q[None], ke)
        travel = split.alpha * s
        for a in range(2):
            assert math.isclose(pair[0, a], clear[0, a] - split.margin - travel[a] - travel.max(), rel_tol=1e-12)
            sl = scene.arm_slices[a]
            room = np.minimum(q[sl] - split.lower[sl], split.upper[sl] - q[sl])
            assert math.isclose(joint[0, a], np.min(room - split.joint_margin - split.sigma[sl] * s[a]),
                                rel_tol=1e-12)
        pair1, joint1 = one.margins(clear, q[None], ke.sum(axis=1))
        assert np.all(pair >= pair1 - 1e-15) and np.all(joint >= joint1 - 1e-15)
        if ke[0, 1] == 0 and ke[0, 0] > 0:  # arm 1 at rest: charged arm 0's travel alone, the one brake's twice
            assert math.isclose(pair[0, 1], clear[0, 1] - split.margin - split.alpha[0] * s_total, rel_tol=1e-12)
            assert math.isclose(clear[0, 1] - pair1[0, 1], 2 * split.alpha[0] * s_total + split.margin, rel_tol=1e-12)
        if ke[0, 0] == 0.3:  # unequal energies, both moving: each arm's pair travel below the one brake's
            assert np.all(clear - pair < 0.95 * (clear - pair1))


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
        y = (mixed_boundary_state if k % 2 else per_arm_boundary_state)(core, gov, rng, speed)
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


def test_a_blend_without_the_partners_travel_leaves_the_set():
    """The mutant: the compiled blend charges each arm only its own travel alpha_A S_A (the
    neighbours zeroed in its row), while the set is the split one; started on that set's boundary
    and pushed, Radau finds it outside."""
    env, core = _env(shield=None)
    row = core._governing.kernel_row().copy()[0]
    n_arms, nq = len(core.scene.arms), core.scene.nq
    nb = kernel.governor_arm_columns(n_arms, nq) + 1 + 4 * n_arms
    assert np.all(row[nb:nb + n_arms * n_arms] == 1.0)
    row[nb:nb + n_arms * n_arms] = 0.0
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
