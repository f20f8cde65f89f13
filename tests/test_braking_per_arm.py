"""The per-arm braking governor (``governor="braking_per_arm"``; ``apf_envs.braking``, "Per arm"):
each arm brakes on its own kinetic energy, and is blended only by the constraints its own torque
enters. Checked against the tests' oracle geometry and dynamics and the Radau reference: the
compiled blend mixes each arm by the oracle's lambda_A, the continuous trajectory stays in the
per-arm safe set at every instant checked, and a blend keyed 2 cm outside the set leaves it."""

import math

import gymnasium as gym
import numpy as np
import pytest

import apf_envs  # noqa: F401  (registers the envs)
from apf_envs import kernel
from apf_envs.braking import BrakingGovernor
from apf_envs.scene import paper_scene
from benchmarks.sampled_data import _rhs, boundary_state, guarded_clearances
from tests.oracle import dynamics as odyn
from tests.test_sampled_data import _run as sampled_run

GOVERNED = dict(task="paper", control="torque", tau_max=30.0, limits=True, governor="braking_per_arm")
PERIODS = 30
INSTANTS = 12
TOL = 1e-9


def _env(**over):
    env = gym.make("apf_envs/PlanarArms-v0", **{**GOVERNED, **over})
    env.reset(seed=0)
    return env, env.unwrapped._task


def arm_margins(gov, scene, y):
    """(pair (n_arms,), joint (n_arms,)): the per-arm margins of state y from the oracle's exact
    clearances and each arm's kinetic energy by the oracle's mass matrix."""
    nq = scene.nq
    q, dq = y[:nq], y[nq:2 * nq]
    ke = np.array([float(odyn.kinetic_energy(arm, q[sl], dq[sl])) for arm, sl in zip(scene.arms, scene.arm_slices)])
    pair, joint = gov.margins(guarded_clearances(scene, q)[None], q[None], ke[None])
    return pair[0], joint[0]


def oracle_lambdas(gov, scene, y):
    """lambda_A = clip(min(pair_A / blend, joint_A / joint_blend, pair_B / blend for every B whose
    constraint A's speed enters), 0, 1), from ``arm_margins``."""
    pair, joint = arm_margins(gov, scene, y)
    out = []
    for a in range(len(scene.arms)):
        h = min(pair[a] / gov.blend, joint[a] / gov.joint_blend)
        h = min([h] + [pair[b] / gov.blend for b in range(len(scene.arms)) if gov.neighbours[b, a]])
        out.append(float(np.clip(h, 0.0, 1.0)))
    return np.array(out)


def per_arm_boundary_state(core, gov, rng, speed):
    """A state whose smallest per-arm margin is 0 (``boundary_state``'s configuration and fastest
    approach, its speed scaled by bisection onto the per-arm set's boundary), then times ``speed``."""
    scene = core.scene
    nq = scene.nq
    y = boundary_state(core, gov, rng)
    return onto_boundary(arm_margins, gov, scene, y[:nq], y[nq:2 * nq], speed)


def onto_boundary(margins, gov, scene, q, dq, speed):
    """(q, f dq) with f found by bisection so that the smallest of ``margins(gov, scene, y)`` (pair
    and joint, per arm) is 0, its velocity then times ``speed``, as a state y."""
    def low(f):
        return min(min(m) for m in margins(gov, scene, np.concatenate([q, f * dq, [0.0]])))

    lo, hi = 0.0, 1.0
    while low(hi) > 0:
        hi *= 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if low(mid) > 0 else (lo, mid)
    return np.concatenate([q, speed * lo * dq, [0.0]])


def test_the_per_arm_constants():
    """Each arm's kappa is the smallest over its own joints (at least the scene's), KE_s and
    kappa_net follow from it; the paper scene's neighbours are every pair of arms, self included
    (its arms have non-adjacent links); the margins are c_A - margin - alpha_A S_A - sum_B
    alpha_B S_B and room_j - joint_margin - sigma_j S_A, S each arm's own."""
    scene = paper_scene(limits=True)
    scene_wide, gov = BrakingGovernor(scene, 0.01), BrakingGovernor(scene, 0.01, per_arm=True)
    assert gov.per_arm and not scene_wide.per_arm
    np.testing.assert_array_equal(gov.neighbours, np.ones((2, 2)))
    assert np.all(gov.arm_kappa >= gov.kappa) and math.isclose(gov.arm_kappa.min(), gov.kappa, rel_tol=1e-15)
    np.testing.assert_allclose(gov.arm_ke_switch, 0.5 * (gov.arm_kappa / gov.k_max) ** 2, rtol=1e-15)
    np.testing.assert_array_equal(gov.arm_kappa_net, gov.arm_kappa)  # no disturbance
    q = np.array([1.2, 0.3, -0.4, 0.5, 1.9, -0.2, 0.3, -0.6])
    ke = np.array([0.7, 0.05])
    guarded = np.array([0.4, 0.3])
    pair, joint = gov.margins(guarded[None], q[None], ke[None])
    s = [float(gov.stopping(ke[None])[0, i]) for i in range(2)]
    for i in range(2):
        ks, kn = gov.arm_ke_switch[i], gov.arm_kappa_net[i]
        expect = (ke[i] - ks) / kn + math.sqrt(2 * ks) / gov.k_max if ke[i] >= ks else math.sqrt(2 * ke[i]) / gov.k_max
        assert math.isclose(s[i], expect, rel_tol=1e-12)
    a = gov.alpha
    for i in range(2):
        assert math.isclose(pair[0, i], guarded[i] - gov.margin - a[i] * s[i] - (a[0] * s[0] + a[1] * s[1]),
                            rel_tol=1e-12)
        sl = scene.arm_slices[i]
        room = np.minimum(q[sl] - gov.lower[sl], gov.upper[sl] - q[sl])
        assert math.isclose(joint[0, i], float(np.min(room - gov.joint_margin - gov.sigma[sl] * s[i])), rel_tol=1e-12)
    with pytest.raises(ValueError, match="per_arm must be True or False"):
        BrakingGovernor(scene, 0.01, per_arm=1)
    with pytest.raises(ValueError, match="the per-arm brake does not take a disturbance yet"):
        BrakingGovernor(scene, 0.01, per_arm=True, disturbance_bound=0.1)
    with pytest.raises(ValueError, match="governor='braking_per_arm' does not take a disturbance yet"):
        gym.make("apf_envs/PlanarArms-v0", limits=True, governor="braking_per_arm",
                 disturbance=dict(kind="step", magnitude=0.1))


def test_the_blend_mixes_each_arm_by_the_oracles_lambda():
    """At states around the per-arm set's boundary, the compiled acceleration of every arm is
    lambda_A ddq_policy + (1 - lambda_A) ddq_brake, with the oracle's lambda_A; and with arm 0
    swinging its first joint toward its limit while arm 1 rests far from every body, arm 0 is
    blended or braked and arm 1 keeps its own law exactly (under the scene-wide governor both
    would be: one lambda)."""
    env, core = _env(shield="apf")
    sim, gov, scene, nq = core.sim, core.governor, core.scene, core.scene.nq
    rng = np.random.default_rng(5)
    lams = []
    for k in range(32):
        speed = 1.2 if k % 4 == 0 else 0.999 if k % 4 == 1 else float(rng.uniform(0.0, 1.0))
        y = per_arm_boundary_state(core, gov, rng, speed)
        cmd = rng.uniform(-30.0, 30.0, nq)
        mixed = _rhs(sim, sim._model, kernel.TORQUE, cmd)(0.0, y)[nq:2 * nq]
        policy = _rhs(sim, sim._model, kernel.TORQUE, cmd, gov_row=())(0.0, y)[nq:2 * nq]
        brake = _rhs(sim, sim._governor_model, kernel.BRAKE, np.zeros(nq))(0.0, y)[nq:2 * nq]
        lam = oracle_lambdas(gov, scene, y)
        for i, sl in enumerate(scene.arm_slices):
            np.testing.assert_allclose(mixed[sl], lam[i] * policy[sl] + (1.0 - lam[i]) * brake[sl], rtol=1e-9,
                                       atol=1e-9)
        lams.append(lam)
    # arm 0 swinging its first joint toward its limit, arm 1 at rest, both far from every body
    for target in (-0.005, 0.005, 0.01):
        while True:
            q = rng.uniform(np.maximum(gov.lower, -math.pi) + 0.2, np.minimum(gov.upper, math.pi) - 0.2)
            q[0] = gov.lower[0] + 0.05
            if guarded_clearances(scene, q).min() > 0.3:
                break
        lo, hi = 0.0, 50.0
        for _ in range(60):  # the speed at which arm 0's joint margin is ``target``
            mid = 0.5 * (lo + hi)
            dq = np.zeros(nq)
            dq[0] = -mid
            lo, hi = (mid, hi) if arm_margins(gov, scene, np.concatenate([q, dq, [0.0]]))[1][0] > target else (lo, mid)
        y = np.concatenate([q, dq, [0.0]])
        lam = oracle_lambdas(gov, scene, y)
        cmd = rng.uniform(-30.0, 30.0, nq)
        mixed = _rhs(sim, sim._model, kernel.TORQUE, cmd)(0.0, y)[nq:2 * nq]
        policy = _rhs(sim, sim._model, kernel.TORQUE, cmd, gov_row=())(0.0, y)[nq:2 * nq]
        brake = _rhs(sim, sim._governor_model, kernel.BRAKE, np.zeros(nq))(0.0, y)[nq:2 * nq]
        for i, sl in enumerate(scene.arm_slices):
            np.testing.assert_allclose(mixed[sl], lam[i] * policy[sl] + (1.0 - lam[i]) * brake[sl], rtol=1e-9,
                                       atol=1e-9)
        assert lam[0] < 1.0 and lam[1] == 1.0, lam  # the arm at rest keeps its law
        np.testing.assert_array_equal(mixed[scene.arm_slices[1]], policy[scene.arm_slices[1]])
        lams.append(lam)
    lams = np.array(lams)
    assert np.any(lams == 0.0) and np.any((lams > 0.0) & (lams < 1.0))
    assert np.any(lams[:, 0] != lams[:, 1]), "the arms were always blended alike"


def test_the_per_arm_brake_stops_each_arm_on_its_own_energy():
    """Under the brake alone (``kernel.BRAKE`` in a per-arm world), each arm's torque is
    g - k_A M_A dq_A with k_A = min(kappa_A / sqrt(2 KE_A), k_max): its KE falls at exactly
    2 k_A KE_A (the oracle's M and the compiled acceleration), and an arm at rest stays at rest
    while the other brakes."""
    env, core = _env(shield=None)
    sim, gov, scene, nq = core.sim, core.governor, core.scene, core.scene.nq
    rng = np.random.default_rng(1)
    f = _rhs(sim, sim._governor_model, kernel.BRAKE, np.zeros(nq))
    for _ in range(6):
        y = per_arm_boundary_state(core, gov, rng, 1.0)
        q, dq = y[:nq], y[nq:2 * nq]
        ke = [float(odyn.kinetic_energy(arm, q[sl], dq[sl])) for arm, sl in zip(scene.arms, scene.arm_slices)]
        moving = int(np.argmax(ke))
        sl, rest = scene.arm_slices[moving], scene.arm_slices[1 - moving]
        dq[rest] = 0.0  # the other arm at rest
        ddq = f(0.0, y)[nq:2 * nq]
        np.testing.assert_allclose(ddq[rest], 0.0, atol=1e-9)
        arm = scene.arms[moving]
        k = min(gov.arm_kappa[moving] / math.sqrt(2 * ke[moving]), gov.k_max)
        # dKE/dt = dq^T (tau - g) = -k dq^T M dq = -2 k KE (skew symmetry of dM/dt - 2C), by a forward difference
        h = 1e-6
        v = dq[sl] + h * ddq[sl]
        ke_next = 0.5 * v @ odyn.mass_matrix(arm, q[sl] + h * dq[sl]) @ v
        assert math.isclose((ke_next - ke[moving]) / h, -2 * k * ke[moving], rel_tol=1e-4)


def _run(shield, policy, row=None, seed=3):
    """``tests/test_sampled_data._run`` under the per-arm governor: starts on the per-arm set's
    boundary, margins per arm."""
    return sampled_run(shield, policy, row=row, seed=seed, governor="braking_per_arm", periods=PERIODS,
                       start=lambda core, gov, rng: per_arm_boundary_state(core, gov, rng, float(rng.uniform())),
                       margin=lambda gov, scene, y: min(min(m) for m in arm_margins(gov, scene, y)))


@pytest.mark.parametrize("shield", [None, "apf"])
@pytest.mark.parametrize("policy", ["uniform", "push"])
def test_the_continuous_trajectory_stays_in_the_per_arm_safe_set(shield, policy):
    worst, overlaps, braked, blended = _run(shield, policy)
    assert blended >= 8, blended
    assert overlaps == 0
    assert worst.min() >= -TOL, (worst.min(), int(np.sum(worst < -TOL)))


def test_a_blend_keyed_2_cm_outside_the_per_arm_set_leaves_it():
    env, core = _env(shield=None)
    row = core._governing.kernel_row().copy()
    row[..., kernel.G_MARGIN] -= 0.02
    worst, _, _, _ = _run(None, "push", row=row[0])
    assert np.sum(worst < -1e-6) > 0


def test_an_env_under_the_per_arm_governor_certifies_and_keeps_apart():
    """PD through the shield with the preset's limits on the crossing task, 120 periods: every
    period's end is in the per-arm set (a period that would end outside is braked), no exact
    clearance is negative, and the certificate names only the torque premise when void."""
    from apf_envs import certificate as cert
    from apf_envs.pd import PDAgent

    env = gym.make("apf_envs/PlanarArms-v0", task="crossing", limits=True, governor="braking_per_arm",
                   ctrl_dt=0.05, target_range=1.0, base_separation=2.5, max_cycles=120)
    agent = PDAgent(env.unwrapped.scene)
    obs, _ = env.reset(seed=10001)
    blended = 0
    for _ in range(120):
        obs, _, term, trunc, info = env.step(agent.action(obs, env.unwrapped))
        assert info["braking_margin"] >= 0 and info["joint_braking_margin"] >= 0
        assert info["exact_clearance"] > 0
        if info["certificate"] != cert.CODES.index("certified"):
            assert info["certificate_premises"] == cert.PREMISES["torque"], info["certificate_premises"]
        blended += info["governor_blend"] < 1.0
        if term or trunc:
            break
    assert blended > 0
