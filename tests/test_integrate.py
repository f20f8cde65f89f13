"""The integrators: safe-step rejection, errors on bad input, fast vs reference."""

import numpy as np
import pytest

from apf_envs.integrate import Simulator, UnsafeStepError
from apf_envs.paper import run_method
from apf_envs.scene import paper_scene


def test_unsafe_initial_configuration_is_refused_with_the_pair():
    scene = paper_scene(joint_limits=False)  # free joints: the presets' would refuse q[0] = 0.2 first
    q = scene.flat(scene.initial)
    q[4:8] = [np.pi / 2 + 0.0, 0, 0, 0]  # arm 1 straight up: fine
    sim = Simulator(scene)
    sim.reset(q)
    q[0] = 0.2  # arm 0 straight out, up across the middle (flat, it would lie on the pedestals)...
    q[1:4] = [0.0, 0.0, 0.0]  # ...into arm 1's base link
    with pytest.raises(ValueError,
                       match=r"initial configuration is unsafe: pair arm_0\.link_\d / arm_1\.link_0 has clearance"):
        sim.reset(q)


def test_bad_actions_and_states():
    scene = paper_scene()
    sim = Simulator(scene)
    with pytest.raises(RuntimeError, match="reset"):
        sim.step(np.zeros(8))
    sim.reset()
    with pytest.raises(ValueError, match=r"must have shape \(8,\)"):
        sim.step(np.zeros(7))
    with pytest.raises(ValueError, match="NaN or inf"):
        sim.step(np.full(8, np.nan))
    with pytest.raises(ValueError, match="dq must be finite"):
        sim.reset(dq=[np.inf] + [0.0] * 7)
    with pytest.raises(ValueError, match="whole multiple"):
        Simulator(scene, ctrl_dt=0.01, sim_dt=0.003)
    with pytest.raises(ValueError, match="shield must be"):
        Simulator(scene, shield="walls")
    with pytest.raises(ValueError, match="control must be one of"):
        Simulator(scene, control="velocity")
    assert np.all(np.isfinite(sim.q))


def ramming_torque(scene):
    """Arm 0 swings its arm hard toward arm 1 (and arm 1 toward arm 0)."""
    tau = np.zeros(scene.nq)
    tau[0], tau[4] = -100.0, 100.0
    return tau


def test_large_steps_are_rejected_and_retried_never_unsafe():
    scene = paper_scene()
    sim = Simulator(scene, shield="apf", control="torque", ctrl_dt=0.02, sim_dt=0.02)
    sim.reset()
    rejected, gaps = 0, []
    for _ in range(60):
        info = sim.step(ramming_torque(scene))
        rejected += info.rejected
        gaps.append(info.min_gap)
    assert rejected > 0, "the test must force rejections"
    assert min(gaps) > 0
    assert sim.current_terms.shield.gap.min() > 0


def test_step_that_cannot_be_made_safe_raises_and_keeps_state():
    scene = paper_scene()
    sim = Simulator(scene, shield="apf", control="torque", ctrl_dt=0.02, sim_dt=0.02, max_halvings=0)
    sim.reset()
    before = None
    with pytest.raises(UnsafeStepError, match="no step down to"):
        for _ in range(200):
            before = (sim.q, sim.dq, sim.t)
            sim.step(ramming_torque(scene))
    np.testing.assert_array_equal(sim.q, before[0])
    np.testing.assert_array_equal(sim.dq, before[1])
    assert sim.current_terms.shield.gap.min() > 0


def test_without_shield_links_pass_through_each_other():
    scene = paper_scene()
    run = run_method(scene, None, duration=5.0)
    assert run["exact"].min() < -0.05


@pytest.mark.parametrize("control", ["impedance", "torque"])
def test_energy_bound_bounds_the_lyapunov_function_over_the_period(control):
    """DESIGN.md 3: L at the end of a control period never exceeds ``energy_bound`` taken at its
    start with the same action (random actions, states near the other arm and the wall)."""
    scene = paper_scene()
    sim = Simulator(scene, shield="apf", control=control)
    sim.reset()
    rng = np.random.default_rng(7)
    goal = scene.flat(scene.goals)
    for _ in range(150):
        action = goal + rng.uniform(-3, 3, scene.nq) if control == "impedance" else rng.uniform(-10, 10, scene.nq)
        bound = sim.energy_bound(action)
        L0 = sim.lyapunov(action)
        sim.step(action)
        L1 = sim.lyapunov(action)
        assert L1 <= bound * (1 + 1e-12) + 1e-12  # the implicit scheme enforces it on every step
        if control == "torque":
            assert L0 <= bound


def test_the_implicit_scheme_gains_no_energy_beyond_the_work_supplied():
    """Issue 23: the certificate's cap on L is loose by design (its growth rate is a worst case over
    every configuration: about 1,960 J in 10 ms from rest for the paper scene at 200 N m, 158,000 J
    for arms8x6), so a first-order step that gains energy on a stiff barrier passed it. On arms8x6
    under bang-bang torques at 200 N m that ran the joints to 2e4 to 6e4 rad/s within a period or
    two, where no guarded step was found: fallbacks in most periods. Every step now also gains at
    most ``balance_tol`` (relative) over the work supplied, so no period gains more than its steps
    allow, and no period falls back (without the check: fallbacks from the second period)."""
    import gymnasium as gym

    from apf_envs import kernel

    N = 16  # the threaded loop (kernel.PARALLEL_MIN_BATCH)
    env = gym.make_vec("apf_envs/PlanarArms-v0", num_envs=N, vectorization_mode="vector_entry_point",
                       scene="arms8x6", task="crossing", control="torque", tau_max=200.0)
    sim = env.unwrapped._task.sim
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    shape = (N,) + env.single_action_space.shape
    tol = kernel.Config._field_defaults["balance_tol"]
    fallbacks = 0
    for _ in range(40):
        a = np.where(rng.random(shape) < 0.5, -1.0, 1.0).astype(np.float32)
        tau = 200.0 * a.astype(float)
        L0, S0 = sim.lyapunov(tau), sim.supplied.copy()
        _, _, _, _, info = env.step(a)
        fallbacks += int(np.sum(info["fallback"]))
        L1, S1 = sim.lyapunov(tau), sim.supplied
        steps = sim._stats[:, kernel.ST_ACCEPTED]
        gain = (L1 - L0) - (S1 - S0)
        allowed = tol * np.maximum(np.maximum(L0, L1), 1.0) * steps + 1e-9 * np.maximum(L1, 1.0)
        assert np.all(gain[~info["fallback"]] <= allowed[~info["fallback"]])
    assert fallbacks == 0
    assert np.abs(sim.dq).max() < 1e4


def test_the_default_halvings_reach_a_period_that_sixteen_could_not():
    """``DEFAULT_MAX_HALVINGS`` (30) against the 16 it replaced: a state the certificate audit met
    under bang-bang torques at 200 N m (a joint at 2,394 rad/s, paper scene) whose period had no
    guarded step down to sim_dt / 2^16; at the default it is made safe."""
    from apf_envs.integrate import DEFAULT_MAX_HALVINGS, VecSimulator

    y = np.array([1.7917007904355253, -0.15010400116409206, 1.300379889686029, 1.8107789329691246,
                  1.3704041605039574, -2.920323136176257, 1.3513189644040742, -0.011843761511290962,
                  85.21728378645237, -287.5113554815091, 184.07107649742863, -118.29096356099076, -18.59284260396447,
                  -121.39376167003724, 348.3566929849934, -2393.5295190680854])
    tau = 200.0 * np.array([[-1.0, -1.0, 1.0, -1.0, 1.0, -1.0, -1.0, -1.0]])
    failed = {}
    for halvings in (16, DEFAULT_MAX_HALVINGS):
        sim = VecSimulator(paper_scene(), shield="apf", control="torque", max_halvings=halvings)
        sim.reset(y[None, :8], y[None, 8:])
        failed[halvings] = bool(sim.step(tau, fallback=False).failed[0])
    assert failed == {16: True, DEFAULT_MAX_HALVINGS: False}


def test_restore_gives_back_the_restored_states_report_and_rewinds_the_clock():
    """``VecSimulator.restore`` (the governor's two runs of a period, its brake): after a period,
    the restored envs' gaps and shield torques are those of the restored state (a step reads
    them: an env whose report says contact runs unguarded), the others' untouched; ``rewind``
    takes the period back."""
    from apf_envs.integrate import VecSimulator

    scene = paper_scene()
    sim = VecSimulator(scene, shield="apf", control="torque", num_envs=2)
    sim.reset(np.concatenate(scene.initial))
    start, gap0, tau0 = sim.state_array, sim.gap.copy(), sim.shield_torque.copy()
    sim.step(np.stack([ramming_torque(scene), -ramming_torque(scene)]))
    moved = sim.gap.copy()
    assert not np.allclose(moved, gap0)
    back = np.array([True, False])
    sim.restore(start, back)
    np.testing.assert_array_equal(sim.gap[0], gap0[0])
    np.testing.assert_array_equal(sim.shield_torque[0], tau0[0])
    np.testing.assert_array_equal(sim.gap[1], moved[1])
    assert list(sim.t) == [sim.ctrl_dt, sim.ctrl_dt]
    sim.restore(start, back, rewind=True)
    assert list(sim.t) == [0.0, sim.ctrl_dt]
