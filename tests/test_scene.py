"""Scene validation and the pair rules."""

import math

import numpy as np
import pytest

from apf_envs.scene import Arm, Obstacle, Scene, paper_scene


def arm(n=3, base=(0.0, 0.0), **kw):
    return Arm(base=base, lengths=(0.5,) * n, widths=(0.1,) * n, masses=(1.0,) * n, **kw)


def test_paper_scene_pairs():
    scene = paper_scene()
    pairs = {tuple(p) for p in scene.pairs()}
    # 2 x 3 intra-arm, 4 x 4 inter-arm, 2 x 4 wall, 2 x 7 pedestal (issue 11: every pair that
    # can touch; until then the first links and the wall, and the pedestals, were never paired)
    assert len(pairs) == 44
    wall, ped0, ped1 = 8, 9, 10
    assert scene.body_names()[8:] == ("obstacle_0", "pedestal_0", "pedestal_1")
    # a 1.0 m first link on a 0.5 m pedestal reaches the wall: every link is guarded against it
    assert {(j, wall) for j in range(8)} <= pairs
    # each first link stands on its own pedestal (in contact by construction: audited, not
    # guarded); every other link is guarded against both pedestals
    assert (0, ped0) not in pairs and (4, ped1) not in pairs
    assert {(j, p) for j in range(8) for p in (ped0, ped1)} - {(0, ped0), (4, ped1)} <= pairs
    np.testing.assert_array_equal(scene.mount_pairs(), [[0, ped0], [4, ped1]])
    audit, trim = scene.audit_pairs()
    np.testing.assert_array_equal(audit, np.concatenate([scene.pairs(), scene.mount_pairs()]))
    np.testing.assert_array_equal(trim, [0.0] * 44 + [0.075, 0.075])  # half the first links' width
    # adjacent links of one arm are never paired, non-adjacent ones always
    assert (0, 1) not in pairs and (2, 3) not in pairs and (0, 2) in pairs and (1, 3) in pairs
    assert all((a, b) in pairs for a in range(4) for b in range(4, 8))
    assert scene.pair_name((0, 8)) == "arm_0.link_0 / obstacle_0"


def test_mixed_dof_pair_count():
    arms = (arm(1), arm(3, base=(2, 0)), arm(5, base=(4, 0), mount=1))
    obstacles = (Obstacle((0, -1), 0.0, 6.0, 0.05), Obstacle((4, -0.1), 0.0, 0.3, 0.2))
    scene = Scene(arms=arms, obstacles=obstacles)
    intra = sum(max(0, n - 1) * max(0, n - 2) // 2 for n in (1, 3, 5))
    inter = 1 * 3 + 1 * 5 + 3 * 5
    obst = 9 * 2 - 1
    assert len(scene.pairs()) == intra + inter + obst
    assert scene.nq == 9 and scene.n_bodies == 11
    assert len(set(map(tuple, scene.pairs()))) == len(scene.pairs())


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(lengths=(0.5, -1.0)), "Arm.lengths must be > 0"),
        (dict(lengths=(0.5, math.inf)), "Arm.lengths must be finite"),
        (dict(widths=(0.1,)), "Arm.widths must have 2 entries"),
        (dict(widths=(0.1, 0.0)), "Arm.widths must be > 0"),
        (dict(masses=(1.0, math.nan)), "Arm.masses must be finite"),
        (dict(base=(0.0,)), "Arm.base must have 2 entries"),
        (dict(lengths=()), "at least one link"),
        (dict(spheres=(1,)), "Arm.spheres must be 2 integers"),
    ],
)
def test_arm_validation(kwargs, match):
    base = dict(base=(0.0, 0.0), lengths=(0.5, 0.5), widths=(0.1, 0.1), masses=(1.0, 1.0))
    base.update(kwargs)
    if base["lengths"] == ():
        base.update(widths=(), masses=())
    with pytest.raises(ValueError, match=match):
        Arm(**base)


@pytest.mark.parametrize("key, value", [("rho", 0.0), ("eps", -0.1), ("delta", 0.0), ("rho", math.nan)])
def test_scene_parameter_validation(key, value):
    with pytest.raises(ValueError, match=f"Scene.{key} must be a finite number > 0"):
        Scene(arms=(arm(),), **{key: value})


def test_scene_task_validation():
    with pytest.raises(ValueError, match="Scene.goals must have one entry per arm"):
        Scene(arms=(arm(), arm(base=(2, 0))), goals=((0, 0, 0),))
    with pytest.raises(ValueError, match=r"Scene.goals\[0\] must have 3 entries"):
        Scene(arms=(arm(),), goals=((0, 0),))
    with pytest.raises(ValueError, match=r"Scene.damping\[0\] must be > 0"):
        Scene(arms=(arm(),), damping=((1, 0, 1),))
    with pytest.raises(ValueError, match="mount = 2"):
        Scene(arms=(arm(mount=2),), obstacles=(Obstacle((0, 0), 0, 1, 1),))
    with pytest.raises(ValueError, match="Obstacle.width must be a finite number > 0"):
        Obstacle((0, 0), 0.0, 1.0, -1.0)


def test_scene_is_frozen_and_flat_split_roundtrip():
    scene = paper_scene()
    from dataclasses import FrozenInstanceError

    with pytest.raises(FrozenInstanceError):
        scene.rho = 1.0
    q = scene.flat(scene.goals)
    parts = scene.split(q)
    np.testing.assert_array_equal(np.concatenate(parts), q)
    with pytest.raises(ValueError, match="last axis of length nq = 8"):
        scene.split(np.zeros(7))


def test_audit_pairs_add_every_mount_pair_with_the_joint_housing_trimmed():
    arms = (arm(2, mount=0), arm(3, base=(2, 0)), arm(2, base=(4, 0), mount=1))
    scene = Scene(arms=arms, obstacles=(Obstacle((0, -0.1), 0, 8, 0.2), Obstacle((4, -0.1), 0, 1, 0.2, name="step")))
    np.testing.assert_array_equal(scene.mount_pairs(), [[0, 7], [5, 8]])
    pairs, trim = scene.audit_pairs()
    assert len(pairs) == len(scene.pairs()) + 2 and trim.tolist() == [0.0] * len(scene.pairs()) + [0.05, 0.05]
    assert not {(0, 7), (5, 8)} & {tuple(p) for p in scene.pairs()}
    assert scene.body_names()[-2:] == ("obstacle_0", "step")
    with pytest.raises(ValueError, match="Obstacle.name"):
        Obstacle((0, 0), 0, 1, 1, name="")
