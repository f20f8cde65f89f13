"""The envs against the ecosystems' own checkers, and our own API, safety and input tests."""

import copy
import dataclasses
import math
import os
import pickle
import re
import warnings

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

import apf_envs  # noqa: E402
from apf_envs import Arm, Obstacle, Scene, paper_scene, planar_arms_v0  # noqa: E402
from apf_envs.envs import ENV_IDS, EnvConfig, PlanarArmsEnv, PlanarArmsParallelEnv  # noqa: E402
from apf_envs.envs.manual import COMMON  # noqa: E402

with warnings.catch_warnings():  # pettingzoo.test imports its deprecated classic-env modules
    warnings.simplefilter("ignore", DeprecationWarning)
    from pettingzoo.test import (  # noqa: E402
        max_cycles_test,
        parallel_api_test,
        parallel_seed_test,
        render_test,
        state_test,
    )


def _no_warnings(fn, *args, **kwargs):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = fn(*args, **kwargs)
    messages = [f"{w.category.__name__}: {w.message}" for w in caught]
    assert messages == [], messages
    return out


# -- the ecosystems' checkers ---------------------------------------------------------
@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
def test_gymnasium_check_env(env_id, render_mode):
    env = gym.make(env_id, render_mode=render_mode)
    assert env.spec.max_episode_steps == EnvConfig.max_cycles
    _no_warnings(check_env, env.unwrapped)


def test_gymnasium_check_env_other_settings():
    for kwargs in ({"task": "random", "shield": "spheres"}, {"control": "torque", "shield": None},
                   {"task": "crossing", "integral_gain": 1.0, "mismatch": {"mass_scale": (0.8, 1.2)}}):
        _no_warnings(check_env, gym.make("apf_envs/PlanarArms-v0", **kwargs).unwrapped)


def test_sb3_check_env():
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    _no_warnings(sb3_check_env, gym.make("apf_envs/PlanarArms-v0", task="random").unwrapped)


def test_pettingzoo_parallel_api():
    _no_warnings(parallel_api_test, planar_arms_v0.parallel_env(), num_cycles=300)
    _no_warnings(parallel_api_test, planar_arms_v0.parallel_env(task="random", control="torque"), num_cycles=200)
    _no_warnings(parallel_api_test, planar_arms_v0.parallel_env(task="crossing", integral_gain=1.0, max_cycles=60,
                                                                mismatch={"mass_scale": (0.8, 1.2)}), num_cycles=100)


def test_pettingzoo_seed_max_cycles_render_state():
    _no_warnings(parallel_seed_test, lambda: planar_arms_v0.parallel_env(task="random"))
    _no_warnings(max_cycles_test, planar_arms_v0)
    _no_warnings(render_test, lambda render_mode=None: planar_arms_v0.env(render_mode=render_mode))
    _no_warnings(state_test, planar_arms_v0.env(), planar_arms_v0.parallel_env())


# -- API conventions ------------------------------------------------------------------
def test_module_exports_and_spaces():
    par = planar_arms_v0.parallel_env()
    assert isinstance(planar_arms_v0.raw_env(), PlanarArmsParallelEnv)
    assert par.possible_agents == ["arm_0", "arm_1"]
    obs, infos = par.reset(seed=0)
    for agent in par.agents:
        space = par.observation_space(agent)
        assert space is par.observation_space(agent) and par.action_space(agent) is par.action_space(agent)
        assert space.shape == (82,) and space.contains(obs[agent])
        assert np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))
        assert sum(n for _, n in par.observation_layout(agent)) == space.shape[0]
        assert par.action_space(agent) == gym.spaces.Box(-1, 1, (4,), np.float32)
    assert par.state_space.shape == (92,) and par.state_space.contains(par.state())
    env = gym.make("apf_envs/PaperArms-v0").unwrapped
    assert sum(n for _, n in env.observation_layout()) == env.observation_space.shape[0] == 92
    with pytest.raises(ValueError, match="unknown agent 'arm_7'"):
        par.observation_space("arm_7")


def test_observation_blocks_mean_what_the_layout_says():
    par = planar_arms_v0.parallel_env(task="random")
    par.reset(seed=3)
    for _ in range(5):
        obs, *_ = par.step({a: par.action_space(a).sample() for a in par.agents})
    q0 = par.joint_angles()[0]
    dq0 = par.joint_velocities()[0]
    goal0 = par.goals()[0]
    blocks, start = {}, 0
    for name, n in par.observation_layout("arm_0"):
        blocks[name] = obs["arm_0"][start:start + n]
        start += n
    np.testing.assert_allclose(blocks["sin_q"], np.sin(q0), atol=1e-6)
    np.testing.assert_allclose(blocks["cos_q"], np.cos(q0), atol=1e-6)
    np.testing.assert_allclose(blocks["dq"], np.clip(dq0, -50, 50), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(blocks["error"], q0 - goal0, atol=1e-5)
    np.testing.assert_allclose(blocks["sin_goal"], np.sin(goal0), atol=1e-6)
    # arm_1's tip link pose relative to arm_0's base, recomputed from kinematics
    from apf_envs.dynamics import forward_kinematics

    scene = par.scene
    kin = forward_kinematics(scene.arms[1], par.joint_angles()[1])
    rel = kin.centers[3] - np.asarray(scene.arms[0].base)
    pose = blocks["pose[arm_1.link_3]"]
    np.testing.assert_allclose(pose, [rel[0], rel[1], np.sin(kin.angles[3]), np.cos(kin.angles[3])], atol=1e-5)


def test_render_fps_follows_ctrl_dt_and_scene_is_read_only():
    env = gym.make("apf_envs/PlanarArms-v0", ctrl_dt=0.02)
    assert env.metadata["render_fps"] == pytest.approx(50.0)
    assert planar_arms_v0.parallel_env().metadata["render_fps"] == pytest.approx(100.0)
    base = env.unwrapped
    assert base.scene is base.unwrapped.scene and isinstance(base.scene, Scene)
    with pytest.raises(AttributeError):
        base.scene = paper_scene()
    with pytest.raises(dataclasses.FrozenInstanceError):
        base.scene.rho = 1.0
    env.reset(seed=0)
    angles = base.joint_angles()
    assert [a.shape for a in angles] == [(4,), (4,)]
    np.testing.assert_allclose(np.concatenate(angles), base.scene.flat(base.scene.initial))
    angles[0][:] = 99.0  # a copy: the env does not change
    assert np.all(base.joint_angles()[0] < 10)


def _rollout(make, seed, steps=200):
    """(observations, rewards, infos) of ``steps`` seeded random actions, stacked."""
    env = make()
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs]
    for _ in range(steps):
        action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        out += [obs, reward, info["clearance"]]
        if terminated or truncated:
            break
    return out


@pytest.mark.parametrize("task", ["paper", "random"])
def test_same_seed_same_trajectory(task):
    def make():
        return gym.make("apf_envs/PlanarArms-v0", task=task)

    a, b = _rollout(make, 11), _rollout(make, 11)
    assert len(a) == len(b) == 1 + 3 * 200
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    if task == "random":
        c = _rollout(make, 12, steps=1)
        assert not np.array_equal(a[0], c[0])


def test_parallel_same_seed_same_trajectory_and_reset_reseeds():
    def run(env, seed):
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        trace = [np.concatenate([obs[a] for a in sorted(obs)])]
        for _ in range(200):
            obs, *_ = env.step({a: rng.uniform(-1, 1, 4) for a in env.agents})
            trace.append(np.concatenate([obs[a] for a in sorted(obs)]))
        return np.array(trace)

    env = planar_arms_v0.parallel_env(task="random")
    first = run(env, 5)
    np.testing.assert_array_equal(first, run(planar_arms_v0.parallel_env(task="random"), 5))
    np.testing.assert_array_equal(first, run(env, 5))  # the same env, re-seeded


def test_pickle_and_deepcopy_of_a_live_env():
    env = planar_arms_v0.parallel_env(task="random", render_mode="rgb_array")
    env.reset(seed=2)
    env.render()
    rng = np.random.default_rng(0)
    for _ in range(10):
        env.step({a: rng.uniform(-1, 1, 4) for a in env.agents})
    clones = [pickle.loads(pickle.dumps(env)), copy.deepcopy(env)]
    actions = [{a: rng.uniform(-1, 1, 4) for a in env.possible_agents} for _ in range(20)]
    traces = []
    for e in [env] + clones:
        traces.append([e.step(a)[0]["arm_1"] for a in actions])
        assert e.render().shape == (480, 720, 3)
    for trace in traces[1:]:
        np.testing.assert_array_equal(np.array(trace), np.array(traces[0]))
    gym_env = gym.make("apf_envs/PaperArms-v0")
    gym_env.reset(seed=0)
    gym_env.step(gym_env.action_space.sample())
    clone = pickle.loads(pickle.dumps(gym_env))
    a = np.full(8, 0.3, dtype=np.float32)
    np.testing.assert_array_equal(clone.step(a)[0], gym_env.step(a)[0])


def test_frame_pixels_at_link_centres_have_the_arm_colours():
    from apf_envs.dynamics import forward_kinematics
    from apf_envs.render import ARM_COLOURS

    env = gym.make("apf_envs/PaperArms-v0", render_mode="rgb_array", render_overlay=False).unwrapped
    env.reset(seed=0)
    for _ in range(50):
        env.step(np.zeros(8, dtype=np.float32))
    frame = env.render()
    assert frame.shape == (480, 720, 3) and frame.dtype == np.uint8
    for i, (arm, q) in enumerate(zip(env.scene.arms, env.joint_angles())):
        centres = env._renderer.world_to_pixel(forward_kinematics(arm, q).centers)
        for x, y in np.round(centres).astype(int):
            assert tuple(frame[y, x]) == ARM_COLOURS[i], (i, x, y)


def test_human_render_mode_headless():
    env = gym.make("apf_envs/PaperArms-v0", render_mode="human")
    env.reset(seed=0)
    assert env.render() is None
    env.step(env.action_space.sample())
    env.close()
    env.close()


def test_supersuit_parameter_sharing_vec_env_runs_whole_episodes():
    """SuperSuit's PettingZoo -> SB3 VecEnv (parameter sharing) needs agents to leave together:
    ``arm_termination="together"``; PD actions run to team success and the vec env auto-resets."""
    import supersuit as ss

    env = planar_arms_v0.parallel_env(arm_termination="together")
    venv = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(env), 1, num_cpus=0,
                                 base_class="stable_baselines3")
    obs = venv.reset()
    assert obs.shape == (2, 82)
    for k in range(1500):  # noqa: B007 - k is read after the loop
        obs, rewards, dones, infos = venv.step(np.zeros((2, 4)))
        if dones.any():
            break
    # the success bonus is in the step's rewards; SuperSuit merges the auto-reset's info over the
    # step's, and a reset info has every step key, so the infos read the new episode's first state
    assert dones.all() and 600 < k < 1000 and np.all(rewards > EnvConfig.success_bonus - 1)
    assert all(i["t"] == 0.0 and i["reward_success"] == 0.0 and not i["success"] for i in infos)
    assert obs.shape == (2, 82) and all("terminal_observation" in i for i in infos)
    venv.close()


# -- rewards, termination, truncation ------------------------------------------------
def test_truncation_never_terminates():
    par = planar_arms_v0.parallel_env(max_cycles=5)
    par.reset(seed=0)
    for k in range(5):
        _, _, term, trunc, _ = par.step({a: np.zeros(4) for a in par.agents})
        assert not any(term.values())
        assert all(trunc.values()) == (k == 4)
    assert par.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        par.step({})
    env = gym.make("apf_envs/PaperArms-v0", max_cycles=3)
    env.reset(seed=0)
    results = [env.step(np.zeros(8, dtype=np.float32))[2:4] for _ in range(3)]
    assert results == [(False, False), (False, False), (False, True)]


def test_arms_terminate_together_when_asked():
    par = planar_arms_v0.parallel_env(arm_termination="together")
    par.reset(seed=0)
    bonus = 0.0
    while par.agents:
        _, rew, term, trunc, info = par.step({a: np.zeros(4) for a in par.agents})
        bonus += sum(i["reward_success"] for i in info.values())
        assert len(set(term.values())) == 1 and not any(trunc.values())
        assert len(par.agents) in (0, 2)
    assert all(i["success"] for i in info.values()) and bonus == 2 * EnvConfig.success_bonus


def test_paper_pd_succeeds_and_terminates_with_named_rewards():
    """The PD law (action 0) reaches both goals under the shield; each arm terminates on success."""
    par = planar_arms_v0.parallel_env()
    par.reset(seed=0)
    ended = {}
    c = par.config
    for _ in range(1500):
        live = list(par.agents)
        _, rew, term, trunc, info = par.step({a: np.zeros(4) for a in live})
        for a in live:
            i = info[a]
            assert rew[a] == pytest.approx(i["reward_error"] + i["reward_effort"] + i["reward_success"])
            assert i["reward_error"] == pytest.approx(-c.error_weight * i["error"])
            assert not trunc[a]
            if term[a]:
                ended[a] = i
        if not par.agents:
            break
    assert set(ended) == {"arm_0", "arm_1"}
    for i in ended.values():
        assert i["success"] and i["reward_success"] == c.success_bonus and i["error"] < c.success_tol
        assert i["cost"] == 0.0 and 6.0 < i["t"] < 10.0


def test_without_shield_a_collision_terminates_the_colliding_arms_with_cost():
    env = gym.make("apf_envs/PaperArms-v0", shield=None).unwrapped
    env.reset(seed=0)
    for _ in range(1000):
        _, _, terminated, truncated, info = env.step(np.zeros(8, dtype=np.float32))
        if info["cost"] > 0:
            break
    assert info["cost"] == 1.0 and info["clearance"] <= 0
    hit = [a for a, i in info["arms"].items() if i["cost"] == 1.0]
    assert hit and all(env._task.done[0, int(a[-1])] for a in hit)
    assert info["certified_floor"] == -math.inf
    par = planar_arms_v0.parallel_env(shield=None)
    par.reset()
    while par.agents:
        live = list(par.agents)
        _, _, term, _, infos = par.step({a: np.zeros(4) for a in live})
        if any(infos[a]["cost"] for a in live):
            assert all(term[a] == (infos[a]["cost"] == 1.0) for a in live)
            break


# -- safety under any action ----------------------------------------------------------
def _stress(shield, control, steps=400):
    """Infos of a run built to collide without a shield: in impedance mode, the paper task
    with small random target offsets (the PD law alone drives links through each other);
    in torque mode, random torques, then every joint at full torque pushing the arms together."""
    task = "paper" if control == "impedance" else "random"
    env = gym.make("apf_envs/PlanarArms-v0", shield=shield, control=control, task=task).unwrapped
    env.reset(seed=1)
    rng = np.random.default_rng(1)
    push = np.concatenate([np.ones(4), -np.ones(4)])
    for k in range(steps):
        if control == "impedance":
            action = 0.2 * rng.uniform(-1, 1, 8)
        else:
            action = rng.uniform(-1, 1, 8) if k < 150 else push * (1 if k % 60 < 40 else -1)
        _, _, terminated, truncated, info = env.step(action.astype(np.float32))
        yield info
        if terminated or truncated:
            return


@pytest.mark.parametrize("shield", ["apf", "spheres"])
@pytest.mark.parametrize("control", ["impedance", "torque"])
def test_shield_keeps_cost_zero_under_random_and_extreme_actions(shield, control):
    """Cost 0, exact clearance > 0, and every measured clearance above its certified floor,
    on a run that collides when the shield is off."""
    assert any(info["cost"] == 1.0 for info in _stress(None, control))
    active = 0
    for info in _stress(shield, control):
        # the shield guards every pair, a first link against its mount included: the presets'
        # first-joint limits keep it off and their terms are in W (issue 23; before, full-push
        # torques laid a first link flat on its pedestal in torque mode)
        assert info["mount_clearance"] > 0
        assert info["cost"] == 0.0
        assert info["exact_clearance"] > 0 and info["clearance"] > 0
        assert info["certificate_holds"] and info["clearance"] >= info["certified_floor"] > 0
        assert info["certificate"] == 2 and info["certificate_premises"] == 0
        active += info["shield_active"]
    assert active > 10  # the shield acted (16 steps measured, impedance + apf)


# -- bad input ------------------------------------------------------------------------
def test_bad_actions_raise_clear_errors():
    par = planar_arms_v0.parallel_env()
    par.reset(seed=0)
    good = {a: np.zeros(4) for a in par.agents}
    cases = [
        ({**good, "arm_0": np.zeros(3)}, r"arm_0 must have shape \(4,\)"),
        ({**good, "arm_0": np.array(["a"] * 4)}, "real numbers"),
        ({**good, "arm_1": np.array([0, np.nan, 0, 0])}, "finite"),
        ({**good, "arm_1": np.array([0, np.inf, 0, 0])}, "finite"),
        ({"arm_0": np.zeros(4)}, r"missing actions for live agents \['arm_1'\]"),
        ({**good, "arm_9": np.zeros(4)}, "unknown agent 'arm_9'"),
    ]
    for actions, message in cases:
        with pytest.raises(ValueError, match=message):
            par.step(actions)
    env = gym.make("apf_envs/PaperArms-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(8,\)"):
        env.step(np.zeros(7))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(8, np.nan))


def test_out_of_range_actions_clip_or_error_as_documented():
    def first_step(action, **kwargs):
        env = gym.make("apf_envs/PaperArms-v0", **kwargs).unwrapped
        env.reset(seed=0)
        return env.step(action)

    big = np.array([3.0, -2.0, 0.5, 0, 0, 0, 0, 1.5])
    obs, _, _, _, info = first_step(big)
    assert info["action_clipped"] and info["arms"]["arm_0"]["action_clipped"]
    np.testing.assert_array_equal(obs, first_step(np.clip(big, -1, 1))[0])
    assert not first_step(np.clip(big, -1, 1))[4]["action_clipped"]
    with pytest.raises(ValueError, match=r"must lie in \[-1, 1\]"):
        first_step(big, out_of_range="error")


def test_unknown_and_invalid_kwargs():
    with pytest.raises(TypeError, match="unknown keyword argument.*'shiled'.*accepted"):
        planar_arms_v0.parallel_env(shiled="apf")
    bad = [({"shield": "walls"}, "shield must be one of"), ({"control": "velocity"}, "control must be one of"),
           ({"task": "hard"}, "task must be one of"), ({"ctrl_dt": -0.01}, "ctrl_dt must be"),
           ({"max_cycles": 0}, "max_cycles must be an integer >= 1"), ({"scene": "kitchen"}, "scene must be"),
           ({"ctrl_dt": 0.01, "sim_dt": 0.003}, "whole multiple"), ({"render_mode": "ansi"}, "render_mode"),
           ({"tau_max": float("nan")}, "tau_max"), ({"exact_audit": 1}, "exact_audit must be True or False"),
           ({"base_separation": 2.0, "scene": paper_scene()}, "base_separation applies")]
    for kwargs, message in bad:
        with pytest.raises(ValueError, match=message):
            planar_arms_v0.parallel_env(**kwargs)
    with pytest.raises(TypeError, match="PaperArms-v0 fixes"):
        gym.make("apf_envs/PaperArms-v0", task="random")


def test_unsafe_initial_scene_is_refused_with_the_pair_named():
    scene = paper_scene(joint_limits=False)  # free joints: the presets' would refuse the fold first
    # arm_0's end links folded onto each other
    unsafe = dataclasses.replace(scene, initial=((math.pi / 2, 0.0, math.pi, 0.0), scene.initial[1]))
    for shield in ("apf", "spheres", None):
        with pytest.raises(ValueError, match=r"unsafe: pair arm_0\.link_\d(\.sphere_\d)? / arm_0\.link_\d"):
            planar_arms_v0.parallel_env(scene=unsafe, shield=shield)


def test_custom_scene_three_arms_random_task():
    arms = tuple(Arm(base=(x, 0.0), lengths=(0.6, 0.5, 0.4), widths=(0.1, 0.1, 0.08), masses=(1.0, 0.8, 0.5),
                     mount=0) for x in (-1.6, 0.0, 1.6))
    scene = Scene(arms=arms, obstacles=(Obstacle((0.0, -0.08), 0.0, 5.0, 0.05),),
                  stiffness=((9, 6, 4),) * 3, damping=((8, 8, 8),) * 3)
    par = planar_arms_v0.parallel_env(scene=scene, task="random")
    obs, _ = par.reset(seed=4)
    assert par.possible_agents == ["arm_0", "arm_1", "arm_2"]
    for _ in range(50):
        obs, _, _, _, infos = par.step({a: par.action_space(a).sample() for a in par.agents})
        assert all(infos[a]["cost"] == 0 for a in infos)
    with pytest.raises(ValueError, match="task='paper' needs a scene with initial and goals"):
        planar_arms_v0.parallel_env(scene=scene)


# -- the manual -----------------------------------------------------------------------
def test_manual_arguments_table_matches_the_config():
    rows = re.findall(r"^\s*``(\w+)``\s+``([^`]+)``\s", COMMON.split("Arguments")[1], flags=re.M)
    documented = dict(rows)
    fields = {f.name: f.default for f in dataclasses.fields(EnvConfig)}
    assert list(documented) == list(fields)
    for name, text in documented.items():
        value = math.pi if text == "pi" else eval(text, {})  # noqa: S307 - literals from our own docstring
        assert value == fields[name], (name, text, fields[name])
    for cls in (PlanarArmsParallelEnv, PlanarArmsEnv):
        for section in ("Description", "Action Space", "Observation Space", "Rewards", "Costs and info",
                        "Safety constraint", "Starting State", "Episode End", "Arguments", "Version History"):
            assert section in cls.__doc__


def test_documented_info_keys_are_the_info_keys():
    par = planar_arms_v0.parallel_env()
    par.reset(seed=0)
    info = par.step({a: np.zeros(4) for a in par.agents})[4]["arm_0"]
    for key in info:
        assert f"``{key}``" in COMMON, key
    off = planar_arms_v0.parallel_env(exact_audit=False)
    off.reset(seed=0)
    assert "exact_clearance" not in off.step({a: np.zeros(4) for a in off.agents})[4]["arm_0"]


def test_registered_on_import():
    assert all(env_id in gym.registry for env_id in ENV_IDS)
    assert apf_envs.planar_arms_v0 is planar_arms_v0


# -- the crossing task ------------------------------------------------------------------------
def test_crossing_task_draws_goals_near_the_scene_goals_and_starts_at_their_mirror():
    from apf_envs.envs.core import ArmsTask, make_config

    spread = 0.3
    task = ArmsTask(make_config(task="crossing", base_separation=2.5, goal_spread=spread), num_envs=64)
    task.reset([np.random.default_rng(s) for s in range(64)])
    scene_goal = task.scene.flat(task.scene.goals, "goals")
    assert np.all(np.abs(task.goal - scene_goal) <= spread)
    assert np.all(np.abs(task.sim.q - task.mirror(task.goal)) <= spread)
    assert len(np.unique(task.goal[:, 0])) == 64  # every env its own draw
    # the paper preset's start is the mirror image of its goal (DESIGN.md 2b)
    np.testing.assert_allclose(task.mirror(scene_goal), task.scene.flat(task.scene.initial, "initial"), atol=1e-12)
    gap = task._audit.clearance(task._audit.kinematics(task.sim.q))[0]
    assert np.all(gap >= EnvConfig.start_margin)
    # seeded: the same seed draws the same episode in the single env
    env = gym.make("apf_envs/PlanarArms-v0", task="crossing", base_separation=2.5)
    env.reset(seed=5)
    np.testing.assert_array_equal(np.concatenate(env.unwrapped.goals()), task.goal[5])


def test_crossing_task_needs_goals_and_collision_penalty_is_paid_once():
    from apf_envs import Arm, Scene

    scene = Scene(arms=(Arm(base=(0, 0), lengths=(1.0,), widths=(0.1,), masses=(1.0,)),))
    with pytest.raises(ValueError, match="task='crossing' needs a scene with goals"):
        planar_arms_v0.parallel_env(scene=scene, task="crossing", control="torque")
    env = gym.make("apf_envs/PlanarArms-v0", shield=None, collision_penalty=50.0).unwrapped
    env.reset(seed=0)
    for _ in range(1500):
        _, reward, terminated, truncated, info = env.step(np.zeros(8))
        if info["cost"] > 0:
            break
    arms = info["arms"].values()
    assert info["cost"] == 1.0 and info["reward_collision"] == -50.0 * sum(a["cost"] for a in arms)
    assert reward == pytest.approx(sum(a["reward_error"] + a["reward_effort"] + a["reward_collision"] for a in arms))


def test_every_env_has_dt():
    """``dt`` (simulated seconds per env step, as MuJoCo envs have it) is ctrl_dt on every env."""
    import gymnasium as gym

    import apf_envs

    assert gym.make("apf_envs/PlanarArms-v0", ctrl_dt=0.05).unwrapped.dt == 0.05
    assert apf_envs.planar_arms_v0.parallel_env(ctrl_dt=0.02).dt == 0.02
    vec = gym.make_vec("apf_envs/PlanarArms-v0", num_envs=2, vectorization_mode="vector_entry_point", ctrl_dt=0.04)
    assert vec.unwrapped.dt == 0.04
