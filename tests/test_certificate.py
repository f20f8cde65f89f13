"""The three-state certificate (issue 23): its codes and premises, the mount guard against the
tests' exact oracle, and each configuration's state in the envs."""

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest

import apf_envs  # noqa: F401  (registers the gym ids)
from apf_envs import certificate as cert
from apf_envs import planar_arms_v0
from apf_envs.braking import BrakingGovernor
from apf_envs.scene import arms8x6_scene, paper_scene
from tests.oracle import safety as oracle

ID = "apf_envs/PlanarArms-v0"


def test_codes_and_premise_names():
    assert cert.CODES[cert.VOID] == "void" and cert.CODES[cert.NONE] == "none"
    assert cert.CODES[cert.CERTIFIED] == "certified"
    assert sorted(cert.PREMISES.values()) == [1 << k for k in range(len(cert.PREMISES))]  # one bit each
    assert cert.premise_names(0) == ()
    assert cert.premise_names(cert.TORQUE | cert.AUDIT) == ("torque", "audit")
    every = sum(cert.PREMISES.values())
    assert cert.premise_names(every) == tuple(cert.PREMISES)
    failed = np.array([[0, cert.IN_SET], [cert.MODEL, 0]])
    np.testing.assert_array_equal(cert.certificate_codes(True, failed), [[2, 0], [0, 2]])
    np.testing.assert_array_equal(cert.certificate_codes(False, failed), np.full((2, 2), cert.NONE))


def _dense_mount_distance(scene, i, n=200_001):
    """The oracle's exact distance of arm i's first link (housing trimmed) to its mount over a
    dense grid of its joint-0 travel, and the grid's step."""
    arm = scene.arms[i]
    lo, hi = arm.joint_limits[0]
    q0 = np.linspace(lo, hi, n)
    length, width = arm.lengths[0], arm.widths[0]
    ob = scene.obstacles[arm.mount]
    centers = np.empty((n, 2, 2))
    centers[:, 0] = np.asarray(arm.base) + 0.5 * length * np.stack([np.cos(q0), np.sin(q0)], axis=-1)
    centers[:, 1] = ob.center
    angles = np.stack([q0, np.full(n, ob.angle)], axis=-1)
    sizes = np.array([[length, width], [ob.length, ob.width]])
    d = oracle.pair_distance(centers, angles, sizes, [[0, 1]], trim=[0.5 * width])[:, 0]
    return d, (hi - lo) / (n - 1)


@pytest.mark.parametrize("make", [paper_scene, arms8x6_scene])
def test_mount_guard_is_a_lower_bound_of_the_oracles_distance_and_close_to_it(make):
    scene = make()
    guard = cert.mount_guard(scene)
    for i in range(min(len(scene.arms), 3)):  # arms8x6's eight arms stand alike
        d, _ = _dense_mount_distance(scene, i)
        assert 0 < guard[i] <= d.min()  # proven apart, and a lower bound of the exact distance
        reach = math.hypot(scene.arms[i].lengths[0], 0.5 * scene.arms[i].widths[0])
        h = np.diff(scene.arms[i].joint_limits[0])[0] / 4096
        assert guard[i] >= d.min() - reach * h  # no looser than its grid's slack


def test_mount_guard_refuses_a_travel_that_reaches_the_mount():
    free = paper_scene(joint_limits=False)
    assert np.all(cert.mount_guard(free) == -math.inf)
    wide = dataclasses.replace(free, arms=tuple(dataclasses.replace(a, joint_limits=((0.1, math.pi - 0.1),) + (
        (-3.0, 3.0),) * (a.dof - 1)) for a in free.arms))
    guard = cert.mount_guard(wide)
    d, _ = _dense_mount_distance(wide, 0)
    assert d.min() < 0 and guard[0] < 0  # the oracle finds the overlap, the guard does not hide it
    limited = paper_scene(limits=True)
    reaching = dataclasses.replace(limited, arms=tuple(dataclasses.replace(a, joint_limits=w.joint_limits)
                                                       for a, w in zip(limited.arms, wide.arms)))
    with pytest.raises(ValueError, match=r"cannot certify arm 0: its first link can reach its mount"):
        BrakingGovernor(reaching, 0.01)
    assert np.all(cert.mount_guard(dataclasses.replace(free, arms=tuple(
        dataclasses.replace(a, mount=None) for a in free.arms))) == math.inf)


def test_the_default_env_is_certified_and_a_free_arm_is_void_with_the_pair_named():
    env = gym.make(ID)
    _, info = env.reset(seed=0)
    assert info["certificate"] == cert.CERTIFIED and info["certificate_premises"] == 0 and info["certificate_holds"]
    free = gym.make(ID, scene=paper_scene(joint_limits=False), task="paper")
    _, info = free.reset(seed=0)
    assert info["certificate"] == cert.VOID and not info["certificate_holds"]
    assert cert.premise_names(info["certificate_premises"]) == ("guarded",)


def test_configurations_that_prove_nothing_say_none():
    for kwargs in (dict(shield=None), dict(shield="cbf", control="torque", limits=True)):
        env = gym.make(ID, **kwargs)
        _, info = env.reset(seed=0)
        _, _, _, _, info = env.step(env.action_space.sample())
        assert info["certificate"] == cert.NONE and not info["certificate_holds"], kwargs


def test_a_governor_under_no_shield_is_certified_by_its_own_theorem():
    env = gym.make(ID, shield=None, limits=True, governor="braking", control="torque", tau_max=200.0)
    _, info = env.reset(seed=2)
    for _ in range(20):
        _, _, term, trunc, info = env.step(np.ones(env.action_space.shape, dtype=np.float32))
        assert info["certificate"] == cert.CERTIFIED, cert.premise_names(info["certificate_premises"])
        assert info["exact_clearance"] > 0
        if term or trunc:
            break


def test_mismatch_voids_with_the_model_premise_and_a_governor_refuses_a_disturbance():
    env = gym.make(ID, mismatch=dict(mass_scale=(0.9, 1.1)))
    _, info = env.reset(seed=0)
    assert info["certificate"] == cert.VOID and info["certificate_premises"] & cert.MODEL
    with pytest.raises(ValueError, match="governor='braking' cannot certify a disturbance"):
        gym.make(ID, limits=True, governor="braking", disturbance=dict(kind="step", magnitude=1.0))


def test_saturation_voids_every_arm_with_the_torque_premise():
    vec = gym.make_vec(ID, num_envs=4, vectorization_mode="vector_entry_point", task="random", limits=True,
                       control="torque", tau_max=200.0)
    vec.reset(seed=0)
    rng = np.random.default_rng(0)
    seen = 0
    for _ in range(30):
        _, _, _, _, info = vec.step(np.sign(rng.standard_normal((4, vec.single_action_space.shape[0]))))
        sat = info["torque_saturated"]
        for a in ("arm_0", "arm_1"):
            arm = info["arms"][a]
            assert np.all(arm["certificate"][sat] == cert.VOID)
            assert np.all(arm["certificate_premises"][sat] & cert.TORQUE)
        seen += int(sat.sum())
    assert seen > 0


def test_env_level_values_fold_the_arms():
    """The Gymnasium env's certificate is the minimum over arms and its premises their OR; the
    PettingZoo env reports each arm's own."""
    scene = paper_scene(joint_limits=False)
    one = dataclasses.replace(scene, arms=(dataclasses.replace(scene.arms[0], joint_limits=paper_scene().arms[
        0].joint_limits), scene.arms[1]))  # arm 0 guarded, arm 1 free
    par = planar_arms_v0.parallel_env(scene=one, task="paper")
    _, infos = par.reset(seed=0)
    assert infos["arm_0"]["certificate"] == cert.CERTIFIED and infos["arm_1"]["certificate"] == cert.VOID
    env = gym.make(ID, scene=one, task="paper")
    _, info = env.reset(seed=0)
    assert info["certificate"] == cert.VOID and info["certificate_premises"] == cert.GUARDED
