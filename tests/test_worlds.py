"""Per-env worlds (issue 11, item 5): seeded randomization of bases, obstacles and masses, one
world per env of the batch, drawn at each reset; the compiled core runs each env in its own."""

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import apf_envs  # noqa: F401 - registers the ids
from apf_envs import planar_arms_v0
from apf_envs.integrate import Simulator, VecSimulator
from apf_envs.scene import arms8x6_scene, paper_scene
from apf_envs.shield import APFShield
from apf_envs.worlds import WorldRanges
from tests.oracle import shield as oracle

ID = "apf_envs/PlanarArms-v0"
RANGES = dict(base_x=(-0.2, 0.2), obstacle_xy=(-0.05, 0.05), obstacle_angle=(-0.1, 0.1),
              obstacle_scale=(0.8, 1.2), mass_scale=(0.7, 1.3))
from tests.test_vector import assert_info_equal  # noqa: E402


def test_draw_changes_what_the_ranges_name_and_nothing_else():
    scene = paper_scene()
    world = WorldRanges(**RANGES).draw(scene, np.random.default_rng(0))
    for arm, ref in zip(world.arms, scene.arms):
        assert arm.base[1] == ref.base[1] and abs(arm.base[0] - ref.base[0]) <= 0.2
        assert arm.lengths == ref.lengths and arm.widths == ref.widths and arm.mount == ref.mount
        ratio = np.asarray(arm.masses) / np.asarray(ref.masses)
        assert np.all((0.7 <= ratio) & (ratio <= 1.3)) and np.ptp(ratio) > 0
    wall, ped0, ped1 = world.obstacles
    # each pedestal carries one arm and moves with it; the wall is no mount and is drawn
    assert ped0.center[0] == world.arms[0].base[0] and ped1.center[0] == world.arms[1].base[0]
    assert (ped0.length, ped0.width, ped0.angle) == (scene.obstacles[1].length, scene.obstacles[1].width,
                                                     scene.obstacles[1].angle)
    assert 0 < abs(wall.center[1]) <= 0.05 and 0 < abs(wall.angle) <= 0.1 and 4.8 <= wall.length <= 7.2
    assert WorldRanges().draw(scene, np.random.default_rng(0)) == scene  # the identity ranges


def test_each_env_steps_in_its_own_world_as_the_numpy_reference_does():
    """Two envs of one VecSimulator in different worlds: each one's torques, gaps and energy are
    the numpy reference's in that world, and its trajectory a one-env simulator's there."""
    scene = paper_scene()
    worlds = [WorldRanges(**RANGES).draw(scene, np.random.default_rng(s)) for s in (1, 2)]
    vec = VecSimulator(scene, "apf", num_envs=2)
    for b, w in enumerate(worlds):
        vec.set_world(b, w)
    q0 = scene.flat(scene.initial)
    vec.reset(np.tile(q0, (2, 1)))
    goal = np.tile(scene.flat(scene.goals), (2, 1))
    for b, w in enumerate(worlds):
        shield = APFShield(w)
        out = oracle.evaluate(shield, oracle.kinematics(w, q0))
        oracle.assert_reported(vec.gap[b], vec.r[b], out.gap, out.r, w.rho)  # a far pair: its proven bound
        np.testing.assert_allclose(vec.shield_torque[b], out.torque, rtol=1e-12, atol=1e-12)
    assert not np.array_equal(vec.scene_gap[0], vec.scene_gap[1])
    singles = [Simulator(w, "apf") for w in worlds]
    for s in singles:
        s.reset(q0)
    for _ in range(20):
        vec.step(goal)
        for b, s in enumerate(singles):
            s.step(goal[b])
            np.testing.assert_array_equal(vec.q[b], s.q)
            np.testing.assert_array_equal(vec.dq[b], s.dq)
    with pytest.raises(ValueError, match="set_world needs a Scene with the simulator's arms"):
        vec.set_world(0, arms8x6_scene())


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_randomized_vector_env_equals_sync_vector_env(mode):
    """The worlds come from each env's generator at each reset: the native vector env equals
    Gymnasium's SyncVectorEnv of single envs bit for bit, across autoresets (new worlds)."""
    kw = dict(task="random", max_cycles=5, randomize=RANGES)
    vec = gym.make_vec(ID, num_envs=3, vectorization_mode="vector_entry_point", autoreset_mode=mode, **kw)
    ref = gym.make_vec(ID, num_envs=3, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode}, **kw)
    obs, info = vec.reset(seed=3)
    obs_ref, info_ref = ref.reset(seed=3)
    np.testing.assert_array_equal(obs, obs_ref)
    assert_info_equal(info, info_ref)
    rng = np.random.default_rng(4)
    bases = set()
    for _ in range(13):
        a = rng.uniform(-1, 1, (3, 8)).astype(np.float32)
        out, out_ref = vec.step(a), ref.step(a)
        for x, y in zip(out[:4], out_ref[:4]):
            np.testing.assert_array_equal(x, y)
        assert_info_equal(out[4], out_ref[4])
        bases |= {float(x) for x in vec.unwrapped._task.sim._world.bases[:, 0, 0]}
    assert len(bases) >= 6  # three envs, at least one new world each
    for b in range(3):
        single = ref.envs[b].unwrapped._task.world_scene()
        assert vec.unwrapped._task.world_scene(b) == single


def test_same_seed_same_worlds_and_off_means_untouched():
    def first(**kw):
        par = planar_arms_v0.parallel_env(task="crossing", base_separation=2.5, **kw)
        obs, _ = par.reset(seed=5)
        return par, obs

    a, obs_a = first(randomize=RANGES)
    b, obs_b = first(randomize=WorldRanges(**RANGES))
    assert a.unwrapped._task.world_scene() == b.unwrapped._task.world_scene() != a.unwrapped.scene
    np.testing.assert_array_equal(obs_a["arm_0"], obs_b["arm_0"])
    off, obs_off = first()
    assert off.unwrapped._task.world_scene() is off.unwrapped.scene
    # observations are relative to the env's own bases; with a world drawn they differ
    assert not np.array_equal(obs_off["arm_0"], obs_a["arm_0"])
    assert a.observation_space("arm_0").contains(obs_a["arm_0"])
    assert a.observation_space("arm_0").shape == off.observation_space("arm_0").shape


def test_randomized_render_draws_the_env_world():
    from apf_envs.render import BACKGROUND_COLOUR, OBSTACLE_COLOUR

    env = gym.make(ID, task="random", randomize=dict(base_x=(0.3, 0.3)), render_mode="rgb_array").unwrapped
    env.reset(seed=0)
    assert env.render().shape == (480, 720, 3)
    renderer, world = env._renderer, env._task.world_scene()
    scene = env.scene
    frame = renderer.frame(scene.flat(scene.initial), world=world)
    # arm 0's pedestal is drawn where its world put it, 0.3 m right of the scene's
    px = [np.rint(renderer.world_to_pixel(np.array(p))).astype(int) for p in ((-1.5, 0.25), (-1.2, 0.25))]
    assert tuple(frame[px[1][1], px[1][0]]) == tuple(OBSTACLE_COLOUR)
    assert tuple(frame[px[0][1], px[0][0]]) == tuple(BACKGROUND_COLOUR)
    nominal = renderer.frame(scene.flat(scene.initial))
    assert tuple(nominal[px[0][1], px[0][0]]) == tuple(OBSTACLE_COLOUR)


def test_randomized_world_n1024_vector_env_and_sb3_training():
    """A per-episode randomized world through the vector env at N = 1024, and through a few
    thousand steps of SB3 PPO: every env in its own world, no guarded pair ever overlapping."""
    from stable_baselines3 import PPO

    from apf_envs.envs.sb3 import make_sb3_vec_env

    ranges = dict(base_x=(-0.15, 0.15), mass_scale=(0.8, 1.2))
    vec = gym.make_vec(ID, num_envs=1024, vectorization_mode="vector_entry_point", task="crossing",
                       randomize=ranges)
    vec.reset(seed=0)
    world = vec.unwrapped._task.sim._world
    assert np.unique(world.bases[:, 0, 0]).size == 1024 and np.unique(world.masses[:, 0]).size == 1024
    rng = np.random.default_rng(0)
    for _ in range(5):
        _, _, _, _, info = vec.step(rng.uniform(-1, 1, (1024, 8)).astype(np.float32))
        assert np.all(info["clearance"] > 0) and np.all(info["certificate_holds"])
    env = make_sb3_vec_env(num_envs=8, seed=0, task="crossing", base_separation=2.5, randomize=ranges)
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=256, n_epochs=1, seed=0, device="cpu")
    model.learn(2048)
    assert model.num_timesteps >= 2048


def test_bad_ranges_are_refused_naming_the_range():
    cases = [(dict(base_x=(0.2, -0.2)), "randomize.base_x is inverted"),
             (dict(mass_scale=(0.0, 1.0)), "randomize.mass_scale is a scale factor"),
             (dict(obstacle_xy=(0.0, math.inf)), "randomize.obstacle_xy must be finite"),
             (dict(obstacle_angle=0.1), r"randomize.obstacle_angle must be a \(low, high\) pair"),
             (dict(base_y=(0, 1)), r"randomize has unknown range\(s\) \['base_y'\]")]
    for ranges, message in cases:
        with pytest.raises(ValueError, match=message):
            gym.make(ID, task="random", randomize=ranges)
    with pytest.raises(ValueError, match="randomize must be None, a WorldRanges or a dict"):
        gym.make(ID, task="random", randomize=[(0, 1)])
    with pytest.raises(ValueError, match="not to task='paper'"):
        gym.make(ID, task="paper", randomize=RANGES)
    # a world with no admissible start, the wall lifted into the bases: refused at construction
    # (its corner worlds are tried), not at a reset inside step (tests/test_bad_input.py)
    with pytest.raises(ValueError, match=r"randomize.obstacle_xy = \(0.5, 0.5\) can draw a world with no admissible "
                                         "start"):
        gym.make(ID, task="random", randomize=dict(obstacle_xy=(0.5, 0.5)))
