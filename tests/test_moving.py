"""Moving bodies (``apf_envs.moving``, issue 26): the drivers keep their declared bounds, the envs
move the bodies every period and report them, and the braking governor's certificate against any
motion within the speed bound ("stop before contact", ``apf_envs.braking``, "Moving bodies") is
checked against the oracle geometry and the Radau reference, with a mutant that ignores the body's
travel and must touch it."""

import dataclasses
import json
import math

import gymnasium as gym
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import apf_envs  # noqa: F401  (registers the envs)
from apf_envs import certificate as cert
from apf_envs import kernel
from apf_envs.envs.core import ArmsCore, make_config
from apf_envs.moving import PRESETS, BodyDriver, MovingBody
from apf_envs.scene import paper_scene
from benchmarks.certificate_audit import oracle_distances
from benchmarks.sampled_data import _rhs
from tests.oracle import dynamics as odyn

BOX = ((-3.0, 0.3), (3.0, 3.5))
WALKWAY = MovingBody(start=(-2.8, 2.2), waypoints=((2.8, 2.2),), workspace=BOX)
PURSUER = MovingBody(start=(0.0, 3.2), motion="pursuit", workspace=BOX, name="pursuer")


def _moved(scene, xy):
    """``scene`` with its moving obstacles at ``xy`` (n_moving, 2)."""
    at = dict(zip(scene.moving, map(tuple, xy)))
    return dataclasses.replace(scene, obstacles=tuple(dataclasses.replace(o, center=at[k]) if k in at else o
                                                      for k, o in enumerate(scene.obstacles)))


def _body_distance(scene, q, xy):
    """The oracle's smallest exact distance [m] of any link to any moving body at ``xy``."""
    pairs = scene.pairs()
    mine = np.isin(pairs[:, 1], scene.n_links + np.asarray(scene.moving))
    return float(oracle_distances(_moved(scene, xy), q, pairs[mine]).min())


def _ke(scene, y):
    q, dq = y[:scene.nq], y[scene.nq:2 * scene.nq]
    return sum(float(odyn.kinetic_energy(arm, q[sl], dq[sl])) for arm, sl in zip(scene.arms, scene.arm_slices))


# -- the drivers ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("motion", ["path", "random_walk", "pursuit", "agent"])
def test_every_driver_keeps_its_speed_and_acceleration_bounds_and_its_workspace(motion):
    scene = paper_scene()
    body = MovingBody(start=(0.0, 2.0), motion=motion, workspace=((-1.0, 1.0), (1.0, 3.0)), speed_bound=1.2,
                      accel_bound=3.0, waypoints=((0.9, 2.9), (-0.9, 1.1)) if motion == "path" else ())
    N, dt = 3, 0.01
    drv = BodyDriver((body,), scene, N, dt)
    rngs = [np.random.default_rng(s) for s in range(N)]
    drv.reset(rngs, np.arange(N))
    rng, mask = np.random.default_rng(0), np.ones(N, dtype=bool)
    speeds, lo, hi = [], np.inf, -np.inf
    for k in range(1500):
        v0 = drv.v.copy()
        corner = (0.95, 2.95) if (k // 300) % 2 else (-0.95, 1.05)  # far corners, switched every 3 s
        nearest = np.broadcast_to(corner, (N, 1, 2)) if motion == "pursuit" else None
        if k % 100 == 0:  # an agent's action, held for a second
            held = rng.uniform(-1, 1, (N, 1, 2))
        actions = held if motion == "agent" else None
        p = drv.advance(drv.desired(nearest, actions), mask)
        assert np.all(np.hypot(*np.moveaxis(drv.v, -1, 0)) <= 1.2 * (1 + 1e-12))
        assert np.all(np.hypot(*np.moveaxis(drv.v - v0, -1, 0)) <= 3.0 * dt * (1 + 1e-12) + 1e-12)
        lo, hi = min(lo, p[..., 0].min(), p[..., 1].min() - 2.0), max(hi, p[..., 0].max(), p[..., 1].max() - 2.0)
        speeds.append(np.hypot(*np.moveaxis(drv.v, -1, 0)).max())
    assert -1.0 - 1e-9 <= lo and hi <= 1.0 + 1e-9, (lo, hi)
    assert max(speeds) > 0.9 * 1.2 or motion == "path"  # it moves, near its bound
    if motion == "path":  # back and forth through its waypoints: it reaches both ends
        assert max(speeds) > 1.0


def test_driving_a_body_beyond_its_bounds_is_refused():
    drv = BodyDriver((WALKWAY,), paper_scene(), 1, 0.01)
    drv.reset([np.random.default_rng(0)], [0])
    mask = np.ones(1, dtype=bool)
    with pytest.raises(ValueError, match="speed 1.7 exceeds its declared bound 1.6"):
        drv.drive(np.array([[[1.7, 0.0]]]), mask)
    with pytest.raises(ValueError, match="acceleration 100 exceeds its declared bound 2"):
        drv.drive(np.array([[[1.0, 0.0]]]), mask)
    p = drv.drive(np.array([[[0.02, 0.0]]]), mask)
    np.testing.assert_allclose(p[0, 0], (-2.8 + 0.0002, 2.2))


@pytest.mark.parametrize("kwargs, match", [
    (dict(speed_bound=0.0), "speed_bound must be a finite number > 0"),
    (dict(speed_bound=-1.0), "speed_bound must be a finite number > 0"),
    (dict(accel_bound=math.inf), "accel_bound must be a finite number > 0"),
    (dict(radius=math.nan), "radius must be a finite number > 0"),
    (dict(speed=2.0), "speed 2 m/s exceeds its declared speed_bound 1.6"),
    (dict(motion="teleport"), "motion must be one of"),
    (dict(waypoints=()), "needs at least one waypoint"),
    (dict(motion="random_walk"), "waypoints apply to motion='path' only"),
    (dict(start=(0.0, math.nan)), "start must be a finite point"),
    (dict(workspace=((1.0, 0.0), (0.0, 1.0))), "min < max"),
    (dict(name=""), "name must be a non-empty string"),
    (dict(keep_clear=-0.1), "keep_clear must be a finite number >= 0"),
    (dict(keep_clear=0.05, motion="pursuit", waypoints=()), "keep_clear applies to motion='path' or 'random_walk'"),
    (dict(dwell=math.inf), "dwell must be a finite number >= 0"),
    (dict(dwell=1.0, motion="random_walk", waypoints=()), "dwell applies to motion='path' only"),
])
def test_a_bad_body_is_refused_naming_the_field(kwargs, match):
    fields = dict(start=(-2.8, 2.2), waypoints=((2.8, 2.2),))
    with pytest.raises(ValueError, match=match):
        MovingBody(**{**fields, **kwargs})


def test_a_yielding_body_stops_at_its_clearance_and_waits_at_each_end_of_its_path():
    """A straight approach to a link across the path (a plane at x = 1.2, unit direction +x): the body, at
    its accel bound, stops at keep_clear and no nearer, waits there (blocked), goes on once the link has
    gone, and then waits ``dwell`` at the path's far end before it turns."""
    body = MovingBody(start=(0.0, 2.0), waypoints=((2.5, 2.0),), workspace=((-1.0, 1.0), (3.0, 3.0)),
                      keep_clear=0.1, dwell=0.5, radius=0.25)
    dt = 0.05
    drv = BodyDriver((body,), paper_scene(), 1, dt)
    drv.reset([np.random.default_rng(0)], [0])
    mask = np.ones(1, dtype=bool)
    towards = np.array([[[1.0, 0.0]]])
    gaps = []
    for _ in range(100):  # the link stands for 5 s
        surfaces = {0: (towards, np.array([[1.2 - drv.p[0, 0, 0]]]))}
        drv.advance(drv.desired(surfaces=surfaces), mask)
        gaps.append(1.2 - drv.p[0, 0, 0] - 0.25)
    assert min(gaps) >= 0.1 - 1e-9 and gaps[-1] < 0.1 + 0.01  # it stopped at keep_clear, no nearer
    assert np.all(drv.v == 0) or np.hypot(*drv.v[0, 0]) < 1e-9
    ends, far = 0, {0: (towards, np.array([[np.inf]]))}  # the link has gone
    for _ in range(100):  # 5 s: to the far end (about 2 s), its dwell, and most of the way back
        drv.advance(drv.desired(surfaces=far), mask)
        ends += bool(abs(drv.p[0, 0, 0] - 2.5) < 1e-3 and np.hypot(*drv.v[0, 0]) < 1e-9)
    assert round(0.5 / dt) - 1 <= ends <= round(0.5 / dt) + 2  # it waited its dwell at the far end
    assert drv.p[0, 0, 0] < 2.4  # and then turned back


def test_the_link_surfaces_are_the_exact_distances_and_a_preset_walker_yields():
    """``ArmsCore._link_surfaces`` less the body's radius, over each arm's links, is the env's exact
    clearance to the body (the kernel's geometry); and the walkway preset's person, who yields 30 cm off,
    touches no link where the same person not yielding walks 15 cm into stopped arms."""
    core = ArmsCore(make_config(task="crossing", base_separation=2.5, limits=True, governor="braking",
                                bodies="walkway", ctrl_dt=0.05))
    core.reset([np.random.default_rng(3)])
    owner = core.scene.link_owner()
    for _ in range(40):
        core.step(np.zeros((1, core.scene.nq)))
        _, dist = core._link_surfaces(core.bodies.p[:, :1])
        mine = [dist[0, 0, owner == i].min() - 0.25 for i in range(core.n_arms)]
        np.testing.assert_allclose(mine, core._body_arm_distance()[0, :, 0], atol=1e-9)
    from apf_envs.pd import PDAgent

    low = {}
    for keep in (PRESETS["walkway"][0].keep_clear, None):
        body = dataclasses.replace(PRESETS["walkway"][0], keep_clear=keep)
        env = gym.make("apf_envs/PlanarArms-v0", task="crossing", base_separation=2.5, limits=True,
                       governor="braking", bodies=[body], ctrl_dt=0.05, max_cycles=300)
        agent = PDAgent(env.unwrapped.scene, mode=env.unwrapped.config.control)
        obs, _ = env.reset(seed=10000)
        low[keep], done = np.inf, False
        while not done:
            obs, _, te, tr, info = env.step(agent.action(obs, env.unwrapped))
            low[keep], done = min(low[keep], info["body_clearance"]), te or tr
    assert low[PRESETS["walkway"][0].keep_clear] > 0 and low[None] < -0.1, low


GOVERNED = dict(limits=True, governor="braking")


@pytest.mark.parametrize("config, match", [
    (dict(bodies=[dict(start=(-2.8, 2.2), waypoints=((9.0, 2.2),), workspace=BOX)], **GOVERNED),
     r"waypoints\[0\].*leaves its"),
    (dict(bodies=[dict(start=(0.0, 0.0), waypoints=((1.0, 2.0),))], **GOVERNED), "overlaps obstacle 'obstacle_0'"),
    (dict(bodies=[WALKWAY]), "alone cannot certify a moving body"),
    (dict(bodies=[WALKWAY], limits=True), "alone cannot certify a moving body"),
    (dict(bodies=[WALKWAY, WALKWAY]), "distinct names"),
    (dict(bodies=[dict(start=(0.0, 2.0), waypoints=((1.0, 2.0),), colour="red")]), "MovingBody's fields are"),
    (dict(bodies=[WALKWAY], governor="braking_per_arm", limits=True), "does not take moving bodies"),
    (dict(bodies=[WALKWAY], shield="cbf", control="torque"), "cannot see a moving body"),
    (dict(bodies=[WALKWAY], task="crossing", randomize=dict(base_x=(-0.1, 0.1))), "do not take randomize"),
    (dict(bodies="human"), "or a preset name, one of"),
    (dict(bodies=3), "bodies must be a sequence of MovingBody"),
])
def test_bad_body_configurations_are_refused(config, match):
    with pytest.raises(ValueError, match=match):
        ArmsCore(make_config(**config))


def test_a_body_starting_on_the_arms_fixed_start_is_refused():
    with pytest.raises(ValueError, match="pair|start"):
        ArmsCore(make_config(bodies=[dict(start=(-1.5, 1.5), waypoints=((1.0, 2.0),))], **GOVERNED))


def test_an_agent_action_outside_its_space_is_refused_and_one_inside_never_raises():
    body = MovingBody(start=(0.0, 3.2), motion="agent", workspace=BOX)
    core = ArmsCore(make_config(task="crossing", base_separation=2.5, limits=True, governor="braking",
                                bodies=(body,)))
    core.reset([np.random.default_rng(0)])
    a = np.zeros((1, core.scene.nq))
    with pytest.raises(ValueError, match=r"moving body 'human_0' \(env 0\) must lie in \[-1, 1\]\^2"):
        core.step(a, body_actions=np.array([[[1.5, 0.0]]]))
    with pytest.raises(ValueError, match="shape"):
        core.step(a, body_actions=np.zeros((1, 2, 2)))
    for corner in ([1.0, 1.0], [-1.0, 1.0], [0.0, -1.0]):  # the corners of the box: speed at most the bound
        _, _, _, info = core.step(a, body_actions=np.array([[corner]]))
        assert info["body_speed"][0] <= body.speed_bound * (1 + 1e-12)


# -- the envs ---------------------------------------------------------------------------------------------------
def test_the_env_moves_the_body_observes_it_and_draws_it():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("apf_envs/PlanarArms-v0", task="crossing", base_separation=2.5, limits=True, governor="braking",
                   bodies=[WALKWAY], render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    core = env.unwrapped._task
    layout = dict(core.observation_layout(0))
    assert layout["pose[human_0]"] == 4 and layout["body_velocity[human_0]"] == 2
    frame0 = env.render()
    for _ in range(150):
        obs, _, _, _, info = env.step(np.zeros(env.action_space.shape, np.float32))
    p = core.bodies.p[0, 0]
    assert p[0] > -2.8 + 1.0 and p[1] == pytest.approx(2.2)  # it walked along the walkway
    np.testing.assert_allclose(core.sim.body_centers[0, 0], p)
    ends = np.cumsum([0] + [n for _, n in core.observation_layout(0)])
    names = [name for name, _ in core.observation_layout(0)]
    k = names.index("body_velocity[human_0]")
    np.testing.assert_allclose(core.observe(0)[0, ends[k]:ends[k + 1]], core.bodies.v[0, 0], rtol=1e-6)
    assert dict(core.state_layout())["arm_1.body_velocity[human_0]"] == 2  # and in the global state
    assert info["body_speed"] == pytest.approx(1.6)
    assert np.any(env.render() != frame0)
    world = core.world_scene(0)
    assert world.obstacles[world.moving[0]].center == pytest.approx(tuple(p))
    env.close()


def _pursuit(governor_sees_body: bool, periods: int, seed: int = 0, blind: str = "speed"):
    """A pursuing body (``motion="pursuit"``) against the crossing task's PD law under limits and the
    braking governor (contacts stop the arms and the episode goes on, so the pursuer can reach them).
    Every period is re-integrated by Radau at 1e-10 from its start under the law it ran (the blend, or
    the brake alone where braked), the body on its straight segment. Returns (Radau's instants with a
    link in contact with the body while the arms move, their smallest body distance while they move,
    the instants checked, passive contacts reported, certified steps, steps, periods Radau could not
    integrate). ``governor_sees_body``
    False is the mutant: the compiled blend and the numpy margins charge the body no travel."""
    core = ArmsCore(make_config(task="crossing", base_separation=2.5, limits=True, governor="braking",
                                on_contact="stop", bodies=[PURSUER]))
    core.reset([np.random.default_rng(seed)])
    if not governor_sees_body and blind == "speed":
        core.sim._world.obs[:, core.sim.moving, kernel.O_SPEED] = 0.0
        core._governing.pair_speed = np.zeros_like(core._governing.pair_speed)
    elif not governor_sees_body:  # blind to the pose's age: the body's travel since its sample not charged
        core.sim._world.obs[:, core.sim.moving, kernel.O_LAG] = 0.0
        core._governing.pose_age = 0.0
    sim, scene, nq = core.sim, core.scene, core.scene.nq
    act = np.zeros(nq)
    act[:2] = core._governing.brake_action[0]
    touches = passive = certified = instants = failures = 0
    low = np.inf
    for k in range(periods):
        y0, p0 = sim.state_array[0].copy(), sim.body_centers[0].copy()
        a = np.zeros((1, nq))
        laws = (_rhs(sim, sim._model, sim._mode, core.command(a)[0]), _rhs(sim, sim._governor_model, kernel.BRAKE, act))
        _, term, trunc, info = core.step(a)
        p1 = sim.body_centers[0]
        passive += int(info["passive_contact"].any())
        certified += int(np.all(info["certificate"] == cert.CERTIFIED))
        # (to KE = 1e-9 J at most: the uncapped brake's field is not Lipschitz at rest, where it stops in finite time)
        stopped = lambda t, y: _ke(scene, y) - 1e-9  # noqa: E731
        stopped.terminal = True
        sol = solve_ivp(laws[int(info["braked"][0])], (0.0, sim.ctrl_dt), y0, method="Radau", rtol=1e-10,
                        atol=1e-10, dense_output=True, events=stopped if _ke(scene, y0) > 1e-9 else None)
        if not sol.success:  # (the mutant, in contact: the barrier's field too stiff for Radau)
            failures += 1
            continue
        for t in np.linspace(0.0, sol.t[-1], 6)[1:]:
            yt = sol.sol(t)
            if _ke(scene, yt) > 1e-9:
                d = _body_distance(scene, yt[:nq], p0 + (p1 - p0) * t / sim.ctrl_dt)
                low, instants, touches = min(low, d), instants + 1, touches + int(d <= 0)
        if (term | trunc).any():
            core.reset([np.random.default_rng(seed + 1000 + k)])
    return touches, low, instants, passive, certified, periods, failures


def test_a_pursuer_never_touches_a_moving_arm_and_the_certificate_holds():
    """The governor's theorem: the pursuer reaches the arms only once the brake has stopped them
    (passive contacts): at Radau's instants inside every period the arms move, it is apart from every
    link; every step is certified (a passive contact is the theorem's permitted case)."""
    touches, low, instants, passive, certified, steps, failures = _pursuit(True, 400)
    assert failures == 0
    assert touches == 0 and low > 0, (touches, low)
    assert instants > 500
    assert passive > 0  # it did reach them, at rest
    assert certified == steps


@pytest.mark.parametrize("blind", ["speed", "age"])
def test_a_governor_blind_to_the_bodys_travel_lets_it_touch_a_moving_arm(blind):
    """The mutants: the same pursuit with the body's speed bound taken out of the compiled blend and the
    margins (a static body to the governor), or only the age of its pose (its travel since the period's
    sample, v ctrl_dt): the body meets arms that are still moving (measured: 4 instants each, -7.8 mm
    and -2.5 mm)."""
    touches, low, _, _, _, _, _ = _pursuit(False, 400, blind=blind)
    assert touches > 0 and low < 0


@pytest.mark.parametrize("preset, scene", [("walkway", "paper"), ("two_people", "arms8x6")])
def test_the_presets_run_under_the_governor_and_certify(preset, scene):
    core = ArmsCore(make_config(scene=scene, task="crossing", limits=True, governor="braking", bodies=preset),
                    num_envs=2)
    core.reset([np.random.default_rng(s) for s in range(2)])
    start = core.bodies.p.copy()
    for _ in range(100):
        _, term, trunc, info = core.step(np.zeros((2, core.scene.nq)))
        assert np.all(info["certificate"] == cert.CERTIFIED)
    assert np.all(np.hypot(*np.moveaxis(core.bodies.p - start, -1, 0)) > 0.3)  # every body walked


# -- the human as an agent --------------------------------------------------------------------------------------
HUMAN = MovingBody(start=(0.0, 3.2), motion="agent", workspace=BOX)


def test_the_human_is_a_pettingzoo_agent_that_passes_the_api_tests():
    from pettingzoo.test import parallel_api_test, parallel_seed_test

    from apf_envs import planar_arms_v0

    kwargs = dict(task="adversarial", base_separation=2.5, limits=True, governor="braking", bodies=[HUMAN],
                  max_cycles=120)
    env = planar_arms_v0.parallel_env(**kwargs)
    parallel_api_test(env, num_cycles=200)
    parallel_seed_test(lambda: planar_arms_v0.parallel_env(**kwargs))
    obs, infos = env.reset(seed=0)
    assert env.possible_agents == ["arm_0", "arm_1", "human_0"]
    assert [n for n, _ in env.observation_layout("human_0")] == ["position", "velocity", "links", "arm_distance"]
    assert env.action_space("human_0").shape == (2,)
    with pytest.raises(ValueError, match="must lie in"):
        env.step({"arm_0": np.zeros(4), "arm_1": np.zeros(4), "human_0": np.array([2.0, 0.0])})


def test_the_adversarial_task_pays_the_human_for_closing_in_and_for_touching_moving_arms():
    from apf_envs import planar_arms_v0
    from apf_envs.tasks import AdversarialTask

    env = planar_arms_v0.parallel_env(task="adversarial", base_separation=2.5, limits=True, governor="braking",
                                      bodies=[HUMAN])
    obs, infos = env.reset(seed=0)
    core = env.unwrapped._task if hasattr(env, "unwrapped") else env._task
    down = np.array([0.0, -1.0], np.float32)  # walk straight down into the arms
    rewards = []
    for _ in range(150):
        obs, r, te, tr, inf = env.step({a: (down if a == "human_0" else np.zeros(4, np.float32)) for a in env.agents})
        if "human_0" not in r:
            break
        assert env.observation_space("human_0").contains(obs["human_0"])
        d = min(inf["human_0"]["arm_distance"])
        touch = d <= 0 and not np.all(core.sim.dq == 0)
        assert r["human_0"] == pytest.approx(np.exp(-max(d, 0.0) / AdversarialTask.CLOSE_SCALE)
                                              + (AdversarialTask.TOUCH_BONUS if touch else 0.0))
        rewards.append(r["human_0"])
    assert rewards[-1] > rewards[0]  # it closed in
    with pytest.raises(ValueError, match="needs a moving body an agent drives"):
        planar_arms_v0.parallel_env(task="adversarial", bodies=[WALKWAY], **GOVERNED)


def test_the_adversary_script_trains_resumes_and_audits(tmp_path):
    """``train.adversary`` at a tiny budget: it trains the human, resumes from its model (its training time
    summed over both sessions), and its evaluation finds no certified step where the human touches a
    moving arm, for any human."""
    from train import adversary

    args = adversary.Args(total_timesteps=512, num_envs=2, max_cycles=40, episodes=1, run_dir=str(tmp_path),
                          checkpoint_every=256)
    out = adversary.main(args)
    assert out["timesteps"] == 512 and (tmp_path / "model.zip").is_file()
    assert out["video"]["frames"] == 41 and (tmp_path / "video.mp4").stat().st_size > 0  # the start and 40 steps
    assert (tmp_path / "closest.png").is_file() and out["video"]["closest_clearance_m"] < np.inf
    assert set(out["rows"]) == {"learned", "pursuer", "still", "random", "no human"}
    for name, row in out["rows"].items():
        assert row["certified_breaks"] == 0 and row["steps"] == 40, name
        assert row["oracle_states"] == 40 and row["certified_but_contact"] == 0, name
    first_wall = out["train_wall_s"]
    assert first_wall > 0 and float((tmp_path / "train_wall_s.txt").read_text()) == first_wall
    again = adversary.main(dataclasses.replace(args, total_timesteps=1024, resume=True))
    assert again["timesteps"] == 1024  # it went on from 512
    assert again["train_wall_s"] > first_wall  # the training's time, summed over both sessions
    assert json.loads((tmp_path / "summary.json").read_text())["timesteps"] == 1024


def test_a_body_walking_into_stopped_arms_ends_no_episode():
    """A passive contact is in ``cost`` (contacts are reported exactly) but terminates nothing, nor does
    the walker inside an arm's APF envelope: the arms brake, stay stopped until it has passed, then go on."""
    walker = dataclasses.replace(PRESETS["walkway"][0], keep_clear=None)  # it walks into stopped arms
    core = ArmsCore(make_config(task="crossing", base_separation=2.5, limits=True, governor="braking",
                                bodies=[walker], arm_termination="together"))
    core.reset([np.random.default_rng(0)])
    passive = 0
    for _ in range(500):
        _, term, trunc, info = core.step(np.zeros((1, core.scene.nq)))
        p = info["passive_contact"][0]
        passive += int(p.any())
        assert not (p & term[0] & ~info["success"][0]).any()
        assert np.all(info["cost"][0][p] > 0)
        if (term | trunc).all():
            break
    assert passive > 0
