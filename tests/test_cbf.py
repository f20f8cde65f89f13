"""The torque-level CBF-QP safety filter (apf_envs.cbf): barrier gradients and curvature against
finite differences, the CBF rows against the plant, the filter's pass-through far from
everything, a held-torque closed loop under the paper scene's torque limits, and bad input."""

import importlib.util
import math

import numpy as np
import pytest

pytest.importorskip("daqp")

from apf_envs.cbf import CBFQP, SOLVERS, rollout  # noqa: E402
from apf_envs.dynamics import forward_dynamics, forward_kinematics, gravity  # noqa: E402
from apf_envs.safety import pair_distance  # noqa: E402
from apf_envs.scene import paper_scene  # noqa: E402

SCENE = paper_scene(limits=True)


@pytest.fixture(scope="module")
def cbf():
    return CBFQP(SCENE)


def _random_states(n, seed):
    """n configurations inside the joint limits with every guarded pair at h > 0.05 (fewer than
    n if rejection runs long), each with a random velocity."""
    rng = np.random.default_rng(seed)
    lo, hi = SCENE.joint_limit_vectors()
    probe = CBFQP(SCENE)
    out = []
    while len(out) < n:
        q = rng.uniform(lo + 0.05, hi - 0.05)
        if probe.barrier_values(q)[:probe.n_pairs].min() > 0.05:
            out.append((q, rng.normal(scale=2.0, size=SCENE.nq)))
    return out


def _ddq(q, dq, u):
    return np.concatenate([forward_dynamics(a, qi, dqi, ui, SCENE.gravity) for a, qi, dqi, ui in
                           zip(SCENE.arms, SCENE.split(q), SCENE.split(dq), SCENE.split(u))])


def _gravity(q):
    return np.concatenate([gravity(a, qi, SCENE.gravity) for a, qi in zip(SCENE.arms, SCENE.split(q))])


def test_barriers_cover_the_pairs_and_the_joint_limits(cbf):
    assert cbf.n_pairs == len(SCENE.pairs()) == 44
    assert cbf.n_barriers == 44 + 16  # two per limited joint, 8 joints
    assert cbf.barrier_names[44:46] == ("joint 0 lower limit", "joint 0 upper limit")
    q = np.concatenate(SCENE.initial)
    h, dh = cbf.barriers(q)
    lo, hi = SCENE.joint_limit_vectors()
    np.testing.assert_allclose(h[44::2], q - lo)
    np.testing.assert_allclose(h[45::2], hi - q)
    np.testing.assert_array_equal(dh[44::2], np.eye(8))
    np.testing.assert_array_equal(dh[45::2], -np.eye(8))
    np.testing.assert_allclose(cbf.barrier_values(q), h)


@pytest.mark.parametrize("seed", [0, 1])
def test_barrier_gradients_match_central_differences(cbf, seed):
    """dh/dq (pairs through eq. (10) and the chain rule; joint limits) against central differences
    of h(q), relative to the gradient's scale."""
    for q, _ in _random_states(4, seed):
        h, dh = cbf.barriers(q)
        step = 1e-6
        fd = np.empty_like(dh)
        for j in range(SCENE.nq):
            e = np.zeros(SCENE.nq)
            e[j] = step
            fd[:, j] = (cbf.barrier_values(q + e) - cbf.barrier_values(q - e)) / (2 * step)
        scale = np.maximum(np.abs(dh).max(axis=1, keepdims=True), 1e-3)
        assert np.max(np.abs(fd - dh) / scale) < 1e-6


def test_curvature_matches_a_second_difference_of_h(cbf):
    """dq^T (d^2 h/dq^2) dq (central difference of dh/dq) against the second difference of h along dq,
    (h(q + t dq) - 2 h(q) + h(q - t dq)) / t^2, Richardson-extrapolated over t = 2e-4, 1e-4."""

    def second(t):
        return (cbf.barrier_values(q + t * dq) - 2 * cbf.barrier_values(q) + cbf.barrier_values(q - t * dq)) / t**2

    for q, dq in _random_states(4, 2):
        c = cbf.curvature(q, dq)
        ref = (4 * second(1e-4) - second(2e-4)) / 3
        scale = np.maximum(np.abs(ref), 1.0)
        assert np.max(np.abs(c - ref) / scale) < 1e-5
        assert np.all(c[cbf.n_pairs:] == 0.0)
    assert np.all(cbf.curvature(q, np.zeros(SCENE.nq)) == 0.0)


def test_rows_are_the_cbf_condition_of_the_plant(cbf):
    """N u - b (times the row norm) is hddot + (a1 + a2) hdot + a1 a2 (h - margin), with hddot measured
    along the plant's own motion: a second difference of h along q(t) = q + dq t + ddq t^2 / 2,
    ddq = forward_dynamics(q, dq, u), for a random torque u."""
    rng = np.random.default_rng(3)
    a1, a2 = cbf.alpha
    for q, dq in _random_states(3, 4):
        u = rng.uniform(-1, 1, SCENE.nq) * SCENE.torque_limit_vector()
        N, b, h = cbf.rows(q, dq)
        _, dh = cbf.barriers(q)
        ddq = _ddq(q, dq, u)
        t = 1e-4
        hp = cbf.barrier_values(q + dq * t + ddq * t * t / 2)
        hm = cbf.barrier_values(q - dq * t + ddq * t * t / 2)
        hddot = (hp - 2 * h + hm) / t**2
        psi2 = hddot + (a1 + a2) * (dh @ dq) + a1 * a2 * (h - cbf.margin)
        norm = np.linalg.norm(np.linalg.solve(_mass(q), dh.T).T, axis=1)
        np.testing.assert_allclose((N @ u - b) * norm, psi2, rtol=1e-4, atol=1e-3 * np.abs(psi2).max())


def _mass(q):
    from apf_envs.dynamics import mass_matrix

    M = np.zeros((SCENE.nq, SCENE.nq))
    for arm, qi, s in zip(SCENE.arms, SCENE.split(q), SCENE.arm_slices):
        M[s, s] = mass_matrix(arm, qi)
    return M


def test_far_from_everything_the_reference_passes_unchanged(cbf):
    """The paper's start, slow (every barrier >= 0.35 m or rad: the arms and the wall far apart, each
    arm's non-adjacent links as far apart as they come): gravity plus a small torque comes back as
    it went in, with no slack; and where the QP runs on rows the reference meets, every solver
    returns the reference (to its tolerance)."""
    q = np.concatenate(SCENE.initial)
    rng = np.random.default_rng(5)
    g = _gravity(q)
    spare = SCENE.torque_limit_vector() - np.abs(g)
    for _ in range(10):
        dq = 0.1 * rng.normal(size=SCENE.nq)
        u_ref = g + rng.uniform(-0.02, 0.02, SCENE.nq) * spare
        u, info = cbf.filter(q, dq, u_ref)
        assert info.status == "ok" and info.slack_max == 0.0 and info.n_rows > 0
        np.testing.assert_array_equal(u, u_ref)
        N, b, _ = cbf.rows(q, dq)
        assert np.all(N @ u_ref > b)  # every row holds with room: the QP's answer is u_ref too
        for solver in SOLVERS:
            if importlib.util.find_spec(solver) is None:  # osqp is not in the dev extra
                continue
            u_qp, s, flag = CBFQP(SCENE, solver=solver)._solve(N, b, u_ref)
            assert flag == "ok" and np.all(s < 1e-6)
            np.testing.assert_allclose(u_qp, u_ref, atol=1e-5)


# The closed loop: a stiff PD toward targets that cross the other arm and fold arm 0 down onto
# the wall (the paper's start), held over each 10 ms period and clipped to the torque limits.
KP = np.array([60.0, 30, 15, 5, 60, 30, 15, 5])
KD = np.array([10.0, 5, 2, 0.5, 10, 5, 2, 0.5])
Q_TARGET = np.array([0.6, -0.9, -0.6, 0.0, 2.5, 0.9, 0.6, 0.0])


def _reference(q, dq, t):
    return _gravity(q) - KP * (q - Q_TARGET) - KD * dq


def _exact_clearance(qs):
    """(S, P) exact rectangle distances of the guarded pairs (Scene.pairs) at the states qs (S, nq)."""
    kins = [forward_kinematics(arm, qi) for arm, qi in zip(SCENE.arms, SCENE.split(qs))]
    n_obs = len(SCENE.obstacles)
    obs_c = np.broadcast_to([o.center for o in SCENE.obstacles], (len(qs), n_obs, 2))
    obs_a = np.broadcast_to([o.angle for o in SCENE.obstacles], (len(qs), n_obs))
    centers = np.concatenate([k.centers for k in kins] + [obs_c], axis=1)
    angles = np.concatenate([k.angles for k in kins] + [obs_a], axis=1)
    return pair_distance(centers, angles, SCENE.body_sizes(), SCENE.pairs(), shapes=SCENE.body_shapes())


def test_without_the_filter_the_reference_collides():
    """The same reference, only clipped to the limits: guarded pairs overlap within a second."""
    run = rollout(SCENE, _reference, np.concatenate(SCENE.initial), duration=1.0, sim_dt=0.002)
    probe = CBFQP(SCENE)
    assert probe.barrier_values(run.q)[:, :probe.n_pairs].min() < 0
    assert _exact_clearance(run.q).min() < 0


def test_closed_loop_under_torque_limits_stays_safe():
    """3 s of held torque (10 ms periods, RK4 at 1 ms): every barrier > 0 and every guarded pair's
    exact distance > 0 at every substep, |u| within the limits, no infeasible QP and no fallback.
    The rows do conflict with the limits at some steps (slack; the counts are the observed ones,
    with room for round-off to move a step or two)."""
    cbf = CBFQP(SCENE)
    run = rollout(SCENE, _reference, np.concatenate(SCENE.initial), duration=3.0, sim_dt=0.001, cbf=cbf)
    h = cbf.barrier_values(run.q)
    assert h.min() > 0, f"min barrier {h.min():.4g} at {cbf.barrier_names[np.argmin(h.min(axis=0))]}"
    assert _exact_clearance(run.q).min() > 0
    assert np.all(np.abs(run.u) <= SCENE.torque_limit_vector())
    status = [i.status for i in run.info]
    assert status.count("infeasible") == 0 and status.count("fallback") == 0
    slack = status.count("slack")
    assert 1 <= slack <= 50, slack
    assert max(i.slack_max for i in run.info) > 0
    assert np.all(np.isfinite(run.q)) and np.all(np.isfinite(run.dq))


def test_hard_rows_report_infeasible_and_brake():
    """Without slack an infeasible QP returns the braking fallback within the limits, and says so."""
    cbf = CBFQP(SCENE, slack_weight=None)
    q = np.concatenate(SCENE.initial)
    lo, _ = SCENE.joint_limit_vectors()
    q[0] = lo[0] + 0.02  # arm 0's shoulder just above its lower limit, falling toward it fast
    dq = np.zeros(SCENE.nq)
    dq[0] = -20.0
    u, info = cbf.filter(q, dq, _gravity(q))
    assert info.status == "infeasible"
    np.testing.assert_allclose(u, np.clip(_gravity(q) - 2.0 * dq, -SCENE.torque_limit_vector(),
                                          SCENE.torque_limit_vector()))
    # with slack the same state is answered, with the slack it needed
    u, info = CBFQP(SCENE).filter(q, dq, _gravity(q))
    assert info.status == "slack" and info.slack_max > 0
    assert np.all(np.abs(u) <= SCENE.torque_limit_vector())


def test_a_failing_solver_gives_the_fallback(monkeypatch):
    cbf = CBFQP(SCENE)
    q = np.concatenate(SCENE.initial)
    dq = np.zeros(SCENE.nq)
    dq[0] = -20.0

    def broken(*args, **kwargs):
        raise RuntimeError("solver crashed")

    monkeypatch.setattr(cbf, "_solve", broken)
    u, info = cbf.filter(q, dq, _gravity(q))
    assert info.status == "fallback"
    np.testing.assert_allclose(u, cbf.fallback(q, dq))


@pytest.mark.parametrize("kwargs, message", [
    ({"alpha": (0.0, 5.0)}, r"alpha\[0\] must be a finite number > 0"),
    ({"alpha": (5.0, -1.0)}, r"alpha\[1\] must be a finite number > 0"),
    ({"alpha": 5.0}, "alpha must be a pair"),
    ({"slack_weight": 0.0}, "slack_weight must be a finite number > 0"),
    ({"slack_weight": math.inf}, "slack_weight must be a finite number > 0"),
    ({"solver": "cvxopt"}, "unknown solver 'cvxopt'; the accepted ones are daqp, proxsuite, osqp"),
    ({"active_range": -1.0}, "active_range must be a finite number > 0"),
    ({"margin": -0.1}, "margin must be a finite number >= 0"),
    ({"eps": 0.0}, "eps must be a finite number > 0"),
    ({"brake_gain": [1.0] * 3}, r"brake_gain must have shape \(8,\)"),
    ({"brake_gain": -1.0}, "brake_gain must be finite and > 0"),
])
def test_bad_construction_is_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CBFQP(SCENE, **kwargs)
    with pytest.raises(ValueError, match="needs a Scene"):
        CBFQP("paper")


@pytest.mark.parametrize("which, value, message", [
    ("q", np.zeros(7), r"q must have shape \(8,\)"),
    ("q", np.full(8, np.nan), "q must be finite"),
    ("dq", np.full(8, np.inf), "dq must be finite"),
    ("u_ref", np.zeros((2, 8)), r"u_ref must have shape \(8,\)"),
    ("u_ref", "abc", "u_ref must be an array of 8 numbers"),
])
def test_bad_filter_input_is_refused(cbf, which, value, message):
    args = {"q": np.concatenate(SCENE.initial), "dq": np.zeros(8), "u_ref": np.zeros(8)}
    args[which] = value
    with pytest.raises(ValueError, match=message):
        cbf.filter(**args)


def test_cbf_is_a_registered_filter_shield_of_the_envs():
    """shield="cbf" runs the CBF-QP on the policy's torque once per control period: under bang-bang
    torques above the motors' limits no body pair or joint limit is crossed in 60 steps of 4 envs,
    the status and change are reported, and the impedance mode and a simulator are refused."""
    import gymnasium as gym

    import apf_envs  # noqa: F401
    from apf_envs.cbf import STATUS_CODES, CBFShield
    from apf_envs.integrate import VecSimulator
    from apf_envs.shield import SHIELDS

    assert SHIELDS["cbf"] is CBFShield and CBFShield.family == "filter"
    env = gym.make_vec("apf_envs/PlanarArms-v0", num_envs=4, vectorization_mode="vector_entry_point", task="random",
                       control="torque", limits=True, shield="cbf", tau_max=200.0)
    env.reset(seed=2)
    rng = np.random.default_rng(2)
    changed = 0.0
    for _ in range(60):
        info = env.step(rng.choice([-1.0, 1.0], size=(4, 8)).astype(np.float32))[-1]
        assert np.all(info["exact_clearance"] > 0) and np.all(info["joint_limit_clearance"] > 0)
        assert np.all(info["filter_status"] < len(STATUS_CODES))
        assert np.all(np.isinf(info["certified_floor"]))  # a filter certifies nothing
        changed = max(changed, float(np.max(info["filter_change"])))
    assert changed > 10.0  # it did move the policy's torque
    with pytest.raises(ValueError, match="needs control='torque'"):
        gym.make("apf_envs/PlanarArms-v0", shield="cbf", limits=True)
    with pytest.raises(ValueError, match="torque filter"):
        VecSimulator(paper_scene(limits=True), shield="cbf", control="torque")
