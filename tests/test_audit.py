"""Every pair that can touch is audited (issue 11, item 8): a first link and the body it stands
on, the paper preset's pedestals, and the first links against the wall."""

import dataclasses
import math

import gymnasium as gym

import apf_envs  # noqa: F401  (registers the gym ids)
from apf_envs import certificate as cert
from apf_envs import planar_arms_v0
from apf_envs.scene import arms8x6_scene, paper_scene


def _lying_first_link_scene():
    """arms8x6 with arm 0's first link swung down to 0.3 rad above the floor (its mount), the
    rest of the arm pointing up: no guarded pair is close, but the link lies in the floor. Free
    joints (``joint_limits=False``): the presets' first-joint limits would refuse this start."""
    scene = arms8x6_scene(joint_limits=False)
    initial = list(scene.initial)
    initial[0] = (0.3, math.pi / 2 - 0.3, 0.0, 0.0, 0.0, 0.0)
    return dataclasses.replace(scene, initial=tuple(initial))


def test_first_link_in_its_mount_is_a_cost_and_a_negative_exact_clearance():
    scene = _lying_first_link_scene()
    env = gym.make("apf_envs/PlanarArms-v0", scene=scene, task="paper", shield="apf").unwrapped
    _, info = env.reset(seed=0)
    # the mount pair is not guarded: the eq. (10) clearance of the guarded pairs is positive ...
    assert info["clearance"] > 0
    # ... but the exact audit covers it, joint housing excluded, so the overlap is reported
    assert info["exact_clearance"] < 0 and info["cost"] == 1.0
    # and the certificate says so: void, the unguarded pair and the audit's contact named
    assert info["certificate"] == cert.VOID and not info["certificate_holds"]
    assert {"guarded", "audit"} <= set(cert.premise_names(info["arms"]["arm_0"]["certificate_premises"]))
    par = planar_arms_v0.parallel_env(scene=scene, task="paper", shield="apf")
    _, infos = par.reset(seed=0)
    assert infos["arm_0"]["exact_clearance"] < 0 and infos["arm_0"]["cost"] == 1.0
    assert all(infos[a]["cost"] == 0.0 and infos[a]["exact_clearance"] > 0 for a in par.agents[1:])


def test_upright_first_links_clear_their_mounts():
    """At the presets' starts every audited pair, mount pairs included, is clear: the joint
    housing is all that touches."""
    for scene in (paper_scene(), arms8x6_scene()):
        env = gym.make("apf_envs/PlanarArms-v0", scene=scene, task="paper").unwrapped
        _, info = env.reset(seed=0)
        assert info["exact_clearance"] > 0 and info["cost"] == 0.0


def test_paper_first_link_swept_down_meets_the_wall_and_the_shield_guards_it():
    """The paper preset's 1.0 m first links on 0.5 m pedestals reach the wall; that pair and
    every link's pair with either pedestal are guarded terms of the shield."""
    scene = paper_scene()
    par = planar_arms_v0.parallel_env(scene=scene, task="random", shield="apf")
    names = set()
    for agent in par.possible_agents:
        names |= {n for n, _ in par.observation_layout(agent) if n.startswith("clearance[")}
    for want in ("arm_0.link_0 / obstacle_0", "arm_1.link_0 / obstacle_0", "arm_0.link_2 / pedestal_1",
                 "arm_1.link_3 / pedestal_0", "arm_0.link_0 / pedestal_1"):
        assert f"clearance[{want}]" in names
    assert "clearance[arm_0.link_0 / pedestal_0]" not in names  # its mount: audited, not guarded
    # random starts: every audited pair, the mount pairs included, clear by exact geometry
    for seed in range(5):
        _, infos = par.reset(seed=seed)
        assert all(infos[a]["exact_clearance"] > 0 for a in par.agents)
