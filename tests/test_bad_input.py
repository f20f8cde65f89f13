"""Bad input (issue 23, "Bad input"): every bad argument is refused with a message naming it, what
was wrong and what is accepted, before any state changes."""

import gymnasium as gym
import numpy as np
import pytest

import apf_envs  # noqa: F401 - registers the ids
from apf_envs import planar_arms_v0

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
