"""Shields as a protocol and a registry (``apf_envs.shield``): a shield class defined outside the
package, registered, runs in the Gymnasium env, the PettingZoo env and the native vector env,
where the compiled torques and gaps equal the numpy oracle of its ``evaluate`` and the
certified floor uses its own rho; a shield that certifies nothing reports nothing certified;
registration refuses a broken class, a taken name and a bad name; everything that lists shield
names reads the registry, the manual lists the built-ins."""

import math

import gymnasium as gym
import numpy as np
import pytest

import apf_envs  # noqa: F401 - registers the ids
from apf_envs import cli, planar_arms_v0
from apf_envs.envs import EnvConfig, make_config
from apf_envs.envs.manual import COMMON
from apf_envs.integrate import Simulator, VecSimulator
from apf_envs.safety import certified_floor
from apf_envs.scene import paper_scene
from apf_envs.shield import (BUILTIN_SHIELDS, FAMILIES, SHIELDS, APFShield, SphereShield, make_shield,
                             register_shield, shield_names, unregister_shield)
from tests.oracle import shield as oracle
from train.common import TaskArgs

ID = "apf_envs/PlanarArms-v0"
WIDE_RHO = 0.4


class WideAPF(APFShield):
    """The paper's shield with a wider avoidance range than the scene's (0.25 m)."""

    name = "apf_wide"
    rho = WIDE_RHO


class WideSpheres(SphereShield):
    """The sphere shield with its own avoidance range."""

    name = "spheres_wide"
    rho = 0.3


class Uncertified(APFShield):
    """An APF that claims no certificate (as a shield that is no sum of eq. (7) would)."""

    name = "apf_uncertified"
    certifies = False


TEST_SHIELDS = (WideAPF, WideSpheres, Uncertified)


@pytest.fixture
def shields():
    for cls in TEST_SHIELDS:
        register_shield(cls.name, cls)
    try:
        yield {cls.name: cls for cls in TEST_SHIELDS}
    finally:
        for cls in TEST_SHIELDS:
            if cls.name in SHIELDS:
                unregister_shield(cls.name)


def rel(a, b):
    """Norm-wise relative difference (as tests/test_kernel.py)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / (1.0 + np.max(np.abs(b))))


def check_core(core, info=None):
    """The compiled report of every env of ``core`` (an ``ArmsTask``) equals the numpy oracle of
    the shield's ``evaluate`` (``tests/oracle/shield.py``) at the same states; the per-arm
    certified floor is ``shield.certified_floor`` of the terms' r and the env's V_bar. Returns
    the (N, n_terms) gaps."""
    sim, shield = core.sim, core.sim.shield
    ref = oracle.evaluate(shield, oracle.kinematics(shield.scene, sim.q))
    oracle.assert_reported(sim.gap, sim.r, ref.gap, ref.r, shield.rho)  # a far term: its proven bound
    for b in range(core.num_envs):
        assert rel(sim.shield_torque[b], ref.torque[b]) < 1e-12
        assert rel(sim.potential[b], ref.potential[b]) < 1e-12
    if info is not None:
        far = np.isnan(sim.r)  # a far term cannot attain the floor: it counts as rho (kernel audit)
        floor = np.where(far, shield.rho, shield.certified_floor(np.where(far, 0.0, sim.r), core.V_bar[:, None]))
        for i in range(core.n_arms):
            mine = np.any(core._audit_pairs.term_arms == i, axis=1)
            np.testing.assert_allclose(info["certified_floor"][:, i], floor[:, mine].min(axis=1), rtol=1e-12, atol=0)
        assert info["certificate_holds"].all()
    return ref.gap


def in_wide_band(gap, scene):
    """Whether some term is inside the wide range but outside the scene's (where rho matters)."""
    return bool(np.any((gap >= scene.rho) & (gap < WIDE_RHO)))


# -- the registry ---------------------------------------------------------------------------
def test_builtins_are_registered_and_the_registry_is_read_only():
    assert shield_names()[:2] == ("apf", "spheres")
    assert all(SHIELDS[name] is cls for name, cls in BUILTIN_SHIELDS.items())
    assert FAMILIES == ("apf", "spheres")
    with pytest.raises(TypeError):
        SHIELDS["mine"] = WideAPF
    assert not any(cls.name in SHIELDS for cls in TEST_SHIELDS)  # the fixture cleaned up (or never ran)
    for name, cls in BUILTIN_SHIELDS.items():
        assert cls.name == cls.family == name and cls.certifies is True
        with pytest.raises(ValueError, match="built-in"):
            unregister_shield(name)


def test_the_protocol_of_the_builtins():
    scene = paper_scene()
    for cls in (APFShield, SphereShield):
        shield = make_shield(scene, cls.name)
        assert type(shield) is cls and shield.rho == scene.rho
        data = shield.kernel_data()
        assert data["rho"] == scene.rho
        assert shield.pair_bodies.shape == (shield.n_pairs, 2) and isinstance(shield.pair_name(0), str)
        r = np.array([0.1, 0.3])
        np.testing.assert_array_equal(shield.certified_floor(r, 2.0), certified_floor(r, scene.rho, 2.0))
    data = SphereShield(scene).kernel_data()
    n_s = len(data["sphere_link"])
    assert data["sphere_offset"].shape == data["sphere_radius"].shape == (n_s,)
    assert len(data["sphere_pairs"]) + len(data["sphere_obstacle_pairs"]) == SphereShield(scene).n_pairs
    assert make_shield(scene, None) is None and make_shield(scene, "none") is None
    shield = APFShield(scene)
    assert make_shield(scene, shield) is shield  # an object passes through
    with pytest.raises(ValueError, match="shield must be"):
        make_shield(scene, "walls")
    with pytest.raises(ValueError, match="shield must be"):
        make_shield(scene, object())


def test_a_subclass_sets_its_own_rho(shields):
    scene = paper_scene(joint_limits=False)  # pair terms only: the joint-limit terms have their own range
    wide = make_shield(scene, "apf_wide")
    assert isinstance(wide, WideAPF) and wide.rho == WIDE_RHO and wide.kernel_data()["rho"] == WIDE_RHO
    r = np.linspace(0.05, 0.5, 7)
    np.testing.assert_array_equal(wide.certified_floor(r, 3.0), certified_floor(r, WIDE_RHO, 3.0))
    assert np.all(wide.certified_floor(r, 3.0) > APFShield(scene).certified_floor(r, 3.0))
    # its numpy evaluation uses it: a pair between the two ranges pushes under the wide shield only
    rng = np.random.default_rng(0)
    q = scene.flat(scene.initial) + 0.4 * rng.standard_normal((2000, scene.nq))
    base, out = APFShield(scene)(q), wide(q)
    band = np.all(base.gap > scene.rho, axis=-1) & np.any(out.gap < WIDE_RHO, axis=-1) & np.all(out.gap > 0, -1)
    assert band.any()
    assert np.all(base.potential[band] == 0) and np.all(out.potential[band] > 0)


def test_the_compiled_kernel_runs_each_family_with_the_shields_rho(shields):
    """VecSimulator (kernel.pack from family and kernel_data) equals the numpy oracle of evaluate,
    after a reset and after steps, for both families with a rho of their own."""
    scene = paper_scene()
    rng = np.random.default_rng(4)
    for name in ("apf_wide", "spheres_wide"):
        vec = VecSimulator(scene, name, num_envs=6)
        shield = vec.shield
        assert vec._model.rho == shield.rho != scene.rho
        q = []
        while len(q) < 6:
            c = scene.flat(scene.initial) + 0.3 * rng.standard_normal((256, scene.nq))
            q.extend(c[np.all(shield(c).gap >= 0.02, axis=-1)])
        vec.reset(np.asarray(q[:6]))
        for k in range(3):
            if k:
                vec.step(vec.q + 0.2)
            ref = oracle.evaluate(shield, oracle.kinematics(scene, vec.q))
            oracle.assert_reported(vec.gap, vec.r, ref.gap, ref.r, shield.rho)
            for b in range(6):
                assert rel(vec.shield_torque[b], ref.torque[b]) < 1e-12
                assert rel(vec.potential[b], ref.potential[b]) < 1e-12
    # the one-state simulator's numpy reference runs the same class
    sim = Simulator(scene, "apf_wide", integrator="reference")
    assert isinstance(sim.shield, WideAPF)


# -- the envs -------------------------------------------------------------------------------
def test_registered_shield_in_the_gymnasium_env(shields):
    env = gym.make(ID, shield="apf_wide")
    env.reset(seed=0)
    core = env.unwrapped._task
    assert isinstance(core.sim.shield, WideAPF) and core.sim._model.rho == WIDE_RHO
    seen = False
    for _ in range(40):  # a = 0: the PD law drives the arms past each other
        _, _, terminated, truncated, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
        per_arm = {k: np.array([[a[k] for a in info["arms"].values()]]) for k in ("certified_floor",
                                                                                   "certificate_holds")}
        seen |= in_wide_band(check_core(core, per_arm), core.scene)
        assert not terminated and not truncated
    assert seen, "no term came inside the wide range only: the test would not see the wide rho"
    env.close()


def test_registered_shield_in_the_pettingzoo_env(shields):
    env = planar_arms_v0.parallel_env(shield="apf_wide", task="random")
    env.reset(seed=2)
    core = env._task
    assert isinstance(core.sim.shield, WideAPF)
    for _ in range(10):
        actions = {a: env.action_space(a).sample() for a in env.agents}
        _, _, _, _, infos = env.step(actions)
        per_arm = {k: np.array([[infos[a][k] for a in env.possible_agents]]) for k in ("certified_floor",
                                                                                        "certificate_holds")}
        check_core(core, per_arm)
        if not env.agents:
            break
    env.close()


def test_registered_shield_in_the_native_vector_env(shields):
    n = 3
    vec = gym.make_vec(ID, num_envs=n, vectorization_mode="vector_entry_point", shield="apf_wide", task="random")
    vec.reset(seed=7)
    core = vec.unwrapped._task
    assert isinstance(core.sim.shield, WideAPF) and core.num_envs == n
    mask, none = np.ones(n, dtype=bool), np.zeros((n, core.n_arms), dtype=bool)
    seen = False
    for _ in range(15):
        vec.step(np.zeros((n, core.scene.nq), dtype=np.float32))
        seen |= in_wide_band(check_core(core, core._info(mask, none, None)), core.scene)
    assert seen
    vec.close()


def test_a_shield_that_certifies_nothing_reports_nothing_certified(shields):
    """Its certificate is "none" (issue 23: ``certificate_holds`` is True only when certified; it
    was True here before, "it asserts nothing")."""
    from apf_envs import certificate as cert

    env = gym.make(ID, shield="apf_uncertified")
    _, info = env.reset(seed=0)
    for _ in range(3):
        assert info["certified_floor"] == -math.inf and not info["certificate_holds"]
        assert info["certificate"] == cert.NONE
        for a in info["arms"].values():
            assert a["certified_floor"] == -math.inf and a["certificate_holds"] is False
            assert a["certificate"] == cert.NONE and a["certificate_premises"] == 0
        _, _, _, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    core = env.unwrapped._task
    check_core(core)  # it still acts: the compiled torques are its numpy ones
    env.close()


# -- everything that lists shield names reads the registry ----------------------------------------
def test_config_cli_and_training_args_accept_registered_names(shields, capsys):
    assert make_config(shield="apf_wide").shield == "apf_wide"
    with pytest.raises(ValueError, match="shield must be one of") as err:
        EnvConfig(shield="walls")
    for name in ("apf", "spheres", "apf_wide", "None"):
        assert name in str(err.value)
    assert TaskArgs(shield="apf_wide").env_kwargs()["shield"] == "apf_wide"
    assert TaskArgs(shield="none").env_kwargs()["shield"] is None
    with pytest.raises(SystemExit):
        cli.main(["video", "--shield", "walls"])
    assert "apf_wide" in capsys.readouterr().err
    unregister_shield("apf_wide")
    with pytest.raises(ValueError, match="shield must be one of"):
        EnvConfig(shield="apf_wide")
    with pytest.raises(ValueError, match="shield must be one of"):
        TaskArgs(shield="apf_wide").env_kwargs()


def test_the_manual_lists_the_registered_builtins():
    row = next(line for line in COMMON.splitlines() if line.strip().startswith("``shield``"))
    for name, cls in BUILTIN_SHIELDS.items():
        assert f'``"{name}"`` ({cls.description})' in row
    assert "``None``" in row


# -- registration refuses a broken class ----------------------------------------------------------
class NoFamily(APFShield):
    name = "broken_for_tests"
    family = None


class UnknownFamily(APFShield):
    name = "broken_for_tests"
    family = "walls"


class Bare:
    """Has a name and an __init__(scene), nothing else."""

    name = "broken_for_tests"

    def __init__(self, scene):
        self.scene = scene


class NoInit(APFShield):
    name = "broken_for_tests"

    def __init__(self):  # noqa: D107 - deliberately not __init__(scene)
        pass


class NotCertifyingBool(APFShield):
    name = "broken_for_tests"
    certifies = "yes"


@pytest.mark.parametrize("cls, missing", [
    (NoFamily, ["attribute family"]),
    (NotCertifyingBool, ["attribute certifies"]),
    (NoInit, ["__init__(scene)"]),
    (Bare, ["attribute family", "attribute certifies", "method evaluate()", "method kernel_data()",
            "method certified_floor()", "method pair_name()", "property n_pairs", "property pair_bodies"]),
])
def test_register_refuses_a_shield_missing_part_of_the_protocol(cls, missing):
    with pytest.raises(ValueError, match="lacks") as err:
        register_shield("broken_for_tests", cls)
    for what in missing:
        assert what in str(err.value)
    assert "attribute name" not in str(err.value)
    assert "broken_for_tests" not in SHIELDS


def test_register_refuses_an_unknown_family_a_taken_name_and_a_bad_name(shields):
    with pytest.raises(ValueError, match="family 'walls'.*kernel has"):
        register_shield("broken_for_tests", UnknownFamily)
    for name in ("apf", "apf_wide"):
        with pytest.raises(ValueError, match=f"shield '{name}' is already registered"):
            register_shield(name, WideAPF)
    assert SHIELDS["apf"] is APFShield and SHIELDS["apf_wide"] is WideAPF
    with pytest.raises(ValueError, match="identifier"):
        register_shield("not a name", WideAPF)
    with pytest.raises(ValueError, match="no shield"):
        register_shield("none", WideAPF)
    with pytest.raises(ValueError, match="must be a class"):
        register_shield("instance_for_tests", WideAPF(paper_scene()))
    with pytest.raises(ValueError, match="name attribute"):
        register_shield("other_name_for_tests", WideAPF)
    with pytest.raises(ValueError, match="not registered"):
        unregister_shield("never_registered_for_tests")
    assert "broken_for_tests" not in SHIELDS and "other_name_for_tests" not in SHIELDS
