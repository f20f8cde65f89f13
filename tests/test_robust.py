"""The plant the controller does not know exactly (``apf_envs.robust``): disturbances, model
mismatch, estimation and observation noise, actuation delay, the robust margin; each checked
against what it says it does (Pinocchio for the mismatched dynamics), and every option off
checked bit for bit against the env without it."""

import math

import numpy as np
import pinocchio as pin
import pytest

from apf_envs import kernel
from apf_envs.dynamics import gravity
from apf_envs.integrate import VecSimulator, gravity_residual_bound
from apf_envs.scene import Arm, Scene

G0 = 9.81


def _pin_plant(arm, masses, com, inertias):
    """Pinocchio's planar chain with the plant's masses, centres of mass (fractions) and inertias."""
    from benchmarks.dr_droop import pin_plant

    return pin_plant(arm, masses, com, inertias, G0)


def _one_arm(n=3):
    arm = Arm(base=(0.0, 0.0), lengths=(1.0, 0.8, 0.6)[:n], widths=(0.1,) * n, masses=(3.0, 2.0, 1.0)[:n])
    return Scene(arms=(arm,), obstacles=())


def _eval(sim, q, dq, tau):
    """The kernel's ddq and supplied power at (q, dq) under policy torque tau (torque mode)."""
    nq = sim.scene.nq
    cfg = sim._cfg._replace(hdamp=0.0)
    ev = kernel.EvalOut(np.zeros((1, nq)), np.zeros((1, nq)), np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 6)))
    buf = np.zeros((1, kernel.scratch_size(nq, cfg.max_dof, sim.n_terms)))
    y = np.concatenate([q, dq, [0.0]])[None]
    kernel.eval_batch(sim._model, sim._world, cfg, y, np.asarray(tau, float)[None], buf, ev)
    return ev.DDQ[0].copy(), ev.OUT[0, 1]


def test_a_mismatched_disturbed_plant_moves_as_pinocchio_says():
    """Plant masses, centres of mass, inertias and friction differ from the controller's model,
    and an external torque acts: the kernel's ddq is Pinocchio's ABA of the plant under the torque
    the controller sends (its nominal gravity compensation plus the policy's) plus the external
    torque minus the friction; the supplied power is dq . (tau + residual)."""
    rng = np.random.default_rng(0)
    scene = _one_arm()
    arm = scene.arms[0]
    sim = VecSimulator(scene, shield=None, control="torque", num_envs=1)
    masses = np.asarray(arm.masses) * rng.uniform(0.7, 1.3, 3)
    com = rng.uniform(0.3, 0.7, 3)
    inertias = np.asarray(arm.inertias) * rng.uniform(0.7, 1.3, 3)
    friction = np.stack([rng.uniform(0, 2, 3), rng.uniform(0, 1, 3)])
    sim.set_plant(0, masses, inertias, com, friction)
    ext = rng.uniform(-5, 5, 3)
    sim.disturb(ext[None])
    model = _pin_plant(arm, masses, com, inertias)
    data = model.createData()
    for _ in range(20):
        q, dq, tau = rng.uniform(-np.pi, np.pi, 3), rng.uniform(-3, 3, 3), rng.uniform(-20, 20, 3)
        fr = friction[0] * dq + friction[1] * np.tanh(dq / kernel.COULOMB_SPEED)
        applied = gravity(arm, q, G0) + tau + ext - fr  # nominal gravity compensation, the controller's
        ddq, power = _eval(sim, q, dq, tau)
        np.testing.assert_allclose(ddq, pin.aba(model, data, q, dq, applied), atol=1e-9, rtol=1e-9)
        residual = applied - tau - pin.computeGeneralizedGravity(model, data, q)
        assert math.isclose(power, dq @ (tau + residual), rel_tol=1e-12, abs_tol=1e-9)


def test_the_gravity_residual_bound_holds_and_is_not_loose_by_much():
    rng = np.random.default_rng(1)
    scene = _one_arm()
    arm = scene.arms[0]
    masses = np.asarray(arm.masses) * rng.uniform(0.7, 1.3, 3)
    com = rng.uniform(0.3, 0.7, 3)
    bound = gravity_residual_bound(scene, arm.masses, masses, com)
    model = _pin_plant(arm, masses, com, np.asarray(arm.inertias))
    data = model.createData()
    q = rng.uniform(-np.pi, np.pi, (20000, 3))
    worst = max(np.linalg.norm(gravity(arm, qk, G0) - pin.computeGeneralizedGravity(model, data, qk)) for qk in q)
    assert worst <= bound <= 1.2 * worst


# -- the env options -------------------------------------------------------------------------------
import gymnasium as gym  # noqa: E402

from apf_envs.robust import DISTURBANCE_KINDS, Disturbance  # noqa: E402

GYM_ID = "apf_envs/PlanarArms-v0"


def _rollout(steps=40, seed=0, actions=None, **kwargs):
    env = gym.make(GYM_ID, task="crossing", control="torque", max_cycles=1000, **kwargs)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    qs = []
    for k in range(steps):
        a = rng.uniform(-1, 1, env.action_space.shape) if actions is None else actions[k]
        env.step(a.astype(np.float32))
        qs.append(env.unwrapped._task.sim.state_array[0].copy())
    return np.array(qs), env


def test_every_option_at_its_identity_runs_as_the_env_without_it():
    """A disturbance of magnitude 0, an identity mismatch range, zero noise, a delay of 0 and a margin
    of 0 switch the plant's code paths on with nothing to do: the trajectory is the plain env's."""
    plain, _ = _rollout()
    same, env = _rollout(disturbance=dict(kind="uniform", magnitude=0.0), mismatch={}, noise={}, action_delay=0,
                         shield_margin=0.0)
    m = env.unwrapped._task.sim._model
    assert m.plant and m.disturbed and not m.estimated
    np.testing.assert_allclose(same, plain, rtol=0, atol=1e-12)


def test_a_step_disturbance_shows_up_in_the_dynamics():
    """With no shield, exact gravity compensation and a zero policy torque, the arms move only under
    the disturbance: nothing moves before its start, and one period after it the state is the
    solution of M ddq + C dq = d (scipy's Radau on the numpy dynamics, the env on RK4)."""
    from scipy.integrate import solve_ivp

    from apf_envs.dynamics import forward_dynamics

    env = gym.make(GYM_ID, task="crossing", control="torque", shield=None, max_cycles=100, ctrl_dt=0.05,
                   integrator="rk4", disturbance=dict(kind="step", magnitude=2.0, start=0.1))
    env.reset(seed=1)
    u = env.unwrapped._task
    sim, scene = u.sim, u.scene
    zero = np.zeros(env.action_space.shape, np.float32)
    for _ in range(2):  # t = 0, 0.05: before the start
        _, _, _, _, info = env.step(zero)
        assert info["disturbance_torque"] == 0.0 and np.all(sim.dq == 0)
    q0 = sim.q[0].copy()
    d = u.plant.sign[0] * 2.0
    _, _, _, _, info = env.step(zero)
    assert info["disturbance_torque"] == 2.0

    def rhs(_, y):
        q, dq = y[:8], y[8:]
        return np.concatenate([dq] + [forward_dynamics(arm, q[s], dq[s], d[s] + gravity(arm, q[s], G0), G0)
                                      for arm, s in zip(scene.arms, scene.arm_slices)])

    ref = solve_ivp(rhs, (0, 0.05), np.concatenate([q0, np.zeros(8)]), method="Radau", rtol=1e-11, atol=1e-11).y[:, -1]
    np.testing.assert_allclose(np.concatenate([sim.q[0], sim.dq[0]]), ref, rtol=0, atol=1e-6)
    assert np.abs(ref[8:]).max() > 0.1  # it moved


@pytest.mark.parametrize("kind", DISTURBANCE_KINDS)
def test_each_disturbance_keeps_to_its_magnitude_and_the_certificate_holds(kind):
    """Every kind stays within +-magnitude on every joint, and the certificate computed with its bound
    holds against exact geometry at every step (the shielded torque-mode env, a random policy)."""
    mag = 8.0
    env = gym.make(GYM_ID, task="crossing", control="torque", max_cycles=60,
                   disturbance=dict(kind=kind, magnitude=mag, start=0.5, duration=0.5))
    env.reset(seed=2)
    rng = np.random.default_rng(2)
    seen = []
    for _ in range(120):
        _, _, term, trunc, info = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        ext = env.unwrapped._task.sim._world.ext[0]
        assert np.all(np.abs(ext) <= mag + 1e-12) and info["disturbance_torque"] == np.max(np.abs(ext))
        seen.append(info["disturbance_torque"])
        assert info["certificate_holds"]
        assert info["clearance"] >= info["certified_floor"] - 1e-9
        assert info["clearance"] > 0  # the guarded terms (a first link may still swing into its own pedestal,
        # which no shield guards: mount_clearance reports it)
        if term or trunc:
            env.reset()
    assert max(seen) > 0.3 * mag  # it acted


def test_noise_has_the_stated_statistics():
    """Observation noise: the observed angles (atan2 of the sin and cos blocks) and velocities differ
    from the true ones by N(0, obs_q^2) and N(0, obs_dq^2); the shield's estimate error is N(0,
    est_q^2), drawn once per period."""
    env = gym.make(GYM_ID, task="crossing", control="torque", max_cycles=2000,
                   noise=dict(obs_q=0.02, obs_dq=0.1, est_q=0.005))
    env.reset(seed=3)
    u = env.unwrapped._task
    layout = dict(env.unwrapped.observation_layout())
    names = [n for n, _ in env.unwrapped.observation_layout()]
    start = np.cumsum([0] + [k for _, k in env.unwrapped.observation_layout()])
    sl = {n: slice(start[i], start[i + 1]) for i, n in enumerate(names)}
    assert layout["arm_0.dq"] == 4
    eq, edq, est = [], [], []
    for _ in range(400):
        obs, _, term, trunc, _ = env.step(np.zeros(env.action_space.shape, np.float32))
        q, dq = u.sim.q[0, :4], u.sim.dq[0, :4]
        seen = np.arctan2(obs[sl["arm_0.sin_q"]], obs[sl["arm_0.cos_q"]])
        eq.append((seen - q + np.pi) % (2 * np.pi) - np.pi)
        edq.append(obs[sl["arm_0.dq"]] - dq)
        est.append(u.sim._world.est[0].copy())
        assert not (term or trunc)
    for err, std in ((eq, 0.02), (edq, 0.1), (est, 0.005)):
        err = np.concatenate(err)
        assert abs(np.mean(err)) < 4 * std / math.sqrt(len(err))
        assert abs(np.std(err) / std - 1) < 0.08


def test_a_delay_of_k_periods_shifts_the_applied_torque_by_k_periods():
    rng = np.random.default_rng(4)
    actions = rng.uniform(-1, 1, (30, 8)).astype(np.float32)
    delayed, _ = _rollout(30, actions=actions, action_delay=3)
    shifted, _ = _rollout(30, actions=np.concatenate([np.zeros((3, 8), np.float32), actions[:-3]]))
    np.testing.assert_array_equal(delayed, shifted)


def test_a_delay_of_s_integrator_steps_switches_the_command_s_steps_into_the_period():
    """VecSimulator.step(first=a0, split=s) over a 5-step period is the simulator with one step per
    period that holds a0 for s periods and a1 for the rest; in the env, a delay of 7 steps is 1 period
    and 2 steps."""
    from apf_envs.scene import paper_scene

    scene = paper_scene()
    rng = np.random.default_rng(5)
    q0 = np.array([1.2, -0.4, 0.3, 0.2, 1.9, 0.4, -0.3, -0.2])
    a0, a1 = rng.uniform(-5, 5, 8), rng.uniform(-5, 5, 8)
    coarse = VecSimulator(scene, control="torque", ctrl_dt=0.05, sim_dt=0.01)
    fine = VecSimulator(scene, control="torque", ctrl_dt=0.01, sim_dt=0.01)
    for sim in (coarse, fine):
        sim.reset(q0)
    coarse.step(a1[None], first=a0[None], split=2)
    for a in (a0, a0, a1, a1, a1):
        fine.step(a[None])
    np.testing.assert_allclose(coarse.state_array, fine.state_array, rtol=0, atol=1e-12)
    env = gym.make(GYM_ID, control="torque", ctrl_dt=0.05, action_delay=7, delay_unit="step")
    p = env.unwrapped._task.plant
    assert (p.delay_periods, p.split) == (1, 2)


def test_the_robust_margin_keeps_the_shield_that_much_farther_off():
    """With shield_margin m the shield's terms are at r + m: the guarded clearance stays > 0 while eq.
    (10)'s own, which the cost reads, stays > m (a crossing run with bang-bang torques)."""
    env = gym.make(GYM_ID, task="crossing", control="torque", max_cycles=200, shield_margin=0.03)
    env.reset(seed=6)
    rng = np.random.default_rng(6)
    u = env.unwrapped._task
    low = math.inf
    for _ in range(200):
        _, _, term, trunc, info = env.step(rng.choice([-1.0, 1.0], env.action_space.shape).astype(np.float32))
        assert np.nanmin(u.sim.gap) > 0
        low = min(low, np.min(u.sim.scene_gap))
        if term or trunc:
            env.reset()
    assert 0.03 < low < 0.2
    # the starts are drawn outside the margin too (start_margin beyond r + shield_margin)
    vec = gym.make_vec(GYM_ID, num_envs=64, vectorization_mode="vector_entry_point", task="crossing", shield_margin=0.1)
    vec.reset(seed=0)
    assert np.nanmin(vec.unwrapped._task.sim.gap) >= 0.05


@pytest.mark.parametrize("kwargs, match", [
    (dict(disturbance=dict(kind="gust", magnitude=1.0)), "disturbance.kind must be one of"),
    (dict(disturbance=dict(kind="step", magnitude=-1.0)), "disturbance.magnitude must be a finite number >= 0"),
    (dict(disturbance=dict(kind="step", magnitude=math.inf)), "disturbance.magnitude must be a finite number"),
    (dict(disturbance=dict(kind="periodic", magnitude=1.0, frequency=0.0)), "disturbance.frequency must be"),
    (dict(disturbance=dict(kind="step", magnitude=1.0, size=2)), "disturbance has unknown field"),
    (dict(mismatch=dict(mass_scale=(1.2, 0.8))), "mismatch.mass_scale is inverted"),
    (dict(mismatch=dict(mass_scale=(0.0, 1.0))), "mismatch.mass_scale is a scale factor: it must be > 0"),
    (dict(mismatch=dict(com=(0.4, 1.5))), "mismatch.com must lie in"),
    (dict(mismatch=dict(viscous=(-1.0, 1.0))), "mismatch.viscous must lie in"),
    (dict(mismatch=dict(coulomb=(0.0, math.nan))), "mismatch.coulomb must be finite"),
    (dict(noise=dict(obs_q=-0.1)), "noise.obs_q must be a finite number >= 0"),
    (dict(action_delay=1.5), "action_delay must be a whole number >= 0"),
    (dict(action_delay=-1), "action_delay must be a whole number >= 0"),
    (dict(delay_unit="seconds"), "delay_unit must be one of"),
    (dict(shield_margin=-0.01), "shield_margin must be a finite number >= 0"),
    (dict(shield="cbf", control="torque", shield_margin=0.01), "apply to the compiled shields"),
    (dict(observe_action=1), "observe_action must be True or False, got 1"),
    (dict(integral_gain=-1.0), "integral_gain must be a finite number >= 0"),
    (dict(integral_gain=math.nan), "integral_gain must be a finite number >= 0"),
    (dict(integral_limit=0.0), "integral_limit must be a finite number > 0"),
    (dict(control="torque", integral_gain=1.0), "integral_gain .* needs control='impedance'"),
])
def test_bad_options_get_a_clear_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make(GYM_ID, **kwargs)


def test_a_disturbance_object_fills_its_defaults():
    d = Disturbance("white_noise", 3.0)
    assert d.std == 1.0 and d.bound == 3.0


def test_with_every_option_on_the_vector_env_equals_sync_vector_env():
    """Each env draws its disturbances, plant and noise from its own generator, seeded at its reset:
    the native vector env equals Gymnasium's SyncVectorEnv of single envs bit for bit, across
    autoresets."""
    from gymnasium.vector import AutoresetMode

    from tests.test_vector import assert_info_equal

    kw = dict(task="crossing", control="torque", max_cycles=6, ctrl_dt=0.05, action_delay=7, delay_unit="step",
              disturbance=dict(kind="white_noise", magnitude=4.0), noise=dict(obs_q=0.01, obs_dq=0.05, est_q=0.003),
              mismatch=dict(mass_scale=(0.9, 1.1), com=(0.45, 0.55), viscous=(0.0, 0.5), coulomb=(0.0, 0.2)),
              randomize=dict(base_x=(-0.05, 0.05)), shield_margin=0.01, observe_action=True)
    mode = AutoresetMode.NEXT_STEP
    vec = gym.make_vec(GYM_ID, num_envs=3, vectorization_mode="vector_entry_point", autoreset_mode=mode, **kw)
    ref = gym.make_vec(GYM_ID, num_envs=3, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode}, **kw)
    obs, info = vec.reset(seed=7)
    obs_ref, info_ref = ref.reset(seed=7)
    np.testing.assert_array_equal(obs, obs_ref)
    assert_info_equal(info, info_ref)
    rng = np.random.default_rng(8)
    for _ in range(14):
        a = rng.uniform(-1, 1, (3, 8)).astype(np.float32)
        out, out_ref = vec.step(a), ref.step(a)
        for x, y in zip(out[:4], out_ref[:4]):
            np.testing.assert_array_equal(x, y)
        assert_info_equal(out[4], out_ref[4])


def test_an_estimate_that_jumps_into_the_barrier_never_raises():
    """Estimation noise can put the configuration the shield sees inside its barrier while the true
    one is not (eq. (7) has no finite value there): the period runs, unguarded (the shield faulted,
    damping alone in the brake), and the audit reports the true clearances. Found by the sweep:
    est_q = 0.01 rad raised UnsafeStepError within 5 periods of 250 PD envs."""
    env = gym.make_vec(GYM_ID, num_envs=250, vectorization_mode="vector_entry_point", task="crossing",
                       base_separation=2.5, ctrl_dt=0.05, max_cycles=300, target_range=1.0,
                       noise=dict(est_q=0.01))
    env.reset(seed=0)
    sim = env.unwrapped._task.sim
    unguarded = 0
    for _ in range(8):
        _, _, _, _, info = env.step(np.zeros((250, 8), np.float32))
        unguarded += int(np.sum(info["unguarded"]))
        assert np.all(np.isfinite(sim.state_array))
    assert unguarded > 0
    # a reset starts the estimator at the sampled start (an old period's error would put it in contact)
    sim.estimate_error(np.full((250, 8), 0.3))
    env.reset(seed=1)
    assert np.all(sim._world.est == 0) and np.all(sim.gap[np.isfinite(sim.gap)] > 0)


def test_a_disturbance_above_the_certificates_bound_voids_it():
    """The certificate assumes |d_j| <= bound: a period whose disturbance exceeds it reports
    certificate_holds False, one within it True."""
    env = gym.make(GYM_ID, task="crossing", control="torque", max_cycles=100,
                   disturbance=dict(kind="uniform", magnitude=5.0, bound=4.0))
    env.reset(seed=9)
    seen = set()
    for _ in range(40):
        _, _, _, _, info = env.step(np.zeros(env.action_space.shape, np.float32))
        assert info["certificate_holds"] == (info["disturbance_torque"] <= 4.0)
        seen.add(bool(info["certificate_holds"]))
    assert seen == {True, False}


def _blocks(layout):
    ends = np.cumsum([size for _, size in layout])
    return {name: slice(end - size, end) for (name, size), end in zip(layout, ends)}


def test_observe_action_shows_every_arm_its_last_applied_action():
    """``observe_action=True``: every arm's observation (and the state, per arm) ends with every arm's
    action of the last period as applied: clipped to [-1, 1], 0 after a reset and for an arm that is
    done. Off (the default), the spaces are the core's."""
    from apf_envs import planar_arms_v0

    assert planar_arms_v0.parallel_env().observation_space("arm_0").shape == (82,)
    env = planar_arms_v0.parallel_env(task="crossing", observe_action=True, out_of_range="clip", max_cycles=50)
    obs, _ = env.reset(seed=4)
    assert env.observation_space("arm_0").shape == (90,)
    assert env.observation_layout("arm_0")[-1] == ("last_action", 8)
    for agent in env.agents:
        np.testing.assert_array_equal(obs[agent][-8:], 0.0)
    rng = np.random.default_rng(5)
    for _ in range(3):
        actions = {a: rng.uniform(-1.5, 1.5, 4).astype(np.float32) for a in env.agents}
        obs, *_ = env.step(actions)
        applied = np.clip(np.concatenate([actions["arm_0"], actions["arm_1"]]), -1, 1)
        for agent in env.agents:
            np.testing.assert_array_equal(obs[agent][-8:], applied.astype(np.float32))
            assert env.observation_space(agent).contains(obs[agent])
        np.testing.assert_array_equal(env.state()[-16:], np.tile(applied, 2).astype(np.float32))
    obs, _ = env.reset(seed=6)
    np.testing.assert_array_equal(obs["arm_1"][-8:], 0.0)

    # the Gymnasium env's observation (the state) holds the block once per arm; an arm that is done: its
    # entries are 0
    each = gym.make(GYM_ID, observe_action=True, arm_termination="each")
    each.reset(seed=0)
    core = each.unwrapped._task
    core.done[0, 0] = True
    out = each.step(np.full(8, 0.5, np.float32))[0]
    last = out[_blocks(each.unwrapped.observation_layout())["arm_1.last_action"]]
    np.testing.assert_array_equal(last, np.r_[np.zeros(4), np.full(4, 0.5)].astype(np.float32))


def test_the_droop_benchmark_is_pinocchio_agreeing_with_the_model_and_runs():
    """benchmarks/dr_droop.py: its Pinocchio chain with the model's own masses at the link centres is the
    model's gravity (so a nonzero offset is the plant's mismatch alone); a smoke run gives offsets within
    the target range and the PD rows' figures."""
    from benchmarks import dr_droop

    arm = _one_arm().arms[0]
    q = np.random.default_rng(2).uniform(-np.pi, np.pi, (5, 3))
    for qk in q:
        np.testing.assert_allclose(dr_droop.pin_gravity(arm, arm.masses, np.full(3, 0.5), qk, G0),
                                   gravity(arm, qk, G0), atol=1e-9)
    out = dr_droop.main(["--episodes", "3", "--pd-episodes", "1"])
    o = out["offsets"]
    assert len(o["per_episode_max_joint_offset_rad"]) == 3
    assert 0.0 < o["max_joint_offset_rad"]["max"] <= o["target_range_rad"]
    assert [r["randomized"] for r in out["pd"]][:2] == ["nominal", "world"] and len(out["pd"]) == 8


def test_integral_action_holds_a_heavier_plant_at_its_goal_with_the_pinocchio_offset():
    """``integral_gain``: an arm whose plant is 30 % heavier than the model starts at rest at its goal and
    droops; the integral offset it settles on is the static offset ``benchmarks/dr_droop.py`` computes,
    ``(g_plant(goal) - g_model(goal)) / A`` with g_plant from Pinocchio, and the arm is back at its goal.
    Without integral action it stays off by that offset."""
    from benchmarks.dr_droop import pin_gravity

    arm = _one_arm().arms[0]
    goal = (0.2, -0.3, 0.4)
    scene = Scene(arms=(arm,), goals=(goal,), initial=(goal,), stiffness=((100.0, 60.0, 30.0),),
                  damping=((20.0, 12.0, 6.0),), gravity=G0)
    delta = (pin_gravity(arm, 1.3 * np.asarray(arm.masses), np.full(3, 0.5), goal, G0)
             - gravity(arm, np.asarray(goal), G0)) / np.array([100.0, 60.0, 30.0])
    assert np.abs(delta).max() > 0.05  # a droop the test can see
    finals = {}
    for k_i in (0.0, 1.0):
        env = gym.make(GYM_ID, scene=scene, task="paper", mismatch=dict(mass_scale=(1.3, 1.3)), integral_gain=k_i,
                       max_cycles=3000, ctrl_dt=0.05)
        env.reset(seed=0)
        core = env.unwrapped._task
        for _ in range(2000):  # the core steps on past the success that ends the env's episode: 100 s
            core.step(np.zeros((1, 3)))
        finals[k_i] = core.sim.q[0] - np.asarray(goal), core._integral[0].copy()
    err0, z0 = finals[0.0]
    np.testing.assert_array_equal(z0, 0.0)
    np.testing.assert_allclose(-err0, delta, atol=0.02 * np.abs(delta).max() + 1e-3)  # the droop is the offset
    err1, z1 = finals[1.0]
    assert np.abs(err1).max() < 1e-6
    np.testing.assert_allclose(z1, delta, rtol=1e-5)


def test_integral_action_integrates_only_at_rest_unshielded_and_unbraked_and_is_observed():
    """Every period, each joint's offset is ``clip(z + k_i ctrl_dt (goal - q), +-integral_limit)`` where its
    arm is at rest (``||dq_i|| < success_vel_tol``), no avoidance torque acted on it and the governor
    neither blended nor braked; elsewhere it stays. The ``integral`` block of every arm's observation is
    z / integral_limit; a reset sets it to 0. (Randomized crossing episodes with limits and the governor,
    so every freeze and the clamp occur.)"""
    from apf_envs import planar_arms_v0
    from train.common import DOMAIN_RANDOMIZATION

    k_i, lim = 2.0, 0.05
    env = planar_arms_v0.parallel_env(task="crossing", limits=True, governor="braking", integral_gain=k_i,
                                      integral_limit=lim, ctrl_dt=0.05, target_range=1.0, max_cycles=300,
                                      arm_termination="together", **DOMAIN_RANDOMIZATION)
    core = env.unwrapped._task
    assert env.observation_layout("arm_0")[-1] == ("integral", 8)
    rng = np.random.default_rng(3)
    seen = {"integrated": 0, "moving": 0, "shielded": 0, "governed": 0, "clamped": 0}
    for episode in range(3):
        obs, _ = env.reset(seed=20 + episode)
        np.testing.assert_array_equal(obs["arm_1"][-8:], 0.0)
        for period in range(300):  # full actions for a second (the governor brakes), then the PD law (a = 0)
            if not env.agents:
                break
            z = core._integral[0].copy()
            scale = 1.0 if period < 20 else 0.0
            obs, _, _, _, infos = env.step({a: (scale * rng.uniform(-1, 1, 4)).astype(np.float32) for a in env.agents})
            q, dq, goal = core.sim.q[0], core.sim.dq[0], core.goal[0]
            governed = bool(infos["arm_0"]["governor_blend"] < 1.0)  # blended or braked
            for i, sl in enumerate(core._slices):
                rest = np.linalg.norm(dq[sl]) < core.config.success_vel_tol
                shielded = bool(infos[f"arm_{i}"]["shield_active"])
                run = rest and not shielded and not governed
                want = np.clip(z[sl] + k_i * 0.05 * (goal[sl] - q[sl]), -lim, lim) if run else z[sl]
                np.testing.assert_allclose(core._integral[0, sl], want, rtol=0, atol=1e-12)
                seen["integrated"] += run
                seen["moving"] += not rest
                seen["shielded"] += shielded
                seen["governed"] += governed
                seen["clamped"] += bool(run and np.any(np.abs(want) == lim))
            for agent in obs:
                np.testing.assert_allclose(obs[agent][-8:], core._integral[0] / lim, rtol=1e-6)
    assert all(v > 0 for v in seen.values()), seen


def test_with_integral_action_the_vector_env_equals_sync_vector_env():
    """The integral offsets are per env: reset with it, integrated on its own plant (drawn from its
    seed), bit for bit the same in the native vector env and SyncVectorEnv across autoresets."""
    from gymnasium.vector import AutoresetMode

    from tests.test_vector import assert_info_equal

    goal = (0.2, -0.3, 0.4)
    scene = Scene(arms=_one_arm().arms, goals=(goal,), initial=(goal,), stiffness=((100.0, 60.0, 30.0),),
                  damping=((20.0, 12.0, 6.0),), gravity=G0)
    kw = dict(scene=scene, task="paper", mismatch=dict(mass_scale=(1.1, 1.4)), integral_gain=2.0, max_cycles=25,
              ctrl_dt=0.05)
    mode = AutoresetMode.NEXT_STEP
    vec = gym.make_vec(GYM_ID, num_envs=3, vectorization_mode="vector_entry_point", autoreset_mode=mode, **kw)
    ref = gym.make_vec(GYM_ID, num_envs=3, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode}, **kw)
    obs, _ = vec.reset(seed=3)
    np.testing.assert_array_equal(obs, ref.reset(seed=3)[0])
    integral = _blocks(gym.make(GYM_ID, **kw).unwrapped.observation_layout())["arm_0.integral"]
    largest, zeroed = 0.0, 0
    for _ in range(60):
        a = np.zeros((3, 3), np.float32)
        out, out_ref = vec.step(a), ref.step(a)
        for x, y in zip(out[:4], out_ref[:4]):
            np.testing.assert_array_equal(x, y)
        assert_info_equal(out[4], out_ref[4])
        largest = max(largest, float(np.abs(out[0][:, integral]).max()))
        zeroed += int(np.sum(np.all(out[0][:, integral] == 0.0, axis=1)))
    assert largest > 0.05 and zeroed >= 3  # it integrated, and the autoresets set it back to 0
