"""Tasks as objects (``apf_envs.tasks``): a task defined outside the package, registered, runs in
the Gymnasium env, the PettingZoo env and the native vector env with its own reset, success and
reward; registration refuses a broken task or a taken name; the manual lists the registry."""

import numpy as np
import pytest
import gymnasium as gym
from gymnasium.utils import seeding

import apf_envs  # noqa: F401 - registers the ids
from apf_envs import planar_arms_v0
from apf_envs.envs import EnvConfig, make_config
from apf_envs.envs.core import ArmsTask
from apf_envs.envs.manual import COMMON
from apf_envs.scene import paper_scene
from apf_envs.tasks import BUILTIN_TASKS, REWARD_TERMS, TASKS, Task, register_task, task_names, unregister_task

ID = "apf_envs/PlanarArms-v0"
NAME = "jittered_goal_for_tests"
JITTER = 0.1


class JitteredGoal(Task):
    """The scene's initial start; its goals moved by a uniform draw in +-JITTER per joint from
    the env's own generator. Every arm succeeds at once; the reward is -3 error^2 - 0.5."""

    description = "a test task: the scene's start, its goals jittered."

    def __init__(self, scene, config):
        super().__init__(scene, config)
        if scene.initial is None or scene.goals is None:
            raise ValueError(f"task={NAME!r} needs initial and goals")
        self.q0, self.g0 = scene.flat(scene.initial, "initial"), scene.flat(scene.goals, "goals")

    def reset(self, core, rngs, idx):
        goal = np.stack([self.g0 + rngs[b].uniform(-JITTER, JITTER, self.scene.nq) for b in idx])
        return np.broadcast_to(self.q0, goal.shape), goal.reshape(len(idx), self.scene.nq)

    def success(self, core, error, speed):
        return np.ones(error.shape, dtype=bool)

    def reward(self, core, action, info, terminated):
        zero = np.zeros_like(info["error"])
        return {"reward_error": -3.0 * info["error"] ** 2, "reward_effort": zero - 0.5,
                "reward_success": zero, "reward_collision": zero}


def expected_goal(seed):
    rng, _ = seeding.np_random(seed)
    g0 = paper_scene().flat(paper_scene().goals, "goals")
    return g0 + rng.uniform(-JITTER, JITTER, len(g0))


@pytest.fixture
def jittered():
    register_task(NAME, JitteredGoal)
    try:
        yield NAME
    finally:
        if NAME in TASKS:
            unregister_task(NAME)


def test_builtins_are_registered_and_the_registry_is_read_only():
    assert task_names()[:3] == ("paper", "random", "crossing")
    assert all(TASKS[name] is cls for name, cls in BUILTIN_TASKS.items())
    with pytest.raises(TypeError):
        TASKS["mine"] = JitteredGoal
    assert NAME not in TASKS  # the fixture cleaned up (or never ran)


def test_custom_task_in_the_gymnasium_env(jittered):
    env = gym.make(ID, task=jittered)
    _, info = env.reset(seed=3)
    base = env.unwrapped
    scene = base.scene
    np.testing.assert_array_equal(np.concatenate(base.goals()), expected_goal(3))
    np.testing.assert_array_equal(np.concatenate(base.joint_angles()), scene.flat(scene.initial, "initial"))
    assert isinstance(base._task.task, JitteredGoal)
    _, reward, terminated, truncated, info = env.step(np.zeros(scene.nq, dtype=np.float32))
    errors = np.array([a["error"] for a in info["arms"].values()])
    assert terminated and not truncated and info["success"]  # its success, not the tolerances
    assert reward == pytest.approx(np.sum(-3.0 * errors ** 2 - 0.5), rel=1e-12)
    for a in info["arms"].values():
        assert a["reward_error"] == -3.0 * a["error"] ** 2 and a["reward_effort"] == -0.5
        assert a["reward_success"] == 0.0 and a["reward_collision"] == 0.0


def test_custom_task_in_the_pettingzoo_env(jittered):
    env = planar_arms_v0.parallel_env(task=jittered)
    env.reset(seed=5)
    np.testing.assert_array_equal(np.concatenate(env.goals()), expected_goal(5))
    actions = {a: np.zeros(env.action_space(a).shape, dtype=np.float32) for a in env.agents}
    _, rewards, terms, truncs, infos = env.step(actions)
    for agent in env.possible_agents:
        assert terms[agent] and not truncs[agent]
        assert rewards[agent] == pytest.approx(-3.0 * infos[agent]["error"] ** 2 - 0.5, rel=1e-12)
    assert not env.agents


def test_custom_task_in_the_native_vector_env(jittered):
    n = 3
    vec = gym.make_vec(ID, num_envs=n, vectorization_mode="vector_entry_point", task=jittered)
    vec.reset(seed=7)
    task = vec.unwrapped._task
    for k in range(n):  # env k seeded 7 + k, each drawing from its own generator
        np.testing.assert_array_equal(task.goal[k], expected_goal(7 + k))
    _, rewards, terminated, truncated, _ = vec.step(np.zeros((n, task.scene.nq), dtype=np.float32))
    assert terminated.all() and not truncated.any()
    err = task._info(np.ones(n, dtype=bool), np.zeros((n, task.n_arms), dtype=bool), None)["error"]
    np.testing.assert_allclose(rewards, np.sum(-3.0 * err ** 2 - 0.5, axis=1), rtol=1e-12)
    vec.close()


def test_config_accepts_registered_names_only(jittered):
    assert make_config(task=jittered).task == jittered
    with pytest.raises(ValueError, match="task must be one of") as err:
        EnvConfig(task="nope")
    for name in ("paper", "random", "crossing", jittered):
        assert repr(name) in str(err.value)
    unregister_task(jittered)
    with pytest.raises(ValueError, match="task must be one of"):
        EnvConfig(task=jittered)


def test_the_task_validates_the_scene(jittered):
    from apf_envs.scene import Scene

    scene = paper_scene()
    bare = Scene(arms=scene.arms, obstacles=scene.obstacles, stiffness=scene.stiffness, damping=scene.damping)
    with pytest.raises(ValueError, match=f"task={NAME!r} needs initial and goals"):
        planar_arms_v0.parallel_env(scene=bare, task=jittered)


def test_a_reset_or_reward_of_the_wrong_shape_is_refused():
    class Flat(Task):
        description = "returns one configuration for all envs"

        def reset(self, core, rngs, idx):
            return self.scene.flat(self.scene.initial, "initial"), self.scene.flat(self.scene.goals, "goals")

    class Partial(JitteredGoal):
        def reward(self, core, action, info, terminated):
            return {"reward_error": -info["error"]}

    for name, cls in (("flat_for_tests", Flat), ("partial_for_tests", Partial)):
        register_task(name, cls)
    try:
        with pytest.raises(ValueError, match="reset must return finite"):
            ArmsTask(make_config(task="flat_for_tests"), num_envs=2).reset([np.random.default_rng(0)] * 2)
        # a reward missing a term is refused at the first reset, before a step has moved anything
        core = ArmsTask(make_config(task="partial_for_tests"), num_envs=2)
        with pytest.raises(ValueError, match=r"'partial_for_tests': reward must return the terms .*missing "
                                             r"\['reward_effort', 'reward_success', 'reward_collision'\]"):
            core.reset([np.random.default_rng(s) for s in range(2)])
        assert not core._started.any() or np.all(core.cycles == 0)
    finally:
        unregister_task("flat_for_tests")
        unregister_task("partial_for_tests")


# -- registration refuses a broken task ----------------------------------------------------------
class NoReset:
    description = "lacks reset"

    def __init__(self, scene, config):
        pass

    def check(self, core):
        pass

    def success(self, core, error, speed):
        return error < 0.1

    def reward(self, core, action, info, terminated):
        return {}


class NoDescription(JitteredGoal):
    description = None


class NoRewardNoSuccess:
    description = "lacks two"
    check = reset = NoReset.check


@pytest.mark.parametrize("cls, missing", [(NoReset, ["method reset()"]), (NoDescription, ["attribute description"]),
                                          (NoRewardNoSuccess, ["method success()", "method reward()"])])
def test_register_refuses_a_task_missing_part_of_the_interface(cls, missing):
    with pytest.raises(ValueError, match="lacks") as err:
        register_task("broken_for_tests", cls)
    for what in missing:
        assert what in str(err.value)
    assert "broken_for_tests" not in TASKS


def test_register_refuses_a_taken_name_a_non_class_and_a_bad_name(jittered):
    for name in ("paper", jittered):
        with pytest.raises(ValueError, match=f"task '{name}' is already registered"):
            register_task(name, JitteredGoal)
    assert TASKS["paper"] is BUILTIN_TASKS["paper"] and TASKS[jittered] is JitteredGoal
    with pytest.raises(ValueError, match="must be a class"):
        register_task("instance_for_tests", JitteredGoal(paper_scene(), make_config()))
    with pytest.raises(ValueError, match="identifier"):
        register_task("not a name", JitteredGoal)
    with pytest.raises(ValueError, match="built-in"):
        unregister_task("paper")


def test_reward_terms_are_the_documented_info_keys():
    for key in REWARD_TERMS:
        assert f"``{key}" in COMMON


def test_the_manual_lists_the_registered_builtins():
    row = next(line for line in COMMON.splitlines() if line.strip().startswith("``task``"))
    start = COMMON.split("Starting State")[1].split("Episode End")[0]
    for name, cls in BUILTIN_TASKS.items():
        assert f'``"{name}"``' in row
        assert f'``task="{name}"``' in start
        assert " ".join(cls.description.split()[:6]) in " ".join(start.split())


class TimeLeft(JitteredGoal):
    """A task that adds to the observation: the fraction of the episode left, in [0, 1], and the
    arm's own error, which the task bounds by 10 rad itself."""

    description = "a test task: the jittered goal, with the time left and the error observed."
    observation_extras = (("time_left", 1, 0.0, 1.0), ("error", 1, 0.0, 10.0))

    def success(self, core, error, speed):
        return np.zeros(error.shape, dtype=bool)  # episodes run to their truncation

    def observe_extras(self, core):
        left = 1.0 - core.cycles / core.max_cycles
        error = np.stack([np.linalg.norm((core.sim.q - core.goal)[:, s], axis=1) for s in core._slices], axis=1)
        return np.stack([np.repeat(left[:, None], core.n_arms, axis=1), np.minimum(error, 10.0)], axis=-1)


def test_a_task_adds_blocks_to_every_api_observation():
    """``observation_extras``: appended to every arm's observation and, per arm, to the state's
    end, in the spaces and layouts of the three APIs; Gymnasium's and PettingZoo's checkers pass;
    the values are the task's."""
    from gymnasium.utils.env_checker import check_env
    from pettingzoo.test import parallel_api_test

    name = "time_left_for_tests"
    register_task(name, TimeLeft)
    try:
        base = planar_arms_v0.parallel_env(task="paper")
        env = planar_arms_v0.parallel_env(task=name, max_cycles=20)
        for agent in env.possible_agents:
            assert env.observation_space(agent).shape[0] == base.observation_space(agent).shape[0] + 2
            assert env.observation_layout(agent)[-2:] == [("time_left", 1), ("error", 1)]
        obs, _ = env.reset(seed=1)
        base.reset(seed=1)
        core = env._task
        assert env.state().shape == (base.state().shape[0] + 4,)
        np.testing.assert_array_equal([obs[a][-2] for a in env.agents], 1.0)  # at a reset: all the time left
        for _ in range(3):
            obs, *_ = env.step({a: np.zeros(env.action_space(a).shape, np.float32) for a in env.agents})
        for i, agent in enumerate(env.agents):
            assert obs[agent][-2] == np.float32(1.0 - 3 / 20)
            assert obs[agent][-1] == np.float32(np.linalg.norm(core.sim.q[0, core._slices[i]]
                                                               - core.goal[0, core._slices[i]]))
        assert env.state()[-4:].tolist() == [obs[a][j] for a in env.agents for j in (-2, -1)]
        parallel_api_test(planar_arms_v0.parallel_env(task=name, max_cycles=20), num_cycles=30)
        gym_env = gym.make(ID, task=name, max_cycles=20)
        check_env(gym_env.unwrapped, skip_render_check=True)
        assert gym_env.observation_space.shape == (base.state_space.shape[0] + 4,)
        vec = gym.make_vec(ID, num_envs=2, vectorization_mode="vector_entry_point", task=name, max_cycles=20)
        o, _ = vec.reset(seed=0)
        assert o.shape == (2, base.state_space.shape[0] + 4) and vec.single_observation_space.contains(o[0])
        vec.close()
    finally:
        unregister_task(name)


class BadExtras(TimeLeft):
    def observe_extras(self, core):
        return super().observe_extras(core) + 2.0  # time left above its declared 1.0


@pytest.mark.parametrize("extras, match", [
    ((("t", 0, 0.0, 1.0),), "size must be an int > 0"),
    ((("t", 1, 1.0, 0.0),), "low < high"),
    ((("t", 1, 0.0, float("inf")),), "finite numbers"),
    ((("t", 1, 0.0, 1.0), ("t", 1, 0.0, 1.0)), "new, non-empty str"),
    ([("t", 1, 0.0, 1.0)], "must be a tuple"),
])
def test_register_refuses_bad_observation_extras(extras, match):
    cls = type("Bad", (TimeLeft,), {"observation_extras": extras})
    with pytest.raises(ValueError, match=match):
        register_task("bad_extras_for_tests", cls)
    assert "bad_extras_for_tests" not in TASKS
    lacking = type("Lacking", (JitteredGoal,), {"observation_extras": (("t", 1, 0.0, 1.0),)})
    with pytest.raises(ValueError, match="observe_extras"):
        register_task("bad_extras_for_tests", lacking)


def test_extras_outside_their_bounds_are_refused_naming_the_block():
    register_task("bad_extras_for_tests", BadExtras)
    try:
        with pytest.raises(ValueError, match="outside block 'time_left'"):
            planar_arms_v0.parallel_env(task="bad_extras_for_tests").reset(seed=0)
    finally:
        unregister_task("bad_extras_for_tests")


def test_the_env_core_keeps_its_earlier_name():
    from apf_envs.envs import ArmsCore

    assert ArmsTask is ArmsCore
    assert ArmsCore.sample_admissible is ArmsCore._sample and ArmsCore.check_start is ArmsCore._check_start
