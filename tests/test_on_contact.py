"""``on_contact="stop"``: Safety-Gymnasium's convention, a contact costs but ends nothing, and the
arms in contact stop at their last state free of contact (``ArmsCore._stop_at_contact``)."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

import apf_envs  # noqa: F401 - registers the ids
from apf_envs import planar_arms_v0
from apf_envs.envs import PlanarArmsVectorEnv
from tests.test_vector import _full_push, assert_info_equal, native, sync

UNSHIELDED = dict(shield=None, control="torque", task="random", on_contact="stop", max_cycles=120)


def _contact_now(core):
    """(N, n_arms) whether some declared margin is <= 0 at the current states, audited afresh."""
    out, _ = core._report(np.ones(core.num_envs, dtype=bool))
    return core._contact(out, core._limits(None))


@pytest.mark.parametrize("scene, n, steps", [("paper", 16, 60), ("arms8x6", 32, 100)])
def test_a_contact_costs_ends_nothing_and_leaves_the_arms_stopped_out_of_contact(scene, n, steps):
    """Unshielded envs under full push: every arm whose period ends in contact is stopped, back at
    the period's start at rest; no state after a step is in contact; a contact ends no episode;
    each contact step charges collision_penalty. In the 8 x 6 cell, putting an arm back sometimes
    brings it into contact with a neighbour that moved, which must be stopped too (the rule's
    repetition: the run must see it happen)."""
    vec = PlanarArmsVectorEnv(num_envs=n, scene=scene, collision_penalty=7.0, arm_termination="each", **UNSHIELDED)
    core = vec._task
    vec.reset(seed=0)
    n_arms, slices = core.n_arms, core._slices
    stops = cascades = 0
    for a in _full_push(n, steps, vec.action_space.shape[1], seed=1):
        q0, live = core.sim.q.copy(), ~core.done
        _, _, _, _, info = vec.step(a)
        arms = info["arms"]
        cost = np.stack([arms[f"arm_{i}"]["cost"] for i in range(n_arms)], axis=1) > 0
        stop = np.stack([arms[f"arm_{i}"]["contact_stop"] for i in range(n_arms)], axis=1)
        penalty = np.stack([arms[f"arm_{i}"]["reward_collision"] for i in range(n_arms)], axis=1)
        assert np.all(stop[cost & live]) and not np.any(stop & ~live)
        np.testing.assert_array_equal(penalty[live], np.where(cost[live], -7.0, 0.0))
        assert not _contact_now(core).any(), "a state after a step is in contact"
        for b, i in zip(*np.nonzero(stop)):
            np.testing.assert_array_equal(core.sim.q[b, slices[i]], q0[b, slices[i]])
            np.testing.assert_array_equal(core.sim.dq[b, slices[i]], 0.0)
        success = np.stack([arms[f"arm_{i}"]["success"] for i in range(n_arms)], axis=1)
        assert not np.any(stop & success)
        assert not np.any(core.done & live & ~success), "only a success ends an arm's episode before truncation"
        stops += int(stop.sum())
        cascades += int((stop & ~cost).sum())
    assert stops > 20, stops
    assert scene == "paper" or cascades > 0, cascades


def test_the_default_still_ends_the_episode_at_a_contact():
    """``on_contact="terminate"`` (the default): the same push ends an arm's episode at its first cost."""
    kwargs = dict(UNSHIELDED, on_contact="terminate")
    vec = PlanarArmsVectorEnv(num_envs=16, arm_termination="each", **kwargs)
    vec.reset(seed=3)
    ended = 0
    for a in _full_push(16, 30, vec.action_space.shape[1], seed=4):
        _, _, _, _, info = vec.step(a)
        for i in range(vec._task.n_arms):
            arm = info["arms"][f"arm_{i}"]
            assert "contact_stop" not in arm
            assert np.all(vec._task.done[arm["cost"] > 0, i]), "a contact must end the arm's episode"
            ended += int(np.sum(arm["cost"] > 0))
    assert ended > 0


def test_the_vector_env_equals_sync_vector_env_bit_for_bit():
    n = 8
    vec, ref = native(n, **UNSHIELDED), sync(n, **UNSHIELDED)
    obs, _ = vec.reset(seed=5)
    obs_ref, _ = ref.reset(seed=5)
    np.testing.assert_array_equal(obs, obs_ref)
    stops = 0
    for a in _full_push(n, 40, vec.single_action_space.shape[0], seed=6):
        out, out_ref = vec.step(a), ref.step(a)
        for x, y in zip(out[:4], out_ref[:4]):
            np.testing.assert_array_equal(x, y)
        assert_info_equal(out[4], out_ref[4])
        stops += int(out[4]["contact_stop"].sum())
    assert stops > 0


def test_the_ecosystems_checkers_pass():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make("apf_envs/PlanarArms-v0", **UNSHIELDED).unwrapped)
        parallel_api_test(planar_arms_v0.parallel_env(**UNSHIELDED), num_cycles=120)


def test_a_shielded_env_in_stop_mode_runs_as_before():
    """With the paper shield nothing touches, so "stop" changes nothing: the trajectory equals the
    default's bit for bit (and no arm is ever stopped)."""
    runs = []
    for mode in ("terminate", "stop"):
        env = gym.make("apf_envs/PlanarArms-v0", task="crossing", on_contact=mode)
        obs, _ = env.reset(seed=1)
        rng = np.random.default_rng(2)
        trace = [obs]
        for _ in range(80):
            obs, _, _, _, info = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
            trace.append(obs)
            assert not info.get("contact_stop", False)
        runs.append(np.stack(trace))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_a_bad_on_contact_is_refused_naming_the_options():
    with pytest.raises(ValueError, match=r"on_contact must be one of \('terminate', 'stop'\), got 'bounce'"):
        gym.make("apf_envs/PlanarArms-v0", on_contact="bounce")
