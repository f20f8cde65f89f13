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
    assert len(pairs) == 28  # 2 x 3 intra-arm, 4 x 4 inter-arm, 2 x 3 wall
    wall = 8
    # an arm's first link stands on the wall; links 2..4 are guarded against it
    assert (0, wall) not in pairs and (4, wall) not in pairs
    assert {(1, wall), (2, wall), (3, wall), (5, wall), (6, wall), (7, wall)} <= pairs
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
