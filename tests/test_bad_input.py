"""Bad input (issue 23, "Bad input"): every bad argument is refused with a message naming it, what
was wrong and what is accepted, before any state changes; what construction accepts never
raises later (an autoreset inside ``step``)."""

import math
import time
import warnings

import gymnasium as gym
import numpy as np
import pytest

import apf_envs  # noqa: F401 - registers the ids
from apf_envs import planar_arms_v0
from apf_envs.envs import core as core_module
from apf_envs.envs.core import TAU_MAX_LIMIT, ArmsTask, make_config
from apf_envs.tasks import TASKS, Task, register_task, unregister_task

ID = "apf_envs/PlanarArms-v0"


def _vec(n=4, **kw):
    return gym.make_vec(ID, num_envs=n, vectorization_mode="vector_entry_point", **kw)


# -- 1. seeds -------------------------------------------------------------------------------------
def test_vector_seed_list_is_checked_whole_before_any_env_is_seeded():
    vec = _vec(task="random")
    vec.reset(seed=0)
    base = vec.unwrapped
    states = [rng.bit_generator.state for rng in base._rngs]
    q = base._task.sim.state_array.copy()
    with pytest.raises(ValueError, match=r"seed must be None, an int >= 0 .* a list of 4 .*seed\[2\] must be None or "
                                         r"an int >= 0.*got 'x'"):
        vec.reset(seed=[1, 2, "x", 4])
    assert [rng.bit_generator.state for rng in base._rngs] == states  # envs 0 and 1 were not re-seeded
    np.testing.assert_array_equal(base._task.sim.state_array, q)
    for bad, what in ((1.5, "float"), ("7", "str"), (True, "bool"), ([1, 2, 3], "3 entries"), (-1, "negative")):
        with pytest.raises(ValueError, match=rf"^seed must be None, an int >= 0.*{what}"):
            vec.reset(seed=bad)
    assert [rng.bit_generator.state for rng in base._rngs] == states


def _first_obs(api, seed):
    if api == "gym":
        return gym.make(ID, task="random").reset(seed=seed)[0]
    if api == "pettingzoo":
        obs, _ = planar_arms_v0.parallel_env(task="random").reset(seed=seed)
        return np.concatenate(list(obs.values()))
    return _vec(task="random").reset(seed=seed)[0]


@pytest.mark.parametrize("api", ["gym", "pettingzoo", "vector"])
def test_numpy_integer_seeds_seed_as_the_equal_int(api):
    np.testing.assert_array_equal(_first_obs(api, np.int64(3)), _first_obs(api, 3))
    np.testing.assert_array_equal(_first_obs(api, np.uint8(3)), _first_obs(api, 3))


@pytest.mark.parametrize("api", ["gym", "pettingzoo", "vector"])
@pytest.mark.parametrize("seed", [True, np.bool_(False), 2.0, -3])
def test_a_bool_float_or_negative_seed_is_refused_naming_seed(api, seed):
    with pytest.raises(ValueError, match=r"^seed must be None.* an int >= 0"):
        _first_obs(api, seed)


# -- 2. tasks: checked at registration, reward before the first step -------------------------------------
class _Jitter(Task):
    description = "a test task: the scene's start and goals."

    def reset(self, core, rngs, idx):
        shape = (len(idx), self.scene.nq)
        return (np.broadcast_to(self.scene.flat(self.scene.initial), shape),
                np.broadcast_to(self.scene.flat(self.scene.goals), shape))


def test_register_refuses_a_task_whose_reset_is_tasks_own():
    class NoOwnReset(Task):
        description = "a Task subclass that forgot reset"

    with pytest.raises(ValueError, match=r"task 'no_reset_for_tests' \(.*NoOwnReset\) lacks method reset\(\) "
                                         r"\(it inherits Task.reset"):
        register_task("no_reset_for_tests", NoOwnReset)
    assert "no_reset_for_tests" not in TASKS


def test_register_refuses_methods_the_env_cannot_call():
    class TwoArgReset(_Jitter):
        def reset(self, core):  # the env calls reset(core, rngs, idx)
            return super().reset(core, None, [0])

    class NoArgInit(_Jitter):
        def __init__(self):
            pass

    for name, cls, what in (("two_arg_for_tests", TwoArgReset, r"reset\(self, core\) \(called as reset\(self, core, "
                                                                r"rngs, idx\)\)"),
                            ("no_arg_for_tests", NoArgInit, r"__init__\(self\) \(called as __init__\(self, scene, "
                                                            r"config\)\)")):
        with pytest.raises(ValueError, match=rf"task '{name}' .* has methods the env cannot call: {what}"):
            register_task(name, cls)
        assert name not in TASKS


def test_a_reward_missing_a_term_is_refused_before_the_first_step():
    class Partial(_Jitter):
        def reward(self, core, action, info, terminated):
            return {"reward_error": -info["error"], "reward_effort": 0 * info["error"]}

    register_task("partial_reward_for_tests", Partial)
    try:
        for make in (lambda: gym.make(ID, task="partial_reward_for_tests"),
                     lambda: planar_arms_v0.parallel_env(task="partial_reward_for_tests"),
                     lambda: _vec(2, task="partial_reward_for_tests")):
            env = make()
            with pytest.raises(ValueError, match=r"task 'partial_reward_for_tests': reward must return the terms .*"
                                                 r"missing \['reward_success', 'reward_collision'\] \(checked at the "
                                                 r"first reset, before any step\)"):
                env.reset(seed=0)
            task = env.unwrapped._task
            assert np.all(task.cycles == 0) and np.all(task.sim.t == 0.0)  # no physics step ran
    finally:
        unregister_task("partial_reward_for_tests")


def test_the_reward_check_runs_once_and_leaves_the_episode_as_it_was():
    """A task that counts its reward calls: the check is one call, at the first reset only, and
    the rewards and observations are those of an env without the check."""
    calls = []

    class Counting(_Jitter):
        def reward(self, core, action, info, terminated):
            calls.append(1)
            return super().reward(core, action, info, terminated)

    register_task("counting_for_tests", Counting)
    try:
        env = gym.make(ID, task="counting_for_tests")
        env.reset(seed=0)
        env.reset(seed=1)
        assert len(calls) == 1
        ref = gym.make(ID, task="paper")
        ref.reset(seed=1)
        for _ in range(3):
            a = np.full(8, 0.3, dtype=np.float32)
            out, out_ref = env.step(a), ref.step(a)
            np.testing.assert_array_equal(out[0], out_ref[0])
            assert out[1] == out_ref[1]
        assert len(calls) == 4
    finally:
        unregister_task("counting_for_tests")


# -- 3. action_delay, shield_margin, tau_max ---------------------------------------------------------------
@pytest.mark.parametrize("kw, message", [
    (dict(action_delay=10 ** 9), r"action_delay must be less than the episode's length, 1500 control periods .*"
                                 r"accepted 0 to 1499, got 1000000000"),
    (dict(action_delay=10 ** 5), r"action_delay must be less than .*accepted 0 to 1499, got 100000"),
    (dict(action_delay=20, max_cycles=20), r"action_delay must be less than the episode's length, 20 control "
                                           r"periods .*accepted 0 to 19, got 20"),
    (dict(action_delay=100, max_cycles=20, ctrl_dt=0.05, control="torque", delay_unit="step"),
     r"action_delay must be less than the episode's length, 100 integrator steps \(max_cycles = 20 times "
     r"ctrl_dt / sim_dt\).*accepted 0 to 99, got 100"),
    (dict(shield_margin=5), r"shield_margin must be a finite number in \[0, 0.25\) m, below the scene's avoidance "
                            r"range rho .*got 5"),
    (dict(shield_margin=0.25), r"shield_margin must be a finite number in \[0, 0.25\) m"),
    (dict(shield_margin=0.2, scene="arms8x6"), r"shield_margin = 0.2 m leaves the initial configuration unsafe: "
                                               r"the shield's term arm_0.link_3 / arm_0.link_5 starts at D - r = "
                                               r"0.14\d+ m, within the margin; shield_margin must be in \[0, 0.14"),
    (dict(tau_max=1e300, control="torque"), r"tau_max must be a finite number in \(0, 1e\+06\] N m .*got 1e\+300"),
    (dict(tau_max=math.inf), r"tau_max must be a finite number > 0, got inf"),
    (dict(tau_max=2e6), r"tau_max must be a finite number in \(0, 1e\+06\] N m"),
])
def test_non_physical_scales_are_refused_at_construction(kw, message):
    t = time.perf_counter()
    with pytest.raises(ValueError, match=message):
        env = gym.make(ID, **kw)
        env.reset(seed=0)  # (what construction accepted must not fail here either)
    assert time.perf_counter() - t < 30  # no 1e9-period queue was allocated


def test_the_bounds_themselves_are_accepted():
    assert TAU_MAX_LIMIT == 1e6
    for kw in (dict(action_delay=19, max_cycles=20), dict(action_delay=99, max_cycles=20, ctrl_dt=0.05,
                                                            control="torque", delay_unit="step"),
               dict(tau_max=TAU_MAX_LIMIT, control="torque"), dict(shield_margin=0.2), dict(shield_margin=0.14,
                                                                                           scene="arms8x6")):
        env = gym.make(ID, **kw)
        env.reset(seed=0)
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)  # no overflow
            env.step(np.ones(env.action_space.shape, dtype=np.float32))


# -- 4. randomize: refused at construction, or redrawn at the reset ---------------------------------------
def test_ranges_whose_corner_world_has_no_start_are_refused_at_construction():
    for task in ("random", "crossing"):
        with pytest.raises(ValueError, match=r"randomize.obstacle_xy = \(0.5, 0.5\) can draw a world with no "
                                             r"admissible start \(every draw at its one value; start_margin = "
                                             r"0.05 m\): narrow the range"):
            gym.make(ID, task=task, randomize=dict(obstacle_xy=(0.5, 0.5)))
    # the wall tilted through a base at the range's end
    with pytest.raises(ValueError, match=r"randomize.obstacle_angle = \(-0.3, 0.3\) can draw a world with no "
                                         r"admissible start \(every draw at its low end"):
        _vec(2, task="random", randomize=dict(obstacle_angle=(-0.3, 0.3)))


def test_ranges_whose_corner_world_the_scene_refuses_are_refused_at_construction():
    # heavier links than the preset's torque limits can hold: the drawn Scene itself is refused
    with pytest.raises(ValueError, match=r"randomize.mass_scale = \(1.0, 5.0\) can draw a world that is refused "
                                         r"\(every draw at its high end\): .*torque limit"):
        gym.make(ID, task="random", limits=True, randomize=dict(mass_scale=(1.0, 5.0)))


def _counting_worlds(monkeypatch):
    drawn = []
    original = ArmsTask._draw_worlds

    def counting(self, rngs, idx):
        drawn.append(len(idx))
        return original(self, rngs, idx)

    monkeypatch.setattr(ArmsTask, "_draw_worlds", counting)
    return drawn


def test_an_autoreset_into_a_world_with_no_start_draws_again_and_never_raises(monkeypatch):
    """``obstacle_angle`` in +-1.5 rad: its corners (the wall near vertical) have starts, but
    about one world in three in between tilts the wall through a base. Construction accepts the
    range; every autoreset draws again until its world has a start, and ``step`` never raises."""
    drawn = _counting_worlds(monkeypatch)
    kw = dict(task="random", max_cycles=1, randomize=dict(obstacle_angle=(-1.5, 1.5)))
    vec = _vec(3, **kw)
    vec.reset(seed=1)
    resets = 3
    rng = np.random.default_rng(0)
    for _ in range(8):
        _, _, term, trunc, info = vec.step(rng.uniform(-1, 1, vec.action_space.shape).astype(np.float32))
        resets += int((term | trunc).sum())
        if "cost" in info:
            assert np.all(info["cost"] == 0)
    assert sum(drawn) > resets  # some worlds had no start and were drawn again
    # each env of the vector env is the single env of its seed, redrawn worlds included
    for b in range(3):
        single = gym.make(ID, **kw).unwrapped
        obs, _ = single.reset(seed=1 + b)
        np.testing.assert_array_equal(obs, vec.reset(seed=1)[0][b])
        assert single._task.world_scene() == vec.unwrapped._task.world_scene(b)


def test_after_world_tries_an_env_falls_back_to_the_nominal_world(monkeypatch):
    monkeypatch.setattr(core_module, "_WORLD_TRIES", 1)
    env = gym.make(ID, task="random", randomize=dict(obstacle_angle=(-1.5, 1.5))).unwrapped
    with pytest.warns(UserWarning, match="had no admissible start; this episode runs in the nominal world"):
        env.reset(seed=1)  # seed 1's first world tilts the wall through a base
    assert env._task.world_scene() == env.scene


def test_typical_resets_draw_one_world(monkeypatch):
    drawn = _counting_worlds(monkeypatch)
    vec = _vec(8, task="crossing", randomize=dict(base_x=(-0.15, 0.15), mass_scale=(0.8, 1.2)))
    for seed in range(3):
        vec.reset(seed=seed)
    assert sum(drawn) == 24


# -- 5. the random task on arms8x6 -----------------------------------------------------------------------------
def test_random_task_on_arms8x6_resets_in_seconds_with_clear_starts():
    vec = _vec(4, scene="arms8x6", task="random")
    t = time.perf_counter()
    _, info = vec.reset(seed=0)
    elapsed = time.perf_counter() - t
    task = vec.unwrapped._task
    q = task.sim.state_array[:, :task.scene.nq]
    assert np.all(task._admissible(q)) and np.all(task._admissible(task.goal))  # the env's own check
    assert np.all(info["cost"] == 0) and np.all(info["exact_clearance"] > 0) and np.all(info["clearance"] > 0.05)
    assert len({tuple(row) for row in np.round(q, 9)}) == 4  # four different starts
    assert elapsed < 20, elapsed  # 0.4 s measured (4 envs, start and goal)
    # and it runs
    _, _, _, _, info = vec.step(np.zeros(vec.action_space.shape, dtype=np.float32))
    assert np.all(info["cost"] == 0)


def test_random_task_on_arms8x6_hint_names_only_what_the_scene_takes():
    env = gym.make(ID, scene="arms8x6", task="random", start_margin=1.0)
    with pytest.raises(RuntimeError, match="no admissible configuration") as err:
        env.reset(seed=0)
    assert "base_separation" not in str(err.value) and "start_margin" in str(err.value)
    assert "goal_spread" not in str(err.value)  # the random task draws no spread
    with pytest.raises(RuntimeError, match="spread the bases \\(base_separation\\)"):
        gym.make(ID, scene="paper", task="random", start_margin=2.0).reset(seed=0)


def test_paper_random_draws_are_the_uniform_samplers():
    """The paper scene (2 arms) keeps the uniform sampler: the start is the first admissible row
    of the env generator's first batch of 256 uniform draws in [-pi, pi] (cut to the joint
    limits less the joint terms' range, ``Scene.rho_joint``)."""
    from gymnasium.utils import seeding

    env = gym.make(ID, task="random").unwrapped
    env.reset(seed=5)
    task = env._task
    lo, hi = task._joint_limits
    lo, hi = lo + task.scene.rho_joint, hi - task.scene.rho_joint
    rng, _ = seeding.np_random(5)
    draws = rng.uniform(np.maximum(-np.pi, lo), np.minimum(np.pi, hi), size=(256, task.scene.nq))
    first = draws[np.flatnonzero(task._admissible(draws))[0]]
    np.testing.assert_array_equal(task.sim.state_array[0, :task.scene.nq], first)


def test_make_config_accepts_what_it_did():
    # the checks refuse only what they name
    make_config(action_delay=3, shield_margin=0.05, tau_max=200.0, control="torque")
