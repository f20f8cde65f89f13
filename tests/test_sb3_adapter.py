"""The SB3 VecEnv adapter over Gymnasium vector envs: against single envs, DummyVecEnv and PPO."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gymnasium.vector import AutoresetMode, SyncVectorEnv, VectorEnv, VectorWrapper  # noqa: E402

import apf_envs  # noqa: E402, F401

pytest.importorskip("stable_baselines3")

import stable_baselines3  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor  # noqa: E402

from apf_envs.envs.sb3 import SB3VecEnv, _unbatch_info, make_sb3_vec_env  # noqa: E402

ENV_ID = "apf_envs/PlanarArms-v0"
SB3_KEYS = ("TimeLimit.truncated", "terminal_observation")
MODES = [
    "sync",
    pytest.param("vector_entry_point", marks=pytest.mark.skipif(
        gym.spec(ENV_ID).vector_entry_point is None,
        reason=f"{ENV_ID} has no vector_entry_point yet")),
]


def _make_vec(mode, num_envs, **kwargs):
    if mode == "sync":
        return gym.make_vec(ENV_ID, num_envs=num_envs, vectorization_mode="sync",
                            vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP}, **kwargs)
    return gym.make_vec(ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point",
                        autoreset_mode=AutoresetMode.SAME_STEP, **kwargs)


def _actions(n, steps, nq, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (steps, n, nq)).astype(np.float32)


def _assert_same(a, b, path="info"):
    """Deep equality of infos/observations; floats to 1e-6 (the vector env batches them)."""
    if isinstance(a, dict) or isinstance(b, dict):
        assert isinstance(a, dict) and isinstance(b, dict), path
        assert sorted(a) == sorted(b), f"{path}: keys {sorted(a)} != {sorted(b)}"
        for k in a:
            _assert_same(a[k], b[k], f"{path}[{k!r}]")
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6, err_msg=path)
    elif isinstance(a, (float, np.floating)) or isinstance(b, (float, np.floating)):
        assert a == pytest.approx(b, rel=1e-6, abs=1e-6), path
    else:
        assert a == b, path


# -- the info layout -----------------------------------------------------------------------


def test_unbatch_info_masks_nesting_and_scalars():
    info = {
        "x": np.array([1.5, 0.0, 2.5]), "_x": np.array([True, False, True]),
        "flag": np.array([True, False, False]), "_flag": np.array([True, True, False]),
        "name": np.array(["a", None, "c"], dtype=object), "_name": np.array([True, False, True]),
        "vec": np.arange(6.0).reshape(3, 2), "_vec": np.array([False, True, False]),
        "sub": {"y": np.array([1, 2, 3]), "_y": np.array([False, True, True])},
        "_sub": np.array([False, True, True]),
    }
    out = _unbatch_info(info, 3)
    assert out[0] == {"x": 1.5, "flag": True, "name": "a"}
    assert type(out[0]["x"]) is float and type(out[0]["flag"]) is bool
    assert sorted(out[1]) == ["flag", "sub", "vec"] and out[1]["flag"] is False
    np.testing.assert_array_equal(out[1]["vec"], [2.0, 3.0])
    assert out[1]["sub"] == {"y": 2} and type(out[1]["sub"]["y"]) is int
    assert out[2] == {"x": 2.5, "name": "c", "sub": {"y": 3}}
    assert _unbatch_info({}, 2) == [{}, {}]


def test_sync_vector_env_same_step_layout():
    """What the adapter relies on (and a native vector env must reproduce): final_obs/final_info."""
    venv = _make_vec("sync", 2, task="random", max_cycles=2)
    venv.reset(seed=0)
    _, _, _, _, info = venv.step(np.zeros((2, venv.single_action_space.shape[0]), np.float32))
    assert "final_obs" not in info and "final_info" not in info
    _, _, _, trunc, info = venv.step(np.zeros((2, venv.single_action_space.shape[0]), np.float32))
    assert trunc.all()
    assert info["final_obs"].dtype == object and info["final_obs"].shape == (2,)
    assert info["_final_obs"].dtype == bool and info["_final_obs"].all()
    assert isinstance(info["final_info"], dict) and info["_final_info"].all()
    # top: the reset info (no period ran), final_info: the ended episode's last step
    assert np.all(info["integrator_steps"] == 0) and np.all(info["final_info"]["integrator_steps"] > 0)
    assert np.all(info["final_info"]["t"] > 0) and "reward_error" in info["final_info"]
    assert info["final_info"]["_reward_error"].all()
    np.testing.assert_array_equal(info["t"], 0.0)
    venv.close()


# -- reset and step against single envs ----------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
def test_reset_step_and_episode_end_match_single_env(mode):
    n, seed, horizon, steps = 2, 3, 5, 7
    env = SB3VecEnv(_make_vec(mode, n, task="random", max_cycles=horizon))
    assert env.num_envs == n
    singles = [gym.make(ENV_ID, task="random", max_cycles=horizon) for _ in range(n)]
    assert env.observation_space == singles[0].observation_space
    assert env.action_space == singles[0].action_space
    nq = env.action_space.shape[0]
    acts = _actions(n, steps, nq)

    env.seed(seed)
    obs = env.reset()
    assert obs.shape == (n, *env.observation_space.shape)
    assert obs.dtype == env.observation_space.dtype
    assert len(env.reset_infos) == n
    for i, single in enumerate(singles):
        o, info = single.reset(seed=seed + i)
        _assert_same(obs[i], o, f"reset obs[{i}]")
        _assert_same(env.reset_infos[i], info, f"reset_infos[{i}]")

    for t in range(1, steps + 1):
        obs, rewards, dones, infos = env.step(acts[t - 1])
        assert obs.shape == (n, *env.observation_space.shape)
        assert obs.dtype == env.observation_space.dtype
        assert rewards.shape == (n,) and rewards.dtype == np.float32
        assert dones.shape == (n,) and dones.dtype == np.bool_
        assert isinstance(infos, list) and len(infos) == n
        assert all(env.observation_space.contains(o) for o in obs)
        ended = t == horizon
        np.testing.assert_array_equal(dones, ended)
        for i, single in enumerate(singles):
            o, r, term, trunc, info = single.step(acts[t - 1, i])
            assert (term, trunc) == (False, ended)
            assert rewards[i] == pytest.approx(r, rel=1e-6)
            assert infos[i]["TimeLimit.truncated"] is ended
            assert ("terminal_observation" in infos[i]) is ended
            if ended:
                _assert_same(infos[i]["terminal_observation"], o, f"terminal_observation[{i}]")
                # the final step's info, not the reset's
                _assert_same({k: v for k, v in infos[i].items() if k not in SB3_KEYS}, info)
                o, info = single.reset()  # autoreset goes on with the seeded RNG
                _assert_same(env.reset_infos[i], info, f"reset_infos[{i}] at step {t}")
            else:
                _assert_same({k: v for k, v in infos[i].items() if k not in SB3_KEYS}, info)
            _assert_same(obs[i], o, f"obs[{i}] at step {t}")
    env.close()


def _compare_with_dummy(env, dummy, seed, acts):
    env.seed(seed)
    dummy.seed(seed)
    _assert_same(env.reset(), dummy.reset(), "reset obs")
    _assert_same(env.reset_infos, dummy.reset_infos, "reset_infos")
    n_done = 0
    for t, a in enumerate(acts, 1):
        obs, rew, dones, infos = env.step(a)
        d_obs, d_rew, d_dones, d_infos = dummy.step(a)
        _assert_same(obs, d_obs, f"obs at step {t}")
        np.testing.assert_allclose(rew, d_rew, rtol=1e-6)
        assert rew.dtype == d_rew.dtype and dones.dtype == d_dones.dtype
        np.testing.assert_array_equal(dones, d_dones)
        for i in range(env.num_envs):
            _assert_same(infos[i], d_infos[i], f"infos[{i}] at step {t}")
        _assert_same(env.reset_infos, dummy.reset_infos, f"reset_infos at step {t}")
        n_done += int(dones.sum())
    return n_done


@pytest.mark.parametrize("mode", MODES)
def test_matches_dummy_vec_env(mode):
    n, seed, horizon, steps = 2, 11, 6, 15
    env = SB3VecEnv(_make_vec(mode, n, task="random", max_cycles=horizon))
    dummy = DummyVecEnv([lambda: gym.make(ENV_ID, task="random", max_cycles=horizon)] * n)
    acts = _actions(n, steps, env.action_space.shape[0], seed=1)
    assert _compare_with_dummy(env, dummy, seed, acts) == n * (steps // horizon)
    env.close()
    dummy.close()


def test_matches_dummy_vec_env_staggered_ends():
    """Envs ending on different steps: the masks then differ between envs."""
    fns = [lambda m=m: gym.make(ENV_ID, task="random", max_cycles=m) for m in (5, 6, 7)]
    env = SB3VecEnv(SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP))
    dummy = DummyVecEnv(fns)
    acts = _actions(3, 15, env.action_space.shape[0], seed=2)
    assert _compare_with_dummy(env, dummy, 5, acts) == 3 + 2 + 2
    env.close()
    dummy.close()


# -- construction --------------------------------------------------------------------------


@pytest.mark.parametrize("autoreset", [AutoresetMode.NEXT_STEP, AutoresetMode.DISABLED])
def test_refuses_other_autoreset_modes(autoreset):
    venv = gym.make_vec(ENV_ID, num_envs=1, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": autoreset}, task="random")
    with pytest.raises(ValueError, match=rf"SAME_STEP.*{autoreset.name}.*autoreset_mode="):
        SB3VecEnv(venv)
    venv.close()


def test_refuses_the_default_next_step_mode():
    venv = gym.make_vec(ENV_ID, num_envs=1, vectorization_mode="sync", task="random")
    with pytest.raises(ValueError, match="NEXT_STEP"):
        SB3VecEnv(venv)
    venv.close()


@pytest.mark.parametrize("mode", MODES)
def test_make_sb3_vec_env(mode):
    env = make_sb3_vec_env(num_envs=2, seed=4, vectorization_mode=mode, task="random",
                           max_cycles=5)
    assert isinstance(env, SB3VecEnv) and env.num_envs == 2
    assert env.vector_env.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    single = gym.make(ENV_ID, task="random", max_cycles=5)
    _assert_same(env.reset()[1], single.reset(seed=5)[0], "seeded reset obs[1]")
    env.close()


def test_seed_and_options_reach_the_vector_env():
    class Spy(VectorWrapper):
        def reset(self, **kwargs):
            self.calls.append(kwargs)
            return super().reset(**kwargs)

    spy = Spy(_make_vec("sync", 2, task="random", max_cycles=5))
    spy.calls = []
    env = SB3VecEnv(spy)
    env.seed(7)
    env.set_options({"a": np.arange(3)})
    env.reset()
    env.reset()  # seeds and options are used once
    assert spy.calls[1] == {"seed": None, "options": None}
    assert spy.calls[0]["seed"] == 7
    np.testing.assert_array_equal(spy.calls[0]["options"]["a"], np.arange(3))
    env._seeds = [3, None]
    env.reset()
    assert spy.calls[2]["seed"] == [3, None]
    env.set_options([{"a": 1}, {"a": 2}])
    with pytest.raises(ValueError, match="one reset options dict"):
        env.reset()
    env.close()


# -- SB3 on top ----------------------------------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
def test_ppo_learns(mode):
    env = make_sb3_vec_env(num_envs=2, seed=0, vectorization_mode=mode, task="random",
                           max_cycles=16)
    model = stable_baselines3.PPO("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1,
                                  seed=0, device="cpu")
    model.learn(64)
    assert model.num_timesteps == 64
    env.close()


@pytest.mark.parametrize("mode", MODES)
def test_vec_monitor_episode_stats(mode):
    horizon = 5
    env = VecMonitor(make_sb3_vec_env(num_envs=2, seed=0, vectorization_mode=mode,
                                      task="random", max_cycles=horizon),
                     info_keywords=("reward_error",))  # a final-step key, not in reset infos
    env.reset()
    returns = np.zeros(2)
    for t in range(1, horizon + 2):
        _, rewards, dones, infos = env.step(_actions(2, 1, env.action_space.shape[0], seed=t)[0])
        returns += rewards
        for i in range(2):
            assert ("episode" in infos[i]) is (t == horizon)
            if t == horizon:
                ep = infos[i]["episode"]
                assert ep["l"] == horizon and ep["r"] == pytest.approx(returns[i], rel=1e-5)
                assert ep["reward_error"] == infos[i]["reward_error"]
    env.close()


# -- sub-env access and rendering ----------------------------------------------------------


def test_get_attr_set_attr_env_method_with_indices():
    env = SB3VecEnv(_make_vec("sync", 3, task="random", max_cycles=5))
    assert env.get_attr("render_mode") == [None, None, None]
    assert env.get_attr("max_cycles", indices=1) == [5]
    assert env.has_attr("max_cycles") and not env.has_attr("no_such_attr")
    reset_fn = env.get_attr("reset", indices=[0])[0]  # the method itself, not called
    assert callable(reset_fn)

    env.set_attr("tag", [1, 2], indices=[0, 2])  # a list is one value, as in DummyVecEnv
    assert env.get_attr("tag", indices=[0, 2]) == [[1, 2], [1, 2]]
    with pytest.raises(AttributeError):
        env.get_attr("tag", indices=1)
    env.set_attr("tag", "x")
    assert env.get_attr("tag") == ["x", "x", "x"]

    layouts = env.env_method("observation_layout", indices=[2])
    assert len(layouts) == 1 and sum(n for _, n in layouts[0]) == env.observation_space.shape[0]
    seen = env.env_method("get_wrapper_attr", "tag", indices=(1, 2))
    assert seen == ["x", "x"]
    assert env.env_is_wrapped(gym.wrappers.TimeLimit) == [True, True, True]
    assert env.env_is_wrapped(gym.wrappers.RecordEpisodeStatistics, indices=0) == [False]
    env.close()


class _Batched(VectorEnv):
    """A vector env without sub-envs (like a native one): only the vector API."""

    def __init__(self, venv, with_methods):
        self._venv = venv
        self.num_envs = venv.num_envs
        self.metadata = venv.metadata
        self.render_mode = venv.render_mode
        for name in ("single_observation_space", "single_action_space", "observation_space",
                     "action_space", "reset", "step", "render", "close"):
            setattr(self, name, getattr(venv, name))
        if with_methods:
            self.call, self.get_attr, self.set_attr = venv.call, venv.get_attr, venv.set_attr


def test_vector_env_without_sub_envs():
    inner = _make_vec("sync", 2, task="random", max_cycles=5)
    env = SB3VecEnv(_Batched(inner, with_methods=True))
    assert env.get_attr("render_mode") == [None, None]
    assert env.get_attr("max_cycles", indices=[1]) == [5]
    env.set_attr("tag", [1, 2])  # one value for every env, not one per env
    assert inner.get_attr("tag") == ([1, 2], [1, 2])
    env.set_attr("tag", 0, indices=1)
    assert inner.get_attr("tag") == ([1, 2], 0)
    assert env.env_method("get_wrapper_attr", "tag", indices=[1]) == [0]
    assert env.env_is_wrapped(gym.wrappers.TimeLimit) == [False, False]
    env.seed(0)
    assert env.reset().shape == (2, *env.observation_space.shape)

    bare = SB3VecEnv(_Batched(_make_vec("sync", 2, task="random"), with_methods=False))
    assert bare.render_mode is None
    for call, name in ((lambda: bare.get_attr("max_cycles"), "get_attr"),
                       (lambda: bare.set_attr("tag", 1), "set_attr"),
                       (lambda: bare.env_method("observation_layout"), "call")):
        with pytest.raises(NotImplementedError, match=rf"{name}\(\)"):
            call()
    env.close()
    bare.close()


def test_render_rgb_array():
    env = SB3VecEnv(_make_vec("sync", 2, task="random", max_cycles=5, render_mode="rgb_array",
                              render_width=64, render_height=48))
    assert env.render_mode == "rgb_array"
    env.reset()
    images = env.get_images()
    assert len(images) == 2 and all(im.shape == (48, 64, 3) for im in images)
    assert env.render().shape == (2 * 48, 64, 3)  # SB3 tiles the frames (2 rows, 1 column)
    env.close()


def test_get_images_without_rgb_array_warns():
    env = SB3VecEnv(_make_vec("sync", 2, task="random", max_cycles=5))
    env.reset()
    with pytest.warns(UserWarning, match="rgb_array"):
        assert env.get_images() == [None, None]
    env.close()


def test_missing_sb3_names_the_extra(monkeypatch):
    import importlib
    import sys

    from apf_envs._optional import MissingExtraError

    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # import fails
    monkeypatch.delitem(sys.modules, "apf_envs.envs.sb3")
    with pytest.raises(MissingExtraError, match=r"apf-envs\[train\]"):
        importlib.import_module("apf_envs.envs.sb3")
