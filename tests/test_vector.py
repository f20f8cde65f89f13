"""The native vector env: the same trajectories as N single envs, autoreset as documented,
Gymnasium's conventions, and SB3 PPO training on it."""

import numpy as np
import pytest
import gymnasium as gym
from gymnasium.vector import AutoresetMode

import apf_envs  # noqa: F401 - registers the ids
from apf_envs.envs import PlanarArmsVectorEnv

ID = "apf_envs/PlanarArms-v0"


def native(n, mode=AutoresetMode.NEXT_STEP, **kwargs):
    return gym.make_vec(ID, num_envs=n, vectorization_mode="vector_entry_point", autoreset_mode=mode, **kwargs)


def sync(n, mode=AutoresetMode.NEXT_STEP, **kwargs):
    """N single ``gym.make`` envs (TimeLimit included) in Gymnasium's own vector env."""
    return gym.make_vec(ID, num_envs=n, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode}, **kwargs)


def assert_info_equal(a, b, path="info"):
    assert set(a) == set(b), (path, sorted(set(a) ^ set(b)))
    for key in a:
        x, y = a[key], b[key]
        if isinstance(x, dict):
            assert_info_equal(x, y, f"{path}[{key}]")
        elif x.dtype == object:
            assert len(x) == len(y)
            for u, v in zip(x, y):
                if isinstance(u, np.ndarray):
                    np.testing.assert_array_equal(u, v, err_msg=f"{path}[{key}]")
                else:
                    assert u == v, (path, key, u, v)
        else:
            assert x.dtype == y.dtype, (path, key, x.dtype, y.dtype)
            np.testing.assert_array_equal(x, y, err_msg=f"{path}[{key}]")


CASES = [
    dict(task="random", max_cycles=6),
    dict(task="random", shield="spheres", control="torque", max_cycles=5, arm_termination="together"),
    dict(task="paper", shield=None, max_cycles=9, integrator="rk4"),
]


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
@pytest.mark.parametrize("kwargs", CASES)
def test_vector_env_equals_n_single_envs(mode, kwargs):
    """Same seeds and actions: observations, rewards, terminations, truncations and every info
    key (nested per-arm infos, final_obs and final_info included) equal, bit for bit, across
    several autoresets."""
    n = 3
    vec, ref = native(n, mode, **kwargs), sync(n, mode, **kwargs)
    assert vec.metadata["autoreset_mode"] == mode
    obs, info = vec.reset(seed=11)
    obs_ref, info_ref = ref.reset(seed=11)
    np.testing.assert_array_equal(obs, obs_ref)
    assert_info_equal(info, info_ref)
    rng = np.random.default_rng(5)
    ends = 0
    for _ in range(16):
        a = rng.uniform(-1.2, 1.2, (n, vec.single_action_space.shape[0])).astype(np.float32)
        out, out_ref = vec.step(a), ref.step(a)
        for x, y in zip(out[:4], out_ref[:4]):
            np.testing.assert_array_equal(x, y)
            assert x.dtype == y.dtype
        assert_info_equal(out[4], out_ref[4])
        ends += int(np.sum(out[2] | out[3]))
    assert ends >= n, "the run must cross episode ends"


def test_next_step_autoreset_as_documented():
    vec = native(2, task="random", max_cycles=3)
    obs0, _ = vec.reset(seed=0)
    a = np.zeros((2, 8), np.float32)
    for _ in range(3):
        obs, rew, term, trunc, info = vec.step(a)
    assert trunc.all() and not term.any()
    obs, rew, term, trunc, info = vec.step(a)  # the autoreset step: actions ignored
    assert not (term | trunc).any() and np.all(rew == 0.0)
    assert np.all(info["t"] == 0.0) and np.all(info["integrator_steps"] == 0)  # the reset info: no period ran
    single = gym.make(ID, task="random", max_cycles=3)
    single.reset(seed=1)
    for _ in range(3):
        single.step(np.zeros(8, np.float32))
    np.testing.assert_array_equal(obs[1], single.reset()[0])  # env 1 continues its generator


def test_same_step_autoreset_as_documented():
    vec = native(2, AutoresetMode.SAME_STEP, task="random", max_cycles=3)
    vec.reset(seed=0)
    single = gym.make(ID, task="random", max_cycles=3)
    single.reset(seed=0)
    a = np.full((2, 8), 0.3, np.float32)
    for _ in range(3):
        obs, rew, term, trunc, info = vec.step(a)
        last = single.step(a[0])
    assert trunc.all() and info["_final_obs"].all() and info["_final_info"].all()
    np.testing.assert_array_equal(info["final_obs"][0], last[0])
    assert info["final_info"]["t"][0] == pytest.approx(0.03) and info["t"][0] == 0.0
    np.testing.assert_array_equal(obs[0], single.reset()[0])
    obs, rew, term, trunc, info = vec.step(a)  # the next step is an ordinary one
    assert np.all(rew != 0.0) and "final_obs" not in info


def test_disabled_autoreset_and_reset_mask():
    vec = native(3, AutoresetMode.DISABLED, task="random", max_cycles=2)
    obs0, _ = vec.reset(seed=4)
    a = np.zeros((3, 8), np.float32)
    vec.step(a)
    _, _, _, trunc, _ = vec.step(a)
    assert trunc.all()
    with pytest.raises(RuntimeError, match="DISABLED"):
        vec.step(a)
    obs, info = vec.reset(options={"reset_mask": np.array([True, False, True])})
    assert list(info["_t"]) == [True, False, True]
    with pytest.raises(RuntimeError, match="env 1's episode has ended"):
        vec.step(a)
    with pytest.raises(ValueError, match="reset_mask"):
        vec.reset(options={"reset_mask": [1, 0, 1]})


def test_time_limit_and_conventions():
    """make_vec passes the registered max_episode_steps (TimeLimit's truncation, as gym.make);
    spaces, render_fps and the error messages of bad input."""
    vec = native(2, max_cycles=4000)
    assert vec.unwrapped.max_episode_steps == 1500
    short = native(2, max_cycles=4000, max_episode_steps=4)
    short.reset(seed=0)
    for _ in range(4):
        _, _, term, trunc, _ = short.step(np.zeros((2, 8), np.float32))
    assert trunc.all() and not term.any()
    assert vec.single_observation_space.shape == (92,) and vec.observation_space.shape == (2, 92)
    assert vec.action_space.shape == (2, 8) and vec.metadata["render_fps"] == pytest.approx(100.0)
    assert native(1, ctrl_dt=0.02).metadata["render_fps"] == pytest.approx(50.0)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 8\)"):
        vec.step(np.zeros(8))
    with pytest.raises(ValueError, match="real numbers"):
        vec.step(np.full((2, 8), "a"))
    with pytest.raises(ValueError, match=r"action of arm_1 \(env 1\) must be finite"):
        vec.step(np.array([[0.0] * 8, [0.0] * 5 + [np.nan] * 3]))
    with pytest.raises(ValueError, match="not 'human'"):
        PlanarArmsVectorEnv(num_envs=2, render_mode="human")
    with pytest.raises(ValueError, match="autoreset_mode must be"):
        PlanarArmsVectorEnv(num_envs=2, autoreset_mode="sometimes")
    with pytest.raises(TypeError, match="PaperArms-v0 fixes"):
        gym.make_vec("apf_envs/PaperArms-v0", num_envs=2, vectorization_mode="vector_entry_point", task="random")
    paper = gym.make_vec("apf_envs/PaperArms-v0", num_envs=2, vectorization_mode="vector_entry_point")
    np.testing.assert_array_equal(paper.reset(seed=0)[0][0], gym.make("apf_envs/PaperArms-v0").reset(seed=0)[0])


def test_rgb_array_render_gives_one_frame_per_env():
    vec = native(2, render_mode="rgb_array", render_width=160, render_height=120)
    vec.reset(seed=0)
    frames = vec.render()
    assert len(frames) == 2 and all(f.shape == (120, 160, 3) and f.dtype == np.uint8 for f in frames)
    single = gym.make(ID, render_mode="rgb_array", render_width=160, render_height=120)
    single.reset(seed=0)
    assert np.mean(frames[0] != single.render()) < 0.05  # same picture but for the caption
    vec.close()


def test_sb3_ppo_trains_on_the_vector_env_with_zero_collisions():
    """A few thousand PPO steps on the native vector env through the SB3 adapter; a callback
    counts every step's cost and exact overlap: the shield keeps both at zero on every pair it
    guards. A first link swung into its mount (unguarded until joint limits come) is counted
    apart: it must be the whole of any cost."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    from apf_envs.envs.sb3 import make_sb3_vec_env

    class Audit(BaseCallback):
        cost = overlaps = steps = mount = 0

        def _on_step(self):
            for info in self.locals["infos"]:
                self.steps += 1
                if info["mount_clearance"] <= 0:
                    self.mount += 1
                    continue
                self.cost += info["cost"]
                self.overlaps += info["exact_clearance"] <= 0
            return True

    env = make_sb3_vec_env(num_envs=8, seed=0, task="random", max_cycles=200)
    audit = Audit()
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=256, n_epochs=2, seed=0, device="cpu")
    model.learn(4096, callback=audit)
    assert model.num_timesteps >= 4096 and audit.steps >= 4096
    assert audit.cost == 0 and audit.overlaps == 0
    assert audit.mount < 0.2 * audit.steps  # measured: 301 of 4,096 (random targets up to pi from the goal)


def _full_push(n, steps, dim, seed=0):
    """Bang-bang actions at the action space's bounds: torques far above the motors' limits."""
    rng = np.random.default_rng(seed)
    return [np.sign(rng.standard_normal((n, dim))).astype(np.float32) for _ in range(steps)]


LIMITED = dict(task="random", limits=True, control="torque", max_cycles=400)


@pytest.mark.parametrize("shield", ["apf", "apf_damped"])  # the damper: the shield's velocity terms
def test_threaded_and_serial_vector_envs_agree_in_failing_periods(monkeypatch, shield):
    """N = 16 runs the threaded kernel loop (``kernel.PARALLEL_MIN_BATCH``), N = 15 the serial one:
    under torque limits and full push, where periods fail, fall back and run unguarded, the first
    15 envs give the same results bit for bit (issue 23: the threaded loop returned every failed
    period as OK, its state frozen and its report a discarded trial's)."""
    from apf_envs import kernel

    assert kernel.PARALLEL_MIN_BATCH == 16
    monkeypatch.setenv("APF_ENVS_PRANGE", "now")  # numba's threaded loops at N = 16 (the serial one: the module's)
    small, large = native(15, **LIMITED, shield=shield), native(16, **LIMITED, shield=shield)
    small.reset(seed=3)
    large.reset(seed=3)
    events = 0
    for a in _full_push(16, 25, small.single_action_space.shape[0]):
        out, big = small.step(a[:15]), large.step(a)
        for x, y in zip(out[:4], big[:4]):
            np.testing.assert_array_equal(x, y[:15])
        for key in ("fallback", "unguarded", "cost", "exact_clearance", "applied_torque", "torque_excess",
                    "integrator_steps", "rejected_steps", "t"):
            np.testing.assert_array_equal(out[4][key], big[4][key][:15], err_msg=key)
        events += int(out[4]["fallback"].sum() + out[4]["unguarded"].sum())
    assert events > 0, "the run must reach periods that fall back or run unguarded"


def test_threaded_vector_env_equals_sync_vector_env_in_failing_periods():
    """N = 1024 (the threaded loop) against Gymnasium's SyncVectorEnv of single envs, under torque
    limits and full push: every output and info key equal, bit for bit, in periods that fail."""
    n = 1024
    vec, ref = native(n, **LIMITED), sync(n, **LIMITED)
    obs, _ = vec.reset(seed=0)
    obs_ref, _ = ref.reset(seed=0)
    np.testing.assert_array_equal(obs, obs_ref)
    events = 0
    for a in _full_push(n, 6, vec.single_action_space.shape[0], seed=1):
        out, out_ref = vec.step(a), ref.step(a)
        for x, y in zip(out[:4], out_ref[:4]):
            np.testing.assert_array_equal(x, y)
        assert_info_equal(out[4], out_ref[4])
        events += int(out[4]["fallback"].sum() + out[4]["unguarded"].sum())
    assert events > 0, "the run must reach periods that fall back or run unguarded"


PURSUER = dict(start=(0.0, 3.3), motion="pursuit", workspace=((-3.0, 0.3), (3.0, 3.5)))


@pytest.mark.parametrize("governor", ["braking", "braking_per_arm", "braking_split", "braking+pursuer"])
def test_threaded_and_serial_governed_vector_envs_agree(monkeypatch, governor):
    """The braking governor's blended period (``ArmsCore._govern``: the brake mixed in at every
    evaluation) and its brake alone through the threaded loop (N = 16) and the serial one (N = 15):
    under full push, where the brake takes part in most periods, wholly in some and in part in
    others, the first 15 envs give the same results bit for bit, the blend factor included
    (``"braking+pursuer"``: with a moving body pursuing the arms, its travel charged in the blend)."""
    name, _, body = governor.partition("+")
    governed = dict(LIMITED, governor=name, **({"bodies": [PURSUER]} if body else {}))
    monkeypatch.setenv("APF_ENVS_PRANGE", "now")
    small, large = native(15, **governed), native(16, **governed)
    small.reset(seed=4)
    large.reset(seed=4)
    braked = kept = 0
    for a in _full_push(16, 25, small.single_action_space.shape[0], seed=2):
        out, big = small.step(a[:15]), large.step(a)
        for x, y in zip(out[:4], big[:4]):
            np.testing.assert_array_equal(x, y[:15])
        for key in ("braked", "governor_blend", "braking_margin", "joint_braking_margin", "certificate",
                    "certificate_premises", "exact_clearance", "applied_torque", "integrator_steps", "rejected_steps",
                    "t"):
            np.testing.assert_array_equal(out[4][key], big[4][key][:15], err_msg=key)
        blend = out[4]["governor_blend"]
        braked += int((out[4]["braked"] | (blend == 0.0)).sum())
        kept += int(((blend > 0.0) & (blend < 1.0)).sum())
    assert braked > 0 and kept > 0, (braked, kept)
